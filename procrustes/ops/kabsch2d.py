"""The ``kabsch2d`` op and its backward: the 2-D weighted Kabsch / Umeyama in closed form
(schema, fake, autograd and reference kernels).

Kernels: csrc/ops/cpu/kabsch2d.cpp and csrc/ops/cuda/kabsch2d.cu over csrc/core/kabsch2d.h.
Saved state: ``STATE`` below (csrc/core/kabsch2d.h's Kabsch2dState). Math: docs/kabsch2d.md.
The torch path procrustes.kabsch_nd.kabsch_nd (D = 2) is the reference the kernels match; it is
also this op's smooth composite, so the double backward and forward mode differentiate it.
"""
from __future__ import annotations

import torch

from .. import _layout, _library
from .. import reference as oracle
from ..kabsch_nd import kabsch_nd
from ..polar_nd import DAMPING, _unit_scale
from ._autograd import contiguous_outputs, differentiate, or_zeros, register_op_pair
from ._functional import _OpSpec, differentiable_op

# Columns of the (B, 12) float64 state: W, xbar, ybar, var(X), M (row-major), masked, 0.
STATE_SIZE = 12
STATE = {"weight_sum": 0, "x_mean": slice(1, 3), "y_mean": slice(3, 5), "x_var": 5, "M": slice(6, 10),
         "masked": 10}


def _get(state, field):
    return state[..., STATE[field]]


# ---------------------------------------------------------------------------------------------
# math: the C++ backward's twin and the smooth form used for the double backward
# ---------------------------------------------------------------------------------------------
def _safe_hypot(u, v):
    """sqrt(u^2 + v^2) for unit-scale u, v, with a finite (zero) derivative at 0."""
    r2 = u * u + v * v
    return torch.where(r2 > 0, torch.sqrt(torch.where(r2 > 0, r2, torch.ones_like(r2))), torch.zeros_like(r2))


def _rotation_of(M, allow_reflection: bool):
    """(R, reflection, u0, u1, den, unit) as csrc/core/kabsch2d.h's kabsch2d_rotation: M at unit
    scale N = M * unit (unit a power of two), (u0, u1) = (a, b) or (p, q) of N, den = r^2 + eps^2
    of N."""
    unit = _unit_scale(M)
    N = M * unit[..., None, None]
    u0, u1 = N[..., 0, 0] + N[..., 1, 1], N[..., 1, 0] - N[..., 0, 1]
    r = _safe_hypot(u0, u1)
    reflection = torch.zeros_like(r, dtype=torch.bool)
    if allow_reflection:
        p, q = N[..., 0, 0] - N[..., 1, 1], N[..., 1, 0] + N[..., 0, 1]
        rho = _safe_hypot(p, q)
        reflection = rho > r
        u0, u1, r = torch.where(reflection, p, u0), torch.where(reflection, q, u1), torch.where(reflection, rho, r)
    positive = r > 0
    safe_r = torch.where(positive, r, torch.ones_like(r))
    c = torch.where(positive, u0 / safe_r, torch.ones_like(r))
    s = torch.where(positive, u1 / safe_r, torch.zeros_like(r))
    R = torch.stack((torch.stack((c, torch.where(reflection, s, -s)), -1),
                     torch.stack((s, torch.where(reflection, -c, c)), -1)), -2)
    den = r * r + DAMPING * DAMPING * N.square().sum((-2, -1))
    return R, reflection, c, s, u0, u1, den, r / unit, unit


def _angle_derivative(reflection, c, sn):
    """dR/dtheta: R J for a rotation, dR/dphi for a reflection."""
    return torch.stack((torch.stack((-sn, torch.where(reflection, c, -c)), -1),
                        torch.stack((c, torch.where(reflection, sn, -sn)), -1)), -2)


def rotation_vjp(GR, reflection, c, sn, u0, u1, den, unit):
    """dL/dM of R(M) alone for a cotangent GR of R, from ``_rotation_of``'s pieces: the damped
    d angle = (u0 du1 - u1 du0) / den, twin of csrc/core/kabsch2d.h's kabsch2d_rotation_vjp
    (special_procrustes2d shares it)."""
    g = (GR * _angle_derivative(reflection, c, sn)).sum((-2, -1))
    positive = den > 0
    safe_den = torch.where(positive, den, torch.ones_like(den))
    g0 = torch.where(positive, -(g * u1 / safe_den) * unit, torch.zeros_like(g))
    g1 = torch.where(positive, (g * u0 / safe_den) * unit, torch.zeros_like(g))
    return torch.stack((torch.stack((g0, torch.where(reflection, g1, -g1)), -1),
                        torch.stack((g1, torch.where(reflection, -g0, g0)), -1)), -2)


