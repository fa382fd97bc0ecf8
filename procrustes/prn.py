"""The PRN gradient (Park, Lee, Kwak, "Procrustean Regression Networks", ECCV 2020).

PRN differentiates the GPA-aligned shapes with respect to the inputs by implicit
differentiation of the GPA optimality conditions, with the gauge fixed by sum_i omega_i = 0.
Two implementations of the same math (docs/prn.md):

* ``prn_dense_jacobian``: faithful to the published method and its MATLAB code: the dense
  (3PF) x (3PF) Jacobian J = (C A^+ B + I) blockdiag_i(T kron R_i), then dL/dS = (dL/dS^)^T J.
* ``prn_vjp``: the same derivative as a vector-Jacobian product without J: one 3F x 3F solve.

Notation maps to the library's layout as follows: PRN's X~_i (3 x P, columns = points) is our
aligned frame a_i (P x 3, rows = points), and PRN's column-major vec(X~_i) is the row-major
flattening of a_i. PRN has no weights and no scale, and always centres the frames.
"""
from __future__ import annotations

import torch

from ._double_backward import refuse_double_backward
from .reference import hat
from .reference_gpa import exact_unit


def _gauge_rows(F, dtype, device):
    return torch.eye(3, dtype=dtype, device=device).repeat(1, F)  # [I I ... I]: sum_i omega_i = 0


def prn_A(a):
    """A ((..., 3F+3) x 3F) of the linearised optimality conditions A w = B d, for aligned
    frames a (..., F, P, 3)."""
    F = a.shape[-3]
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    g = a.sum(-3, keepdim=True) - a  # g_ip = sum_{k != i} a_kp (PRN's G_i columns)
    M = torch.einsum("...ipx,...ipy->...ixy", a, g)  # M_i = X~_i G_i^T
    N = torch.einsum("...ipx,...kpy->...ikxy", a, a)  # N_ik = X~_i X~_k^T
    trace = lambda X: X.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye  # noqa: E731
    frame_eye = torch.eye(F, dtype=a.dtype, device=a.device)[:, :, None, None]
    # diagonal blocks tr(M_i) I - M_i, off-diagonal blocks N_ik^T - tr(N_ik) I
    blocks = frame_eye * (trace(M) - M)[..., :, None, :, :] + (1 - frame_eye) * (N.mT - trace(N))
    A = blocks.transpose(-3, -2).reshape(*a.shape[:-3], 3 * F, 3 * F)
    gauge = _gauge_rows(F, a.dtype, a.device).expand(*a.shape[:-3], 3, 3 * F)
    return torch.cat((A, gauge), -2)


def prn_B(a):
    """B ((3F+3) x 3PF) for one sequence a (F, P, 3): in row block i, the columns of d_k at
    point p hold -[g_ip]x if k == i, else +[x~_ip]x; the gauge rows are zero."""
    F, P, _ = a.shape
    g = a.sum(0, keepdim=True) - a
    hat_a = hat(a)[:, None].expand(F, F, P, 3, 3)
    hat_g = hat(g)[:, None].expand(F, F, P, 3, 3)
    frame_eye = torch.eye(F, dtype=a.dtype, device=a.device)[:, :, None, None, None]
    blocks = frame_eye * (-hat_g) + (1 - frame_eye) * hat_a  # (i, k, p, 3, 3)
    B = blocks.permute(0, 3, 1, 2, 4).reshape(3 * F, 3 * P * F)
    return torch.cat((B, B.new_zeros(3, 3 * P * F)), 0)


def prn_matrices(a):
    """(A, B) for one sequence of aligned frames a (F, P, 3)."""
    return prn_A(a), prn_B(a)


def prn_dense_jacobian(a, R):
    """J = d vec(X~) / d vec(X) (3PF x 3PF) for one sequence, built as in PRN's code:
    J = (C A^+ B + I) blockdiag_i(T kron R_i). Cost O(F^3 P + P^3 F^2), memory O(P^2 F^2)."""
    F, P, _ = a.shape
    n = 3 * P * F
    A, B = prn_matrices(a)
    A_pinv_B = torch.linalg.lstsq(A, B).solution  # (3F, 3PF); MATLAB's A\B
    # C: block i stacks -[x~_ip]x, so that vec([w]x X~_i) = C_i w.
    C = torch.zeros(F, P, 3, F, 3, dtype=a.dtype, device=a.device)
    idx = torch.arange(F, device=a.device)
    C[idx, :, :, idx, :] = -hat(a)
    K = C.reshape(n, 3 * F) @ A_pinv_B + torch.eye(n, dtype=a.dtype, device=a.device)
    T = torch.eye(P, dtype=a.dtype, device=a.device) - 1.0 / P
    J = torch.empty_like(K)
    for i in range(F):  # K @ blockdiag(T kron R_i), one 3P-wide block at a time
        cols = slice(3 * P * i, 3 * P * (i + 1))
        J[:, cols] = K[:, cols] @ torch.kron(T, R[i])
    return J


