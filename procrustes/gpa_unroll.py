"""The ``unroll`` backward of GPA: autograd through the iterations as executed.

The fused forward's per-sequence iteration count is re-run in PyTorch with autograd on
(procrustes/reference_gpa.py, with the C++ polar op and its backward), so the gradient is the
exact derivative of those iterations. Memory and time grow with n_iter (docs/gpa.md).
"""
from __future__ import annotations

from . import reference_gpa


def unroll(S, w, fixed_point, options):
    """(aligned, R, t, s, mean, n_iter, converged), differentiable through every iteration."""
    loop = reference_gpa.gpa_loop(S, w, options.tol, options.max_iter, options.scale, options.center,
                                  options.init_mean, n_iter=fixed_point[5])
    return (*loop[:5], fixed_point[5], fixed_point[6])
