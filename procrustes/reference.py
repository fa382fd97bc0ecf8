"""Pure-PyTorch reference implementations: the oracle for parity tests and the fallback kernels.

Three kinds of function live here:

* ``*_svd``: the naive methods built on ``torch.linalg.svd`` (what users write by hand, and the
  benchmark baseline). Autograd through them is the generic SVD backward, which is NaN on
  repeated or vanishing singular values; the library never uses it for gradients.
* ``*_from_factors``: line-by-line twins of the C++ backward kernels (csrc/core), in torch ops.
* ``polar_vjp`` and ``kabsch_composite``: the same derivatives written differently, as smooth
  functions of the op's inputs, so autograd can differentiate them once more. They implement
  the double backward (see ``_registration``).

Shapes follow the flattened op convention but any leading dims work: M (..., 3, 3),
X and Y (..., P, 3), weights (..., P), factors (..., 4, 3) = [V; sigma'].
The math is derived in docs/derivations.md.
"""
from __future__ import annotations

import torch

# Same constant as csrc/core/polar3.h: eps = POLAR_DAMPING * ||M||_F.
POLAR_DAMPING = 1e-5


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


def weighted_moments(X, Y, weights):
    """Weight sum W, means, centred points, covariance M = sum w (y - ybar)(x - xbar)^T and
    var(X) = sum w |x - xbar|^2. All weights zero: means are 0 (the documented convention)."""
    w = torch.ones_like(X[..., 0]) if weights is None else weights
    W = w.sum(-1)
    inv_W = _safe_reciprocal(W)
    x_mean = (w[..., None] * X).sum(-2) * inv_W[..., None]
    y_mean = (w[..., None] * Y).sum(-2) * inv_W[..., None]
    Xc = X - x_mean[..., None, :]
    Yc = Y - y_mean[..., None, :]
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
    factors = torch.cat((Vh.mT, (S * signs)[..., None, :]), dim=-2)
    return _nan_where(bad, R), _nan_where(bad, factors)


def kabsch_factors(polar_factors, x_mean, y_mean, weight_sum, x_var):
    """kabsch's saved state (..., 7, 3): [V; sigma'; xbar; ybar; (W, var(X), 0)]."""
    stats = torch.stack((weight_sum, x_var, torch.zeros_like(x_var)), -1)
    return torch.cat((polar_factors, x_mean[..., None, :], y_mean[..., None, :], stats[..., None, :]), dim=-2)


def kabsch_svd(X, Y, weights=None, scale: bool = False, allow_reflection: bool = False):
    """Naive weighted Kabsch/Umeyama: returns (R, t, s, factors), aligned = s X R^T + t."""
    _, W, x_mean, y_mean, _, _, M, x_var = weighted_moments(X, Y, weights)
    R, polar_factors = special_procrustes_svd(M, allow_reflection)
    s = _umeyama_scale(polar_factors[..., 3, :].sum(-1), x_var, scale)
    t = y_mean - s[..., None] * (R @ x_mean[..., None])[..., 0]
    factors = kabsch_factors(polar_factors, x_mean, y_mean, W, x_var)
    bad = torch.isnan(R).any(-1).any(-1) | ~torch.isfinite(x_var + x_mean.sum(-1) + y_mean.sum(-1) + W)
    return _nan_where(bad, R), _nan_where(bad, t), _nan_where(bad, s), _nan_where(bad, factors)