def kabsch2d_vjp_from_state(grad_R, grad_t, grad_s, X, Y, weights, state, scale: bool, allow_reflection: bool):
    """Gradients (X, Y, weights) of kabsch2d from its saved state, in float64 (the state's dtype,
    as the kernels compute), returned in X's dtype; weights' gradient is empty when weights is
    None. Twin of csrc/core/kabsch2d.h's backward. Zero weights are masks: those points'
    gradients (coordinates and weight) are exactly 0, whatever they hold."""
    dtype = X.dtype
    wide = state.dtype
    grad_R, grad_t, grad_s, X, Y = (a.to(wide) for a in (grad_R, grad_t, grad_s, X, Y))
    weights = None if weights is None else weights.to(wide)
    w, keep = oracle.zero_weight_masks(weights)
    w = torch.ones_like(X[..., 0]) if w is None else w
    W, x_mean, y_mean, x_var = (_get(state, f) for f in ("weight_sum", "x_mean", "y_mean", "x_var"))
    M = _get(state, "M").reshape(*state.shape[:-1], 2, 2)
    R, reflection, c, sn, u0, u1, den, trace, unit = _rotation_of(M, allow_reflection)
    use_scale = (x_var > 0) & scale
    inv_var = torch.where(use_scale, oracle._safe_reciprocal(x_var), torch.zeros_like(x_var))
    s = torch.where(use_scale, trace * inv_var, torch.ones_like(x_var))
    GR = grad_R - s[..., None, None] * grad_t[..., :, None] * x_mean[..., None, :]
    grad_x_mean = -s[..., None] * (R.mT @ grad_t[..., None])[..., 0]
    G = rotation_vjp(GR, reflection, c, sn, u0, u1, den, unit)
    grad_s_total = grad_s - (grad_t * (R @ x_mean[..., None])[..., 0]).sum(-1)
    G = G + (grad_s_total * inv_var)[..., None, None] * R
    grad_var = -grad_s_total * s * inv_var
    inv_W = oracle._safe_reciprocal(W)
    ax = (inv_W[..., None] * grad_x_mean)[..., None, :]
    ay = (inv_W[..., None] * grad_t)[..., None, :]
    Xc = oracle.masked(keep, X - x_mean[..., None, :])
    Yc = oracle.masked(keep, Y - y_mean[..., None, :])
    grad_X = oracle.masked(keep, w[..., None] * (Yc @ G + 2.0 * grad_var[..., None, None] * Xc + ax))
    grad_Y = oracle.masked(keep, w[..., None] * (Xc @ G.mT + ay))
    if weights is None:
        grad_w = X.new_empty(0)
    else:
        grad_w = (((Yc @ G) * Xc).sum(-1) + grad_var[..., None] * Xc.square().sum(-1) + (Xc * ax).sum(-1)
                  + (Yc * ay).sum(-1))
        grad_w = torch.where(keep, grad_w, torch.zeros_like(grad_w))  # a mask is not a variable
    return grad_X.to(dtype), grad_Y.to(dtype), grad_w.to(dtype)


def kabsch2d_state(X, Y, weights):
    """The saved state (B, 12) from the inputs, in their dtype, differentiably."""
    _, W, x_mean, y_mean, _, _, M, x_var = oracle.weighted_moments(X, Y, weights)
    masked = torch.zeros_like(W) if weights is None else (weights == 0).any(-1).to(W.dtype)
    return torch.cat((W[..., None], x_mean, y_mean, x_var[..., None], M.flatten(-2), masked[..., None],
                      torch.zeros_like(W)[..., None]), -1)


