"""The ``implicit`` backward of GPA for points of any dimension D (serves every D != 3; in 2-D
only where the compiled op gpa_implicit_backward does not, or leaves a sequence unsolved:
csrc/core/gpa_implicit2d.h, gpa_implicit.backward_vjp).

The same implicit-function-theorem derivative as procrustes/gpa_implicit.py, with so(D) in
place of the cross products: the stationarity conditions are that the skew part of
N_i = sum_p w_ip m_p a_ip^T vanishes for every frame, written in the orthonormal skew basis
E_1..E_k, k = D (D - 1) / 2, of polar_nd.skew_basis, and a frame's rotation is perturbed as
R_i -> exp(Omega_i) R_i with Omega_i = sum_alpha omega_i,alpha E_alpha. In the output gauge
(omega_1 = 0) the vector-Jacobian product solves one symmetric k (F - 1) system per sequence:
k x k block diagonal minus a Gram product through the mean, as in 3-D. It is assembled and
solved densely, as gpa_implicit._dense_solve does for D = 3 (same shift, Cholesky with an LU
fallback, one refinement step). Derivation: docs/derivations.md, section 7.

Nothing here is specific to D != 3: at D = 3 it is the 3-D mode in another basis of so(3), and
the tests check that it gives the 3-D mode's gradients.

Everything is computed in float64 (polar_nd.solve_dtype: float32 on MPS), for narrower inputs
too, and the gradient is returned in the input's dtype: these are torch ops over tensors of
size O(F P D + (k F)^2), and the forward of D != 3 runs in float64 anyway.

Zero weights are masks as in 3-D: a masked point enters the system and every weighted sum
through its weight only, so not at all, and its own aligned output's cotangent reaches it
through its frame's pose; a zero cotangent there adds exactly nothing (not 0 * NaN).
"""
from __future__ import annotations

import torch

from . import gpa_implicit
from .polar_nd import skew_basis, solve_dtype
from .reference import _safe_reciprocal, masked, zero_weight_masks
from .reference_gpa import exact_unit


def skew_coordinates(Y, E):
    """<E_alpha, Y> for every basis element, (..., D, D) -> (..., k): the coordinates of Y's skew
    part (the symmetric part is orthogonal to every E_alpha)."""
    return torch.einsum("axy,...xy->...a", E, Y)


def from_skew_coordinates(c, E):
    """sum_alpha c_alpha E_alpha, (..., k) -> (..., D, D)."""
    return torch.einsum("...a,axy->...xy", c, E)


def negated_gauge_reduced_system(a, m, w, inv_W_point, E):
    """H = -A^T without frame 1 (the gauge omega_1 = 0), (B, k(F-1), k(F-1)), rows (frame, alpha),
    where A = dg/domega, g_i,alpha = sum_p w_ip m_p^T E_alpha a_ip:

        H_ik = delta_ik Delta_i - sum_p K_ip^T K_kp,
        Delta_i[alpha, beta] = -sum_p w_ip m_p^T E_beta E_alpha a_ip,
        K_ip = [E_1 b_ip, ..., E_k b_ip] (D x k),   b_ip = w_ip a_ip / sqrt(W_p).

    Delta_i is the Hessian of frame i's own fit with the mean held fixed, and the Gram part what
    the mean moving with the frames takes away. At a converged fixed point H is symmetric
    positive definite (for D = 3 it is gpa_implicit's system in another basis of so(3))."""
    a, w = a[:, 1:], w[:, 1:]
    B, n, P, D = a.shape
    k = E.shape[0]
    b = (w * inv_W_point.sqrt()[:, None, :])[..., None] * a
    K = torch.einsum("axy,bipy->biapx", E, b).reshape(B, n * k, P * D)  # K[(i, alpha), (p, x)] = (E_alpha b_ip)_x
    H = -(K @ K.mT)
    T = torch.einsum("bip,bipx,bpy->bixy", w, a, m)  # T_i = sum_p w_ip a_ip m_p^T
    Delta = -torch.einsum("cxy,ayz,bizx->biac", E, E, T)  # -tr(E_beta E_alpha T_i) at [alpha, beta]
    H.view(B, n, k, n, k).diagonal(dim1=1, dim2=3).add_(Delta.permute(0, 2, 3, 1))
    return H


def dense_solve(H, u, k):
    """lambda with -H lambda = u (H is consumed): gpa_implicit._dense_solve for k x k blocks.
    Shifted by eps I, eps = SOLVE_DAMPING |blockdiag(H)|_F (gpa_implicit._shift, the 3-D
    convention), factored by Cholesky; the items where that fails (a loosely converged input,
    an indefinite system) by LU, which does not raise on a singular item; then one refinement
    step against the unshifted system."""
    B, N, _ = H.shape
    n = N // k
    diagonal_blocks = H.view(B, n, k, n, k).diagonal(dim1=1, dim2=3)
    eps = gpa_implicit._shift(diagonal_blocks.flatten(1).norm(dim=-1))
    H.diagonal(dim1=-2, dim2=-1).add_(eps[..., None])
    L, info = torch.linalg.cholesky_ex(H)
    failed = (info != 0).nonzero()[:, 0]
    if failed.numel():
        LU, pivots, _ = torch.linalg.lu_factor_ex(H[failed])

    def solve(rhs):  # (H + eps I)^{-1} rhs
        x = torch.cholesky_solve(rhs[..., None], L)[..., 0]
        if failed.numel():
            x[failed] = torch.linalg.lu_solve(LU, pivots, rhs[failed][..., None])[..., 0]
        return x

    lam = -solve(u)
    residual = u + (H @ lam[..., None])[..., 0] - eps[..., None] * lam  # u - A^T lam, unshifted
    return lam - solve(residual)


