"""The ``unroll`` backward of GPA: autograd through the iterations as executed.

The fused forward's per-sequence iteration count is re-run in PyTorch with autograd on
(procrustes/reference_gpa.py, with the C++ polar op and its backward), so the gradient is the
exact derivative of those iterations. Memory and time grow with n_iter (docs/gpa.md).
The loop runs in float64 whatever the input dtype, like the compiled kernels: in float32 its
covariances (squares of coordinates) overflow from about 1e19 and underflow below 1e-19.
"""
from __future__ import annotations

import torch

from . import reference_gpa


def unroll(S, w, fixed_point, options):
    """(aligned, R, t, s, mean, n_iter, converged), differentiable through every iteration."""
    wide = torch.float64
    loop = reference_gpa.gpa_loop(S.to(wide), None if w is None else w.to(wide), options.tol, options.max_iter,
                                  options.scale, options.center, options.init_mean, n_iter=fixed_point[5])
    return (*(x.to(S.dtype) for x in loop[:5]), fixed_point[5], fixed_point[6])
