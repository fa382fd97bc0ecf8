"""The ``implicit`` backward of GPA: the exact derivative of the converged fixed point.

Implicit function theorem on the stationarity conditions g_i = sum_p w_ip a_ip x m_p = 0 with
the output gauge (frame 1 never rotated, omega_1 = 0). The vector-Jacobian product solves one
(3F - 3) x (3F - 3) system per sequence and never forms the (3PF) x (3PF) Jacobian.
Derivation: docs/gpa.md, section "implicit".
"""
from __future__ import annotations

import torch

from .reference import _safe_reciprocal, vee
from .reference_gpa import centre_frames

# Relative Tikhonov damping of the linear solve: negligible for a well-posed fixed point, and
# keeps gradients finite where a frame's rotation is undetermined (collinear frames).
SOLVE_DAMPING = 1e-7


def _damped_solve_transposed(A, u):
    """lambda with A^T lambda = u, as (A A^T + eps^2 I)^{-1} A u, eps relative to |A|."""
    n = A.shape[-1]
    eps = SOLVE_DAMPING * A.flatten(-2).norm(dim=-1).clamp_min(torch.finfo(A.dtype).tiny)
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    lhs = A @ A.mT + (eps * eps)[..., None, None] * eye
    return torch.linalg.solve(lhs, (A @ u[..., None]))[..., 0]


def stationarity_matrix(a, m, w, inv_W_point):
    """A (B, 3F, 3F): d g_i / d omega_k at the fixed point (rows (i, x), columns (k, y))."""
    B, F, P, _ = a.shape
    # D_i = sum_p w_ip [m_p]x [a_ip]x = sum_p w_ip (a_ip m_p^T - (m_p . a_ip) I)
    outer = torch.einsum("bfp,bfpx,bpy->bfxy", w, a, m)
    inner = torch.einsum("bfp,bfpx,bpx->bf", w, a, m)
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    D = outer - inner[..., None, None] * eye
    # sum_p (w_ip w_kp / W_p) [a_ip]x [a_kp]x = sum_p b_kp b_ip^T - (b_ip . b_kp) I, b = w a / sqrt(W)
    b = (w * inv_W_point.sqrt()[:, None, :])[..., None] * a
    flat = b.permute(0, 1, 3, 2).reshape(B, 3 * F, P)
    G = (flat @ flat.mT).reshape(B, F, 3, F, 3)
    coupling = G.permute(0, 1, 3, 4, 2) - torch.diagonal(G, dim1=2, dim2=4).sum(-1)[..., None, None] * eye
    frame_eye = torch.eye(F, dtype=a.dtype, device=a.device)
    blocks = frame_eye[None, :, :, None, None] * D[:, :, None] - coupling
    return blocks.permute(0, 1, 3, 2, 4).reshape(B, 3 * F, 3 * F)


def implicit_vjp(S, w, a, R, m, g_aligned, g_R, g_t, g_mean, center: bool):
    """dL/dS for L depending on (aligned a, rotations R, translations t, mean m) at the fixed point."""
    B, F, P, _ = a.shape
    weights = torch.ones_like(a[..., 0]) if w is None else w
    inv_W_point = _safe_reciprocal(weights.sum(-2))
    v = torch.zeros_like(a) if g_aligned is None else g_aligned.clone()
    if g_mean is not None:  # m_p = sum_k w_kp a_kp / W_p
        v = v + (weights * inv_W_point[:, None, :])[..., None] * g_mean[:, None]
    u = torch.linalg.cross(a, v, dim=-1).sum(-2)  # dL/domega_i through a_ip = R_i x_ip
    c, _ = centre_frames(S, weights, center)
    g_c = torch.zeros_like(c)
    if g_R is not None:  # dR_i = [omega_i]x R_i
        u = u + vee(g_R @ R.mT - R @ g_R.mT)
    if g_t is not None and center:  # t_i = -R_i c_i
        u = u - torch.linalg.cross((R @ c[..., None])[..., 0], g_t, dim=-1)
        g_c = -(R.mT @ g_t[..., None])[..., 0]
    lam = torch.zeros_like(u)
    if F > 1:
        A = stationarity_matrix(a, m, weights, inv_W_point)
        lam_rest = _damped_solve_transposed(A[:, 3:, 3:], u.reshape(B, 3 * F)[:, 3:])
        lam = torch.cat((torch.zeros_like(u[:, :1]), lam_rest.reshape(B, F - 1, 3)), dim=1)
    # B^T lambda, in O(FP): w_kp (m_p x lambda_k - z_p), z_p = sum_i w_ip a_ip x lambda_i / W_p
    z = torch.einsum("bfp,bfpx->bpx", weights, torch.linalg.cross(a, lam[:, :, None, :].expand_as(a), dim=-1))
    z = z * inv_W_point[..., None]
    m_x_lam = torch.linalg.cross(m[:, None].expand_as(a), lam[:, :, None, :].expand_as(a), dim=-1)
    Bt_lam = weights[..., None] * (m_x_lam - z[:, None])
    g_X = torch.einsum("bkji,bkpj->bkpi", R, v - Bt_lam)
    if not center:
        return g_X
    inv_W_frame = _safe_reciprocal(weights.sum(-1))
    g_c_total = g_c - g_X.sum(-2)
    return g_X + (weights * inv_W_frame[..., None])[..., None] * g_c_total[:, :, None, :]


class _ImplicitGPA(torch.autograd.Function):
    @staticmethod
    def forward(ctx, S, w, tol, max_iter, scale, center, init_mean):
        outs = torch.ops.procrustes.gpa(S, w, tol, max_iter, scale, center, init_mean)
        aligned, R, t, s, mean, n_iter, converged = outs
        ctx.center = center
        ctx.save_for_backward(S, w, aligned, R, mean)
        ctx.mark_non_differentiable(s, n_iter, converged)
        return outs

    @staticmethod
    def backward(ctx, g_aligned, g_R, g_t, g_s, g_mean, g_n, g_c):
        S, w, aligned, R, mean = ctx.saved_tensors
        g_S = implicit_vjp(S, w, aligned, R, mean, g_aligned, g_R, g_t, g_mean, ctx.center)
        return g_S, None, None, None, None, None, None


def gpa_implicit(S, w, tol, max_iter, scale, center, init_mean):
    """The gpa op with the implicit backward (weights receive no gradient in this mode)."""
    return _ImplicitGPA.apply(S, w, tol, max_iter, scale, center, init_mean)
