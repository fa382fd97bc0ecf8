"""Nearest rotation to a square matrix: the special orthogonal Procrustes problem."""
from __future__ import annotations

import torch

from . import ops  # noqa: F401  (defines the torch.ops.procrustes ops)
from .ops.special_procrustes import special_procrustes as _special_procrustes_op
from .ops.special_procrustes2d import special_procrustes2d as _special_procrustes2d_op
from ._validation import check_floating_tensor, compute_dtypes
from .polar_nd import special_procrustes_nd


def special_procrustes(M: torch.Tensor, *, allow_reflection: bool = False) -> torch.Tensor:
    r"""Rotation nearest to each D x D matrix in the Frobenius norm (any D >= 2).

    For ``M = U \Sigma V^T`` (an SVD), returns ``R = U diag(1, 1, d) V^T`` with
    ``d = sign(det(U V^T))``: the special polar factor, i.e. ``argmax_{R in SO(3)} tr(R^T M)``.
    With ``allow_reflection=True`` returns the orthogonal polar factor ``U V^T``
    (``argmax`` over O(3)) instead.

    Args:
        M: (..., D, D) floating tensor, D >= 2; any leading batch dims. D = 3 runs the
            compiled op (float16/bfloat16 compute in float32 and return in the input dtype),
            and so does D = 2 (the closed form R = rot(atan2(M10 - M01, M00 + M11)), in
            float64 inside; docs/kabsch2d.md); any other D runs procrustes.polar_nd in float64
            (by LAPACK's SVD), with the same damped analytic derivatives (docs/derivations.md,
            section 6).
        allow_reflection: return the nearest orthogonal matrix (det may be -1).

    Returns:
        (..., D, D) tensor, orthonormal, with det = +1 unless reflections are allowed.

    The gradient is analytic (docs/derivations.md, section 2): it uses only the sums
    sigma'_i + sigma'_j of det-corrected singular values, damped near zero, so it is finite
    for repeated singular values, rank-deficient M and M = 0 (which maps to the identity).
    Non-finite items give NaN in that item only.
    """
    check_floating_tensor(M, "M", "special_procrustes")
    if M.dim() < 2 or M.shape[-1] != M.shape[-2] or M.shape[-1] < 2:
        raise ValueError(f"special_procrustes: M must have shape (..., D, D) with D >= 2; got {tuple(M.shape)}")
    compute, out = compute_dtypes(M)
    D = M.shape[-1]
    batch = M.shape[:-2]
    if D == 3:
        R, _ = _special_procrustes_op(M.to(compute).reshape(-1, 3, 3), bool(allow_reflection))
    elif D == 2 and M.device.type in ("cpu", "cuda"):  # the op's devices; elsewhere (MPS) polar_nd's
        R, _ = _special_procrustes2d_op(M.to(compute).reshape(-1, 2, 2), bool(allow_reflection))
    else:
        return special_procrustes_nd(M.to(compute), allow_reflection).to(out)
    return R.reshape(*batch, D, D).to(out)