def kabsch2d_first_order(grads, tensors, statics):
    """The first-order VJP (the compiled backward's formula) as a smooth function of the
    cotangents and the inputs, so that differentiating it gives the exact second derivative of
    what the kernels compute; one gradient per given input (X, Y and weights if not None). Plain
    torch ops: polar_nd's skew basis, a cached real tensor, would not trace under fake tensors."""
    X, Y, weights = tensors
    gX, gY, gw = kabsch2d_vjp_from_state(*grads, X, Y, weights, kabsch2d_state(X, Y, weights), *statics)
    return (gX, gY) if weights is None else (gX, gY, gw)


def kabsch2d_composite(X, Y, weights=None, scale: bool = False, allow_reflection: bool = False):
    """(R, t, s) of kabsch2d from torch ops: procrustes.kabsch_nd at D = 2 (the closed form, whose
    polar factor has the damped analytic VJP/JVP that differentiates again)."""
    return kabsch_nd(X, Y, weights, scale, allow_reflection)


# ---------------------------------------------------------------------------------------------
# reference kernels (registered where the extension provides none)
# ---------------------------------------------------------------------------------------------
def _check_points(op, X):
    if X.dim() != 3 or X.shape[2] != 2:
        raise ValueError(f"{op}: X must have shape (B, P, 2); got {tuple(X.shape)}")
    if X.shape[1] < 2:
        raise ValueError(f"{op}: X needs at least 2 points (shape (B, P, 2) with P >= 2); got {tuple(X.shape)}")


def reference_kernel(X, Y, weights, scale, allow_reflection):
    _check_points("kabsch2d", X)
    if weights is not None and bool((weights < 0).any()):
        raise ValueError("kabsch2d: weights must be non-negative; got a negative weight")
    wide = _layout.FACTOR_DTYPE  # in float64 inside, like the kernels; the state stays float64
    Xw, Yw = X.to(wide), Y.to(wide)
    ww = None if weights is None else weights.to(wide)
    R, t, s = kabsch_nd(Xw, Yw, ww, scale, allow_reflection)
    state = oracle._nan_where(~torch.isfinite(R.flatten(-2).sum(-1) + t.sum(-1) + s),
                                kabsch2d_state(Xw, Yw, ww))
    return contiguous_outputs((R.to(X.dtype), t.to(X.dtype), s.to(X.dtype), state))


def reference_backward_kernel(grad_R, grad_t, grad_s, X, Y, weights, factors, scale, allow_reflection):
    _check_points("kabsch2d_backward", X)
    factors = factors.to(_layout.FACTOR_DTYPE)
    return contiguous_outputs(
        kabsch2d_vjp_from_state(grad_R, grad_t, grad_s, X, Y, weights, factors, scale, allow_reflection))


FORWARD = _library.define(
    "kabsch2d(Tensor X, Tensor Y, Tensor? weights, bool scale, bool allow_reflection) -> (Tensor, Tensor, Tensor, Tensor)",
    reference_kernel,
)
BACKWARD = _library.define(
    "kabsch2d_backward(Tensor grad_R, Tensor grad_t, Tensor grad_s, Tensor X, Tensor Y, Tensor? weights, "
    "Tensor factors, bool scale, bool allow_reflection) -> (Tensor, Tensor, Tensor)",
    reference_backward_kernel,
)


# ---------------------------------------------------------------------------------------------
# fakes
# ---------------------------------------------------------------------------------------------
@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(X, Y, weights, scale, allow_reflection):
    torch._check(X.dim() == 3 and X.shape[2] == 2)
    B = X.shape[0]
    return (X.new_empty(B, 2, 2), X.new_empty(B, 2), X.new_empty(B),
            X.new_empty(B, STATE_SIZE, dtype=_layout.FACTOR_DTYPE))


@torch.library.register_fake(f"procrustes::{BACKWARD}")
def _backward_fake(grad_R, grad_t, grad_s, X, Y, weights, factors, scale, allow_reflection):
    # The kernels return contiguous tensors whatever the inputs' strides.
    grad_w = X.new_empty(weights.shape) if weights is not None else X.new_empty(0)
    return X.new_empty(X.shape), X.new_empty(Y.shape), grad_w


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------
def _setup(ctx, inputs, output):
    X, Y, weights, scale, allow_reflection = inputs
    ctx.scale = scale
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(X, Y, weights, output[3])


