"""Pure-PyTorch oracle: the naive methods the compiled kernels are checked against, and the
small torch helpers the ops' reference kernels share.

* ``*_svd``: the naive methods built on ``torch.linalg.svd`` (what users write by hand, and the
  benchmark baseline). Autograd through them is the generic SVD backward, which is NaN on
  repeated or vanishing singular values; the library never uses it for gradients.
* helpers (``hat``, ``vee``, the zero-weight masks, ``weighted_moments``, the damped
  reciprocals and solves).

Each op's backward twin and smooth double-backward form live with the op, in
``procrustes.ops``. Shapes follow the flattened op convention but any leading dims work:
M (..., 3, 3), X and Y (..., P, 3), weights (..., P); factors as in ``procrustes._layout``.
The math is derived in docs/derivations.md.
"""
from __future__ import annotations

import torch

from . import _layout

# ---------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------
def vee(S: torch.Tensor) -> torch.Tensor:
    """(S32, S13, S21): the axial vector of the skew part of S times two, for skew S its axis."""
    return torch.stack((S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]), dim=-1)


def hat(w: torch.Tensor) -> torch.Tensor:
    """The cross-product matrix [w]x, so that hat(w) @ v = w x v."""
    zero = torch.zeros_like(w[..., 0])
    w1, w2, w3 = w.unbind(-1)
    rows = (
        torch.stack((zero, -w3, w2), -1),
        torch.stack((w3, zero, -w1), -1),
        torch.stack((-w2, w1, zero), -1),
    )
    return torch.stack(rows, dim=-2)


