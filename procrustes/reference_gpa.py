"""Pure-PyTorch GPA loop: the oracle for the fused kernel, the reference kernel of the ``gpa``
op (procrustes/ops/gpa.py), and (run for a fixed iteration count with autograd on) the
``unroll`` backward mode.

Same algorithm, gauge and outputs as csrc/core/gpa.h; see docs/gpa.md.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch

from .reference import _safe_reciprocal, special_procrustes_svd


def special_polar(C: torch.Tensor) -> torch.Tensor:
    """Batched nearest rotations through the library op, differentiable in every mode."""
    from .ops.special_procrustes import special_procrustes  # lazy: procrustes.ops imports this module

    return special_procrustes(C.reshape(-1, 3, 3), False)[0].reshape(C.shape)


def svd_polar(C: torch.Tensor) -> torch.Tensor:
    """Batched nearest rotations by torch.linalg.svd: with it the loop is pure PyTorch (the
    benchmark baseline and an oracle independent of the extension)."""
    return special_procrustes_svd(C.reshape(-1, 3, 3))[0].reshape(C.shape)


def centre_frames(S, w, center: bool):
    """Weighted centroids c (B, F, 3) and centred frames X (B, F, P, 3)."""
    W_frame = w.sum(-1)
    inv = _safe_reciprocal(W_frame) if center else torch.zeros_like(W_frame)
    c = (w[..., None] * S).sum(-2) * inv[..., None]
    return c, S - c[..., None, :]


def gower_rescale(s, norm2):
    """Common factor so that sum_i s_i^2 |x~_i|^2 = sum_i |x~_i|^2 (stops the scales collapsing)."""
    after = (s * s * norm2).sum(-1, keepdim=True)
    before = norm2.sum(-1, keepdim=True)
    k = torch.where(after > 0, torch.sqrt(before * _safe_reciprocal(after)), torch.ones_like(after))
    return s * k


def fit_frames(X, w, M, norm2, scale: bool, polar):
    """Rotation (and scale) of every frame onto the reference M (B, P, 3)."""
    C = torch.einsum("bfp,bpi,bfpj->bfij", w, M, X)
    R = polar(C)
    if not scale:
        return R, torch.ones_like(norm2)
    s = torch.where(norm2 > 0, (R * C).sum((-2, -1)) * _safe_reciprocal(norm2), torch.ones_like(norm2))
    return R, gower_rescale(s, norm2)


def pose_outputs(X, c, R, s):
    """aligned = s R x~ and t = -s R c, so that aligned = s R x + t."""
    aligned = s[..., None, None] * (X @ R.mT)
    t = -s[..., None] * (R @ c[..., None])[..., 0]
    return aligned, t


def gpa_loop(
    S: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    tol: float = 1e-8,
    max_iter: int = 100,
    scale: bool = False,
    center: bool = True,
    init_mean: bool = False,
    n_iter: Optional[torch.Tensor] = None,
    polar: Callable[[torch.Tensor], torch.Tensor] = special_polar,
):
    """GPA of S (B, F, P, 3). Returns (aligned, rotations, translations, scales, mean, n_iter,
    converged) like the op. With ``n_iter`` (B,) given, sequence b runs exactly n_iter[b]
    iterations whatever ``tol`` says (the unroll mode), and ``converged`` is all False."""
    B, F, P, _ = S.shape
    w = torch.ones_like(S[..., 0]) if weights is None else weights
    c, X = centre_frames(S, w, center)
    norm2 = (w * X.square().sum(-1)).sum(-1)
    W_point = w.sum(-2)
    seen = W_point > 0
    inv_W_point = _safe_reciprocal(W_point)
    finite = torch.isfinite(X.sum((-3, -2, -1)) + w.sum((-2, -1)) + norm2.sum(-1))
    X = torch.where(finite[:, None, None, None], X, torch.zeros_like(X))  # keep NaN out of shared ops
    if init_mean:
        M = (w[..., None] * X).sum(1) * inv_W_point[..., None]
    else:
        M = X[:, 0]
    R = torch.eye(3, dtype=S.dtype, device=S.device).expand(B, F, 3, 3)
    s = torch.ones_like(norm2)
    count = torch.zeros(B, dtype=torch.long, device=S.device)
    converged = torch.zeros(B, dtype=torch.bool, device=S.device)
    active = finite.clone()
    n_seen = seen.sum(-1).clamp(min=1)
    for it in range(1, max_iter + 1):
        if n_iter is not None:
            active = finite & (n_iter >= it)
        if not bool(active.any()):
            break
        R_new, s_new = fit_frames(X, w, M, norm2, scale, polar)
        M_next = torch.einsum("bf,bfp,bfij,bfpj->bpi", s_new, w, R_new, X) * inv_W_point[..., None]
        M_next = torch.where(seen[..., None], M_next, M)
        change = (M_next - M).square().sum((-2, -1)) / (3.0 * n_seen)
        R = torch.where(active[:, None, None, None], R_new, R)
        s = torch.where(active[:, None], s_new, s)
        M = torch.where(active[:, None, None], M_next, M)
        count = count + active.long()
        if n_iter is None:
            newly = active & (change < tol)
            converged = converged | newly
            active = active & ~newly
    # a last fit against the final reference (as the kernel does; not counted in n_iter)
    R, s = fit_frames(X, w, M, norm2, scale, polar)
    Q = R[:, 0].mT  # gauge: frame 1 keeps its orientation
    R = Q[:, None] @ R
    M = M @ Q.mT
    aligned, t = pose_outputs(X, c, R, s)
    nan = ~finite
    outs = [aligned, R, t, s, M]
    outs = [torch.where(nan.reshape(-1, *([1] * (o.dim() - 1))), torch.full_like(o, float("nan")), o) for o in outs]
    count = torch.where(nan, torch.zeros_like(count), count)
    return (*outs, count, converged & finite)