# ---------------------------------------------------------------------------------------------
# backward twins of the C++ kernels
# ---------------------------------------------------------------------------------------------
def damped_reciprocal(t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """t / (t^2 + eps^2): 1/t away from zero, bounded by 1/(2 eps), 0 at t = eps = 0."""
    den = t * t + eps * eps
    return t * _safe_reciprocal(den)


def polar_vjp_from_factors(grad_R, R, factors):
    """dL/dM = U' [(H - H^T) * d(sigma'_i + sigma'_j)] V^T with U' = R V, H = U'^T G V."""
    V = factors[..., :3, :]
    sigma_p = factors[..., 3, :]
    Up = R @ V
    H = Up.mT @ grad_R @ V
    eps = POLAR_DAMPING * sigma_p.norm(dim=-1)
    pair_sums = sigma_p[..., :, None] + sigma_p[..., None, :]
    Omega = (H - H.mT) * damped_reciprocal(pair_sums, eps[..., None, None])
    return Up @ Omega @ V.mT


def kabsch_vjp_from_factors(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale: bool):
    """Gradients (X, Y, weights) of kabsch from its saved factors, in one pass over the points;
    weights' gradient is empty when weights is None."""
    w = torch.ones_like(X[..., 0]) if weights is None else weights
    x_mean, y_mean = factors[..., 4, :], factors[..., 5, :]
    W, x_var = factors[..., 6, 0], factors[..., 6, 1]
    Xc = X - x_mean[..., None, :]
    Yc = Y - y_mean[..., None, :]
    grad_R_total = grad_R - s[..., None, None] * grad_t[..., :, None] * x_mean[..., None, :]
    grad_x_mean = -s[..., None] * (R.mT @ grad_t[..., None])[..., 0]
    grad_y_mean = grad_t
    grad_M = polar_vjp_from_factors(grad_R_total, R, factors[..., :4, :])
    use_scale = (x_var > 0) & scale
    inv_var = torch.where(use_scale, _safe_reciprocal(x_var), torch.zeros_like(x_var))
    grad_s_total = grad_s - (grad_t * (R @ x_mean[..., None])[..., 0]).sum(-1)
    grad_M = grad_M + (grad_s_total * inv_var)[..., None, None] * R
    grad_var = -grad_s_total * s * inv_var
    inv_W = _safe_reciprocal(W)
    ax = (inv_W[..., None] * grad_x_mean)[..., None, :]
    ay = (inv_W[..., None] * grad_y_mean)[..., None, :]
    grad_X = w[..., None] * (Yc @ grad_M + 2.0 * grad_var[..., None, None] * Xc + ax)
    grad_Y = w[..., None] * (Xc @ grad_M.mT + ay)
    if weights is None:
        grad_w = X.new_empty(0)
    else:
        grad_w = (
            ((Yc @ grad_M) * Xc).sum(-1)
            + grad_var[..., None] * Xc.square().sum(-1)
            + (Xc * ax).sum(-1)
            + (Yc * ay).sum(-1)
        )
    return grad_X, grad_Y, grad_w


# ---------------------------------------------------------------------------------------------
# smooth formulations used for the double backward
# ---------------------------------------------------------------------------------------------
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


def polar_vjp(grad_R, M, allow_reflection: bool = False):
    """dL/dM = R [h]x with h = (tr(Y) I - Y)^{-1} vee(R^T G - G^T R), Y = sym(R^T M).

    tr(Y) I - Y has eigenvalues sigma'_i + sigma'_j, so this equals ``polar_vjp_from_factors``
    (same damping); unlike it, it is a smooth function of (grad_R, M), with R from the
    differentiable op. Runs in float64 whatever the input dtype: near a singular K the
    damping eps^2 sits far below float32 rounding of K^2."""
    dtype = M.dtype
    M = M.double()
    grad_R = grad_R.double()
    R = torch.ops.procrustes.special_procrustes(M, allow_reflection)[0]
    Y = R.mT @ M
    Y = 0.5 * (Y + Y.mT)
    eye = torch.eye(3, dtype=M.dtype, device=M.device)
    K = Y.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye - Y
    g = vee(R.mT @ grad_R - grad_R.mT @ R)
    eps = POLAR_DAMPING * M.detach().flatten(-2).norm(dim=-1)
    return (R @ hat(damped_symmetric_solve(K, g, eps))).to(dtype)


def kabsch_composite(X, Y, weights=None, scale: bool = False, allow_reflection: bool = False):
    """(R, t, s) of kabsch from torch ops and the differentiable special_procrustes op."""
    _, _, x_mean, y_mean, _, _, M, x_var = weighted_moments(X, Y, weights)
    R = torch.ops.procrustes.special_procrustes(M, allow_reflection)[0]
    # tr(R^T M) = sum(sigma'); its derivative in M is R, as R is stationary.
    s = _umeyama_scale((R * M).sum((-2, -1)), x_var, scale)
    t = y_mean - s[..., None] * (R @ x_mean[..., None])[..., 0]
    return R, t, s


# ---------------------------------------------------------------------------------------------
# fallback kernels (registered by _backend when the extension is missing)
# ---------------------------------------------------------------------------------------------
def _check_weights_non_negative(weights):
    if weights is not None and bool((weights < 0).any()):
        raise ValueError("kabsch: weights must be non-negative; got a negative weight")


def special_procrustes_kernel(M, allow_reflection):
    R, factors = special_procrustes_svd(M, allow_reflection)
    return R.contiguous(), factors.contiguous()


def special_procrustes_backward_kernel(grad_R, M, R, factors, allow_reflection):
    return polar_vjp_from_factors(grad_R.to(R.dtype), R, factors).contiguous()


def kabsch_kernel(X, Y, weights, scale, allow_reflection):
    _check_weights_non_negative(weights)
    return tuple(o.contiguous() for o in kabsch_svd(X, Y, weights, scale, allow_reflection))


def kabsch_backward_kernel(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale, allow_reflection):
    outs = kabsch_vjp_from_factors(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale)
    return tuple(o.contiguous() for o in outs)
