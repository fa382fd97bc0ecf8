"""Weighted Kabsch / Umeyama in any dimension D >= 2, in torch: the path of procrustes.kabsch
for D != 3 (D = 3 runs the fused op). Same contract: zero weights are masks, an all-zero item
gives R = I, t = 0, s = 1, and a non-finite item is NaN alone. Computed in float64 (like the
op's double accumulation) and returned in the inputs' dtype; gradients by autograd through
these ops and the polar factor of procrustes.polar_nd (finite where R is not determined)."""
from __future__ import annotations

import torch

from .polar_nd import solve_dtype, special_procrustes_nd
from .reference import _nan_where, _umeyama_scale, weighted_moments


def kabsch_nd(X: torch.Tensor, Y: torch.Tensor, weights, scale: bool, allow_reflection: bool):
    """(R, t, s) for flattened (B, P, D) inputs and (B, P) or None weights."""
    out = X.dtype
    wide = solve_dtype(X.device)
    X, Y = X.to(wide), Y.to(wide)
    weights = None if weights is None else weights.to(wide)
    _, W, x_mean, y_mean, _, _, M, x_var = weighted_moments(X, Y, weights)
    R = special_procrustes_nd(M, allow_reflection)
    s = _umeyama_scale((R * M).sum((-2, -1)), x_var, scale)
    t = y_mean - s[..., None] * (R @ x_mean[..., None])[..., 0]
    bad = ~torch.isfinite(M.flatten(-2).sum(-1) + x_var + x_mean.sum(-1) + y_mean.sum(-1) + W)
    return tuple(_nan_where(bad, v).to(out) for v in (R, t, s))