def _solve_normal_equations(AtA, rhs):
    """(A^T A)^{-1} rhs per sequence; where A^T A is singular (an all-zero padding sequence, a
    collapsed frame) the pseudo-inverse solution instead, as PRN's A^+ would give, so one
    degenerate sequence cannot fail the solve of the whole batch."""
    solution, info = torch.linalg.solve_ex(AtA, rhs)
    singular = info != 0
    if bool(singular.any()):
        solution = solution.clone()
        solution[singular] = torch.linalg.pinv(AtA[singular], hermitian=True) @ rhs[singular]
    return solution


def prn_vjp(a, R, v):
    """dL/dS from v = dL/d aligned, batched (B, F, P, 3), with no dense J:
    u_i = sum_p x~_ip x v_ip; w = (A^+)^T u = A (A^T A)^{-1} u;
    z_ip = g_ip x w_i - sum_{k != i} x~_kp x w_k; dL/dX_i = T (V_i + Z_i) R_i (rows)."""
    Bn, F, P, _ = a.shape
    u = torch.linalg.cross(a, v, dim=-1).sum(-2).reshape(Bn, 3 * F)
    A = prn_A(a)
    w = (A @ _solve_normal_equations(A.mT @ A, u[..., None]))[..., : 3 * F, 0].reshape(Bn, F, 3)
    g = a.sum(1, keepdim=True) - a
    wb = w[:, :, None, :].expand_as(a)
    a_x_w = torch.linalg.cross(a, wb, dim=-1)
    z = torch.linalg.cross(g, wb, dim=-1) - (a_x_w.sum(1, keepdim=True) - a_x_w)
    grad = (v + z) @ R  # rows: R_i^T (v + z)
    return grad - grad.mean(-2, keepdim=True)  # the centring T


class _PRNGradient(torch.autograd.Function):
    """Returns the fused forward's outputs unchanged and attaches the PRN gradient of the
    aligned shapes (dense or VJP); the other outputs are constants."""

    @staticmethod
    def forward(ctx, S, dense, *fixed_point):
        aligned, R = fixed_point[0], fixed_point[1]
        ctx.dense = dense
        ctx.save_for_backward(S, aligned, R)
        ctx.mark_non_differentiable(*fixed_point[1:])
        return fixed_point

    @staticmethod
    def backward(ctx, g_aligned, *unused):
        S, aligned, R = ctx.saved_tensors
        if g_aligned is None:
            return (None,) * 9  # inputs: S, dense and the 7 fixed-point tensors
        # The gradient of aligned is unchanged when aligned is scaled, and its systems are
        # quadratic in it: build them on aligned times an exact power of two per sequence, so
        # they neither over- nor underflow at any magnitude (reference_gpa.exact_unit).
        with torch.no_grad():  # first order only: a second derivative is refused, not approximated
            aligned = aligned * exact_unit(aligned, None)[0][:, None, None, None]
            if ctx.dense:
                grads = []
                for a_b, R_b, v_b in zip(aligned, R, g_aligned):
                    if not bool(torch.isfinite(a_b).all()):  # a non-finite sequence: NaN gradient, alone
                        grads.append(torch.full_like(a_b, float("nan")))
                        continue
                    J = prn_dense_jacobian(a_b, R_b)
                    grads.append((v_b.reshape(1, -1) @ J).reshape(a_b.shape))
                g_S = torch.stack(grads) if grads else torch.zeros_like(aligned)
            else:
                g_S = prn_vjp(aligned, R, g_aligned)
        g_S = refuse_double_backward(g_S, "prn" if ctx.dense else "prn_vjp", S, g_aligned)
        return (g_S,) + (None,) * 8


def gpa_prn(S, fixed_point, dense: bool):
    """The fused forward's outputs ``fixed_point`` (no weights, no scale, centred) with the PRN
    gradient through ``aligned`` (the other outputs are constants)."""
    return _PRNGradient.apply(S, dense, *fixed_point)


def backward_prn(S, w, fixed_point, options):
    """The ``prn`` backward mode: PRN's published dense-Jacobian gradient."""
    return gpa_prn(S, fixed_point, dense=True)


def backward_prn_vjp(S, w, fixed_point, options):
    """The ``prn_vjp`` backward mode: the same derivative as a vector-Jacobian product."""
    return gpa_prn(S, fixed_point, dense=False)