def _nan_where(bad: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Sets the batch items flagged in `bad` (shape = leading dims of x) to NaN."""
    mask = bad.reshape(bad.shape + (1,) * (x.dim() - bad.dim()))
    return torch.where(mask, torch.full_like(x, float("nan")), x)


def _safe_reciprocal(x: torch.Tensor) -> torch.Tensor:
    """1/x where x > 0, else 0 (the empty-problem convention), without NaN in either branch."""
    positive = x > 0
    return torch.where(positive, 1.0 / torch.where(positive, x, torch.ones_like(x)), torch.zeros_like(x))


def zero_weight_masks(weights):
    """Zero weights as masks (docs/api.md): (w, keep) with keep = (weights != 0) and w equal to
    the weights but with gradient 0 where they are 0 (a mask is not a variable); (None, None)
    for None. A NaN weight is not 0: it still poisons its item."""
    if weights is None:
        return None, None
    keep = weights != 0
    return torch.where(keep, weights, torch.zeros_like(weights)), keep


def masked(keep, x):
    """x (..., P, 3) with the points where ``keep`` (..., P) is False replaced by 0; x itself if
    keep is None. Selected before any arithmetic: torch.where over a NaN branch would still give
    NaN gradients (0 * NaN) to whatever produced it, and NaN * 0 in a sum is NaN too."""
    return x if keep is None else torch.where(keep[..., None], x, torch.zeros_like(x))


def weighted_moments(X, Y, weights):
    """Weight sum W, means, centred points, covariance M = sum w (y - ybar)(x - xbar)^T and
    var(X) = sum w |x - xbar|^2. All weights zero: means are 0 (the documented convention).
    Zero weights are masks: those points are 0 in the centred Xc, Yc and reach nothing, even
    where their coordinates are NaN or Inf; the returned w has gradient 0 there."""
    w, keep = zero_weight_masks(weights)
    w = torch.ones_like(X[..., 0]) if w is None else w
    W = w.sum(-1)
    inv_W = _safe_reciprocal(W)
    x_mean = (w[..., None] * masked(keep, X)).sum(-2) * inv_W[..., None]
    y_mean = (w[..., None] * masked(keep, Y)).sum(-2) * inv_W[..., None]
    Xc = masked(keep, X - x_mean[..., None, :])
    Yc = masked(keep, Y - y_mean[..., None, :])
    M = (w[..., None] * Yc).mT @ Xc
    x_var = (w * Xc.square().sum(-1)).sum(-1)
    return w, W, x_mean, y_mean, Xc, Yc, M, x_var


def _umeyama_scale(trace_RtM, x_var, scale: bool):
    if not scale:
        return torch.ones_like(x_var)
    return torch.where(x_var > 0, trace_RtM * _safe_reciprocal(x_var), torch.ones_like(x_var))


# ---------------------------------------------------------------------------------------------
# forward references (naive SVD)
# ---------------------------------------------------------------------------------------------
def special_procrustes_svd(M: torch.Tensor, allow_reflection: bool = False):
    """Nearest rotation (or orthogonal matrix) by ``torch.linalg.svd``: R = U diag(1, 1, d) V^T.

    Returns (R, factors) with factors = [V; sigma'] (..., 4, 3), sigma' = (s1, s2, d s3).
    Non-finite items give NaN (LAPACK would otherwise fail on the whole batch)."""
    bad = ~torch.isfinite(M).all(-1).all(-1)
    eye = torch.eye(3, dtype=M.dtype, device=M.device).expand_as(M)
    U, S, Vh = torch.linalg.svd(torch.where(bad[..., None, None], eye, M))
    if allow_reflection:
        d = torch.ones_like(S[..., 2])
    else:
        d = torch.where(torch.linalg.det(U @ Vh) < 0, -torch.ones_like(S[..., 2]), torch.ones_like(S[..., 2]))
    signs = torch.stack((torch.ones_like(d), torch.ones_like(d), d), -1)
    R = (U * signs[..., None, :]) @ Vh
    factors = _layout.POLAR.pack(V=Vh.mT, sigma_p=S * signs)
    return _nan_where(bad, R), _nan_where(bad, factors)


def kabsch_factors(polar_factors, x_mean, y_mean, weight_sum, x_var, masked_items=None):
    """kabsch's saved state, ``_layout.KABSCH``; ``masked_items``: the items with a zero weight."""
    L = _layout.POLAR
    masked_items = torch.zeros_like(x_var) if masked_items is None else masked_items.to(x_var.dtype)
    return _layout.KABSCH.pack(
        V=L.get(polar_factors, "V"), sigma_p=L.get(polar_factors, "sigma_p"),
        x_mean=x_mean, y_mean=y_mean, weight_sum=weight_sum, x_var=x_var, masked=masked_items,
    )  # fmt: skip


def kabsch_svd(X, Y, weights=None, scale: bool = False, allow_reflection: bool = False):
    """Naive weighted Kabsch/Umeyama: returns (R, t, s, factors), aligned = s X R^T + t."""
    _, W, x_mean, y_mean, _, _, M, x_var = weighted_moments(X, Y, weights)
    R, polar_factors = special_procrustes_svd(M, allow_reflection)
    s = _umeyama_scale(polar_factors[..., 3, :].sum(-1), x_var, scale)
    t = y_mean - s[..., None] * (R @ x_mean[..., None])[..., 0]
    masked_items = None if weights is None else (weights == 0).any(-1)
    factors = kabsch_factors(polar_factors, x_mean, y_mean, W, x_var, masked_items)
    bad = torch.isnan(R).any(-1).any(-1) | ~torch.isfinite(x_var + x_mean.sum(-1) + y_mean.sum(-1) + W)
    return _nan_where(bad, R), _nan_where(bad, t), _nan_where(bad, s), _nan_where(bad, factors)


# ---------------------------------------------------------------------------------------------
# damped inverses shared by the backward twins and composites (procrustes.ops)
# ---------------------------------------------------------------------------------------------
def damped_reciprocal(t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """t / (t^2 + eps^2): 1/t away from zero, bounded by 1/(2 eps), 0 at t = eps = 0."""
    den = t * t + eps * eps
    return t * _safe_reciprocal(den)


def damped_symmetric_solve(K, b, eps):
    """K (K^2 + eps^2 I)^{-1} b for symmetric PSD 3x3 K: K^{-1} b damped like ``damped_reciprocal``.

    Scaled by tr(K) first so that float32 neither under- nor overflows in the determinant; the
    scale cancels exactly, so detaching it does not change any derivative."""
    c = K.diagonal(dim1=-2, dim2=-1).sum(-1).detach()
    c = torch.where(c > 0, c, torch.ones_like(c))
    Kn = K / c[..., None, None]
    eps_n = (eps / c)[..., None, None]
    Q = Kn @ Kn + eps_n * eps_n * torch.eye(3, dtype=K.dtype, device=K.device)
    q0, q1, q2 = Q.unbind(-1)
    adj_rows = torch.stack((torch.linalg.cross(q1, q2), torch.linalg.cross(q2, q0), torch.linalg.cross(q0, q1)), -2)
    det = (q0 * torch.linalg.cross(q1, q2)).sum(-1)
    rhs = (Kn @ b[..., None])[..., 0]
    return (adj_rows @ rhs[..., None])[..., 0] * _safe_reciprocal(det)[..., None] / c[..., None]