def implicit_vjp(w, a, R, t, m, g_aligned, g_R, g_t, g_mean, center: bool):
    """dL/dS (B, F, P, D) for L depending on (aligned a, rotations R, translations t, mean m) at
    the fixed point, in the dtype of ``a`` (everything here in one dtype; see torch_backward).

    With v_ip = dL/da_ip (plus w_ip dL/dm_p / W_p from the mean) and
    u_i,alpha = <E_alpha, sum_p v_ip a_ip^T + G_R,i R_i^T + g_t,i t_i^T>, solve A^T lambda = u
    (lambda_1 = 0), Lambda_k = sum_alpha lambda_k,alpha E_alpha; then
    dL/dx~_kp = R_k^T (v_kp - w_kp (z_p - Lambda_k m_p)), z_p = sum_i w_ip Lambda_i a_ip / W_p,
    and back through the centring."""
    B, F, P, D = a.shape
    E = skew_basis(D, a.dtype, a.device)
    k = E.shape[0]
    w, keep = zero_weight_masks(w)
    weights = torch.ones_like(a[..., 0]) if w is None else w
    W_point, W_frame = weights.sum(-2), weights.sum(-1)
    inv_W_point = _safe_reciprocal(W_point)
    v = g_aligned
    if g_mean is not None:  # m_p = sum_k w_kp a_kp / W_p
        g_m = weights[..., None] * (g_mean * inv_W_point[..., None])[:, None]
        v = g_m if v is None else v + g_m
    # A masked point's aligned output is used only where its cotangent is not zero: nothing else
    # may read it (it is NaN where the point is).
    a_used = a if keep is None or v is None else masked(keep | (v != 0).any(-1), a)
    a = masked(keep, a)
    Y = a.new_zeros(B, F, D, D)
    if v is not None:
        Y = Y + v.mT @ a_used
    if g_R is not None:
        Y = Y + g_R @ R.mT
    g_c = None
    if g_t is not None and center:  # t_i = -R_i c_i, so dt_i = Omega_i t_i - R_i dc_i
        Y = Y + g_t[..., :, None] * t[..., None, :]
        g_c = -(R.mT @ g_t[..., None])[..., 0]
    u = skew_coordinates(Y, E)
    lam = torch.zeros_like(u)
    if F > 1:
        H = negated_gauge_reduced_system(a, m, weights, inv_W_point, E)
        lam[:, 1:] = dense_solve(H, u[:, 1:].reshape(B, -1), k).view(B, F - 1, k)
    Lam = from_skew_coordinates(lam, E)  # (B, F, D, D)
    wa = weights[..., None] * a
    z = torch.einsum("bixy,bipy->bpx", Lam, wa) * inv_W_point[..., None]
    # As rows: (Lambda_k m_p)^T = -m_p^T Lambda_k, and (R_k^T y)^T = y^T R_k.
    coupling = weights[..., None] * (z[:, None] + m[:, None] @ Lam)
    g_X = -coupling @ R if v is None else (v - coupling) @ R
    if center:  # x~_kp = x_kp - c_k, c_k = sum_q w_kq x_kq / W_k
        h = -g_X.sum(-2) if g_c is None else g_c - g_X.sum(-2)
        g_X = g_X + weights[..., None] * (h * _safe_reciprocal(W_frame)[..., None])[:, :, None, :]
    return g_X


def torch_backward(w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean, center: bool):
    """dL/dS in aligned's dtype, computed in solve_dtype (float64 but on MPS). As
    gpa_implicit.torch_backward, on the points times an exact power of two per sequence (the
    system is quadratic in the points: no over- or underflow at any magnitude); the VJP is
    unchanged when aligned, t, mean and g_R are scaled alike."""
    out_dtype = aligned.dtype
    wide = solve_dtype(aligned.device)
    cast = lambda x: None if x is None else x.to(wide)  # noqa: E731
    w, aligned, R, t, mean, g_aligned, g_R, g_t, g_mean = map(cast, (w, aligned, R, t, mean, g_aligned, g_R, g_t,
                                                                    g_mean))
    down, _ = exact_unit(aligned, None if w is None else w != 0)
    d = down[:, None, None, None]
    g_S = implicit_vjp(w, aligned * d, R, t * d[:, 0], mean * d[:, 0], g_aligned,
                       None if g_R is None else g_R * d, g_t, g_mean, center)
    return g_S.to(out_dtype)
