"""Nearest rotation to a 3x3 matrix: the special orthogonal Procrustes problem."""
from __future__ import annotations

import torch

from . import ops  # noqa: F401  (defines the torch.ops.procrustes ops)
from .ops.special_procrustes import special_procrustes as _special_procrustes_op
from ._validation import check_floating_tensor, compute_dtypes


def special_procrustes(M: torch.Tensor, *, allow_reflection: bool = False) -> torch.Tensor:
    r"""Rotation nearest to each 3x3 matrix in the Frobenius norm.

    For ``M = U \Sigma V^T`` (an SVD), returns ``R = U diag(1, 1, d) V^T`` with
    ``d = sign(det(U V^T))``: the special polar factor, i.e. ``argmax_{R in SO(3)} tr(R^T M)``.
    With ``allow_reflection=True`` returns the orthogonal polar factor ``U V^T``
    (``argmax`` over O(3)) instead.

    Args:
        M: (..., 3, 3) floating tensor; any leading batch dims. float16/bfloat16 compute in
            float32 and return in the input dtype.
        allow_reflection: return the nearest orthogonal matrix (det may be -1).

    Returns:
        (..., 3, 3) tensor, orthonormal, with det = +1 unless reflections are allowed.

    The gradient is analytic (docs/derivations.md, section 2): it uses only the sums
    sigma'_i + sigma'_j of det-corrected singular values, damped near zero, so it is finite
    for repeated singular values, rank-deficient M and M = 0 (which maps to the identity).
    Non-finite items give NaN in that item only.
    """
    check_floating_tensor(M, "M", "special_procrustes")
    if M.dim() < 2 or tuple(M.shape[-2:]) != (3, 3):
        raise ValueError(f"special_procrustes: M must have shape (..., 3, 3); got {tuple(M.shape)}")
    compute, out = compute_dtypes(M)
    batch = M.shape[:-2]
    R, _ = _special_procrustes_op(M.to(compute).reshape(-1, 3, 3), bool(allow_reflection))
    return R.reshape(*batch, 3, 3).to(out)