def _backward(ctx, grad_R, grad_t, grad_s, grad_factors):
    X, Y, weights, factors = ctx.saved_tensors
    B = X.shape[0]
    grad_X, grad_Y, grad_w = torch.ops.procrustes.kabsch2d_backward(
        or_zeros(grad_R, X.new_empty(B, 2, 2)), or_zeros(grad_t, X.new_empty(B, 2)), or_zeros(grad_s, X[:, 0, 0]),
        X, Y, weights, factors, ctx.scale, ctx.allow_reflection,
    )  # fmt: skip
    return grad_X, grad_Y, (grad_w if weights is not None else None), None, None


def _backward_setup(ctx, inputs, output):
    grad_R, grad_t, grad_s, X, Y, weights, factors, scale, allow_reflection = inputs
    ctx.scale = scale
    ctx.allow_reflection = allow_reflection
    ctx.has_weights = weights is not None
    ctx.save_for_backward(grad_R, grad_t, grad_s, X, Y, weights)


def _double_backward(ctx, gg_X, gg_Y, gg_w):
    saved = ctx.saved_tensors
    grad_outputs_first = saved[:3]
    inputs = saved[3:] if ctx.has_weights else saved[3:5]

    def first_order(g_R, g_t, g_s, *fwd_inputs):
        weights = fwd_inputs[2] if ctx.has_weights else None
        return kabsch2d_first_order((g_R, g_t, g_s), (fwd_inputs[0], fwd_inputs[1], weights),
                                    (ctx.scale, ctx.allow_reflection))

    gg = (gg_X, gg_Y, gg_w) if ctx.has_weights else (gg_X, gg_Y)
    grads = differentiate(first_order, tuple(grad_outputs_first) + tuple(inputs), gg)
    d_gR, d_gt, d_gs = grads[:3]
    d_X, d_Y = grads[3], grads[4]
    d_w = grads[5] if ctx.has_weights else None
    return d_gR, d_gt, d_gs, d_X, d_Y, d_w, None, None, None


register_op_pair(FORWARD, BACKWARD, (_backward, _setup), (_double_backward, _backward_setup), "procrustes.ops.kabsch2d.kabsch2d")

# The public route (every autodiff mode and torch.func transform): procrustes/ops/_functional.py.
SPEC = _OpSpec(
    torch.ops.procrustes.kabsch2d.default, torch.ops.procrustes.kabsch2d_backward.default, kabsch2d_composite,
    n_tensors=3, n_outputs=4, n_differentiable=3, saved_outputs=(3,), first_order=kabsch2d_first_order,
)
Kabsch2d, Kabsch2dBackward, kabsch2d = differentiable_op(SPEC, "kabsch2d")


# ---------------------------------------------------------------------------------------------
# sample inputs
# ---------------------------------------------------------------------------------------------
# The outputs the generic tests compare and differentiate: (R, t, s) and the gradients. The
# state is unique too (no SVD signs in it), but internal and not differentiable; its parity is
# checked in tests/test_kabsch2d_op.py.
COMPARED_OUTPUTS = {FORWARD: (0, 1, 2), BACKWARD: (0, 1, 2)}


def _rotations(theta):
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def samples(device="cpu", dtype=torch.float64):
    g = torch.Generator().manual_seed(2)
    X = torch.randn(3, 6, 2, generator=g, dtype=dtype)
    Q = _rotations(torch.rand(3, generator=g, dtype=dtype) * 6.0)
    Q[2] = Q[2] @ torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=dtype)  # the last item is best reflected
    Y = 1.3 * X @ Q.mT + 0.05 * X.square() + torch.randn(3, 1, 2, generator=g, dtype=dtype)
    w = torch.rand(3, 6, generator=g, dtype=dtype).add(0.5)
    X, Y, w = X.to(device), Y.to(device), w.to(device)
    R, t, s, factors = torch.ops.procrustes.kabsch2d(X, Y, w, True, True)
    grads = [torch.randn(shape, generator=g, dtype=dtype).to(device) for shape in ((3, 2, 2), (3, 2), (3,))]
    return [
        (FORWARD, (X, Y, None, False, False)),
        (FORWARD, (X, Y, w, True, False)),
        (FORWARD, (X, Y, w, False, True)),
        (FORWARD, (X, Y, w, True, True)),
        (BACKWARD, (*grads, X, Y, w, factors, True, True)),
    ]
