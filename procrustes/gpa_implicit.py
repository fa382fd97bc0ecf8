"""The ``implicit`` backward of GPA: the exact derivative of the converged fixed point.

Implicit function theorem on the stationarity conditions g_i = sum_p w_ip a_ip x m_p = 0 with
the output gauge (frame 1 never rotated, omega_1 = 0). The vector-Jacobian product solves one
(3F - 3) x (3F - 3) symmetric system per sequence (Cholesky) and never forms the (3PF) x (3PF) Jacobian.
Derivation: docs/gpa.md, section "implicit".

Zero weights are masks: a masked point's aligned output enters the system through its weight
only (so not at all), and its own cotangent as usual, except that a zero one adds nothing (not
0 * NaN) where the aligned point is NaN.
"""
from __future__ import annotations

import torch

from ._double_backward import refuse_double_backward
from .reference import _safe_reciprocal, masked, vee, zero_weight_masks
from .reference_gpa import centre_frames, exact_unit

# Relative shift of the linear solve: negligible for a well-posed fixed point (and removed by
# one refinement step), while it keeps gradients finite where a frame's rotation is
# undetermined (collinear frames), bounded by about 2 / (SOLVE_DAMPING |A|).
SOLVE_DAMPING = 1e-7


def _cross(a, b):
    """a x b over the last dim, broadcasting without materialising expanded copies."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), -1)


def negated_gauge_reduced_system(a, m, w, inv_W_point):
    """-A^T without frame 1 (the gauge omega_1 = 0), (B, 3F-3, 3F-3), where A = dg/domega:

        A_ik = delta_ik D_i - (sum_p b_kp b_ip^T - (b_ip . b_kp) I),   b_ip = w_ip a_ip / sqrt(W_p),
        D_i = sum_p w_ip (a_ip m_p^T - (m_p . a_ip) I)

    (from [a]x[b]x = b a^T - (a . b) I). The coupling part is one Gram product of the b's.
    At a converged fixed point -A^T is symmetric positive definite."""
    a, w = a[:, 1:], w[:, 1:]
    B, n_frames, P, _ = a.shape
    n = 3 * n_frames
    b = (w * inv_W_point.sqrt()[:, None, :])[..., None] * a
    flat = b.transpose(-1, -2).reshape(B, n, P)
    G = (flat @ flat.mT).view(B, n_frames, 3, n_frames, 3)  # G[i, x, k, y] = sum_p b_ip,x b_kp,y
    H = G.permute(0, 3, 2, 1, 4).reshape(B, n, n)  # block (i, k): sum_p b_kp b_ip^T
    H4 = H.view(B, n_frames, 3, n_frames, 3)
    H4.diagonal(dim1=2, dim2=4).sub_(G.diagonal(dim1=2, dim2=4).sum(-1)[..., None])
    D = torch.einsum("bfp,bfpx,bpy->bfxy", w, a, m)
    D.diagonal(dim1=-2, dim2=-1).sub_(torch.einsum("bfp,bfpx,bpx->bf", w, a, m)[..., None])
    H4.diagonal(dim1=1, dim2=3).sub_(D.permute(0, 3, 2, 1))  # - D_i^T on the diagonal blocks
    return H


def _solve(H, u):
    """lambda with -H lambda = u (H = -A^T; H is consumed). Shifted by eps I for the Cholesky
    factorisation (LU takes over for items where it fails: a loosely converged input), then
    one refinement step against the unshifted system."""
    eps = SOLVE_DAMPING * H.flatten(-2).norm(dim=-1).clamp_min(torch.finfo(H.dtype).tiny)
    H.diagonal(dim1=-2, dim2=-1).add_(eps[..., None])  # in place: these matrices are the big ones
    L, info = torch.linalg.cholesky_ex(H)
    cholesky_ok = bool((info == 0).all())

    def solve(rhs):  # (H + eps I)^{-1} rhs
        x = torch.cholesky_solve(rhs[..., None], L)[..., 0]
        if not cholesky_ok:
            x = torch.where((info == 0)[..., None], x, torch.linalg.solve(H, rhs))
        return x

    lam = -solve(u)
    residual = u + (H @ lam[..., None])[..., 0] - eps[..., None] * lam  # u - A^T lam, unshifted
    return lam - solve(residual)


def implicit_vjp(S, w, a, R, m, g_aligned, g_R, g_t, g_mean, center: bool):
    """dL/dS for L depending on (aligned a, rotations R, translations t, mean m) at the fixed point."""
    B, F, P, _ = a.shape
    weights, keep = zero_weight_masks(w)
    weights = torch.ones_like(a[..., 0]) if weights is None else weights
    inv_W_point = _safe_reciprocal(weights.sum(-2))
    v = torch.zeros_like(a) if g_aligned is None else g_aligned.clone()
    if g_mean is not None:  # m_p = sum_k w_kp a_kp / W_p
        v = v + (weights * inv_W_point[:, None, :])[..., None] * g_mean[:, None]
    a_used = a if keep is None else masked(keep | (v != 0).any(-1), a)  # unused masked outputs: nothing
    a = masked(keep, a)  # every other use of a is weighted
    u = _cross(a_used, v).sum(-2)  # dL/domega_i through a_ip = R_i x_ip
    c, _ = centre_frames(S, weights, center)
    g_c = torch.zeros_like(c)
    if g_R is not None:  # dR_i = [omega_i]x R_i
        u = u + vee(g_R @ R.mT - R @ g_R.mT)
    if g_t is not None and center:  # t_i = -R_i c_i
        u = u - _cross((R @ c[..., None])[..., 0], g_t)
        g_c = -(R.mT @ g_t[..., None])[..., 0]
    lam = torch.zeros_like(u)
    if F > 1:
        H = negated_gauge_reduced_system(a, m, weights, inv_W_point)
        lam_rest = _solve(H, u.reshape(B, 3 * F)[:, 3:])
        lam = torch.cat((torch.zeros_like(u[:, :1]), lam_rest.reshape(B, F - 1, 3)), dim=1)
    # B^T lambda, in O(FP): w_kp (m_p x lambda_k - z_p), z_p = sum_i w_ip a_ip x lambda_i / W_p
    lam_b = lam[:, :, None, :]
    z = torch.einsum("bfp,bfpx->bpx", weights, _cross(a, lam_b)) * inv_W_point[..., None]
    Bt_lam = weights[..., None] * (_cross(m[:, None], lam_b) - z[:, None])
    g_X = torch.einsum("bkji,bkpj->bkpi", R, v - Bt_lam)
    if not center:
        return g_X
    inv_W_frame = _safe_reciprocal(weights.sum(-1))
    g_c_total = g_c - g_X.sum(-2)
    return g_X + (weights * inv_W_frame[..., None])[..., None] * g_c_total[:, :, None, :]


class _ImplicitGPA(torch.autograd.Function):
    """Returns the fused forward's outputs unchanged and attaches the implicit backward."""

    @staticmethod
    def forward(ctx, S, w, center, aligned, R, t, s, mean, n_iter, converged):
        ctx.center = center
        ctx.save_for_backward(S, w, aligned, R, mean)
        ctx.mark_non_differentiable(s, n_iter, converged)
        return aligned, R, t, s, mean, n_iter, converged

    @staticmethod
    def backward(ctx, g_aligned, g_R, g_t, g_s, g_mean, g_n, g_c):
        S, w, aligned, R, mean = ctx.saved_tensors
        with torch.no_grad():  # first order only: a second derivative is refused, not approximated
            # The system is quadratic in the points: solve it on the points times an exact power
            # of two per sequence, so that it neither over- nor underflows at any magnitude. The
            # VJP is unchanged when S, aligned and mean are scaled by d and g_R by d too (R is
            # scale-free, so its derivative in the points scales by 1/d).
            down, _ = exact_unit(aligned, None if w is None else w != 0)
            d = down[:, None, None, None]
            g_S = implicit_vjp(S * d, w, aligned * d, R, mean * d[:, 0], g_aligned,
                               None if g_R is None else g_R * d, g_t, g_mean, ctx.center)
        g_S = refuse_double_backward(g_S, "implicit", S, g_aligned, g_R, g_t, g_mean)
        return (g_S,) + (None,) * 9


def implicit(S, w, fixed_point, options):
    """The fused forward's outputs ``fixed_point`` with the implicit backward attached (exact
    derivative of the converged fixed point; scale=False). Weights receive no gradient in this
    mode: gpa() refuses weights that require grad (the registry's ``weight_grad=False``)."""
    return _ImplicitGPA.apply(S, w, bool(options.center), *fixed_point)
