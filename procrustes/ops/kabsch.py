"""The ``kabsch`` op and its backward: schema, fake, autograd and reference kernels.

Kernels: csrc/ops/cpu/kabsch.cpp and csrc/ops/cuda/kabsch.cu over csrc/core/kabsch.h. Saved
state: ``_layout.KABSCH``. Derivation: docs/derivations.md, section 3.
"""
from __future__ import annotations

import torch

from .. import _layout, _library
from .. import reference as oracle
from ._autograd import contiguous_outputs, differentiate, first_order_grads, or_zeros, register_op_pair
from ._functional import _OpSpec, differentiable_op
from .special_procrustes import polar_vjp_from_factors, special_procrustes


# ---------------------------------------------------------------------------------------------
# math: the C++ backward's twin and the smooth form used for the double backward
# ---------------------------------------------------------------------------------------------
def kabsch_vjp_from_factors(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale: bool):
    """Gradients (X, Y, weights) of kabsch from its saved factors, in one pass over the points;
    weights' gradient is empty when weights is None. Twin of csrc/core/kabsch.h's backward, in
    the factors' dtype (float64, as the kernels); returned in X's dtype. Zero weights are masks:
    those points' gradients (coordinates and weight) are exactly 0, whatever they hold."""
    dtype = X.dtype
    grad_R, grad_t, grad_s, X, Y, R, s = (a.to(factors.dtype) for a in (grad_R, grad_t, grad_s, X, Y, R, s))
    weights = None if weights is None else weights.to(factors.dtype)
    L = _layout.KABSCH
    w, keep = oracle.zero_weight_masks(weights)
    w = torch.ones_like(X[..., 0]) if w is None else w
    x_mean, y_mean = L.get(factors, "x_mean"), L.get(factors, "y_mean")
    W, x_var = L.get(factors, "weight_sum"), L.get(factors, "x_var")
    Xc = oracle.masked(keep, X - x_mean[..., None, :])  # masked points: 0, so their gradients are w * finite = 0
    Yc = oracle.masked(keep, Y - y_mean[..., None, :])
    grad_R_total = grad_R - s[..., None, None] * grad_t[..., :, None] * x_mean[..., None, :]
    grad_x_mean = -s[..., None] * (R.mT @ grad_t[..., None])[..., 0]
    grad_y_mean = grad_t
    grad_M = polar_vjp_from_factors(grad_R_total, R, _layout.polar_part(factors))
    use_scale = (x_var > 0) & scale
    inv_var = torch.where(use_scale, oracle._safe_reciprocal(x_var), torch.zeros_like(x_var))
    grad_s_total = grad_s - (grad_t * (R @ x_mean[..., None])[..., 0]).sum(-1)
    grad_M = grad_M + (grad_s_total * inv_var)[..., None, None] * R
    grad_var = -grad_s_total * s * inv_var
    inv_W = oracle._safe_reciprocal(W)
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
        grad_w = torch.where(keep, grad_w, torch.zeros_like(grad_w))  # a mask is not a variable
    return grad_X.to(dtype), grad_Y.to(dtype), grad_w.to(dtype)


def kabsch_composite(X, Y, weights=None, scale: bool = False, allow_reflection: bool = False):
    """(R, t, s) of kabsch from torch ops and the differentiable special_procrustes op."""
    _, _, x_mean, y_mean, _, _, M, x_var = oracle.weighted_moments(X, Y, weights)
    R = special_procrustes(M, allow_reflection)[0]
    # tr(R^T M) = sum(sigma'); its derivative in M is R, as R is stationary.
    s = oracle._umeyama_scale((R * M).sum((-2, -1)), x_var, scale)
    t = y_mean - s[..., None] * (R @ x_mean[..., None])[..., 0]
    return R, t, s


# ---------------------------------------------------------------------------------------------
# reference kernels (registered where the extension provides none)
# ---------------------------------------------------------------------------------------------
def reference_kernel(X, Y, weights, scale, allow_reflection):
    if weights is not None and bool((weights < 0).any()):
        raise ValueError("kabsch: weights must be non-negative; got a negative weight")
    wide = _layout.FACTOR_DTYPE  # in float64 inside, like the kernels; the factors stay float64
    R, t, s, factors = oracle.kabsch_svd(X.to(wide), Y.to(wide), None if weights is None else weights.to(wide),
                                         scale, allow_reflection)
    return contiguous_outputs((R.to(X.dtype), t.to(X.dtype), s.to(X.dtype), factors))


def reference_backward_kernel(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale, allow_reflection):
    factors = factors.to(_layout.FACTOR_DTYPE)
    return contiguous_outputs(kabsch_vjp_from_factors(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale))


FORWARD = _library.define(
    "kabsch(Tensor X, Tensor Y, Tensor? weights, bool scale, bool allow_reflection) -> (Tensor, Tensor, Tensor, Tensor)",
    reference_kernel,
)
BACKWARD = _library.define(
    "kabsch_backward(Tensor grad_R, Tensor grad_t, Tensor grad_s, Tensor X, Tensor Y, Tensor? weights, Tensor R, "
    "Tensor s, Tensor factors, bool scale, bool allow_reflection) -> (Tensor, Tensor, Tensor)",
    reference_backward_kernel,
)


# ---------------------------------------------------------------------------------------------
# fakes
# ---------------------------------------------------------------------------------------------
@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(X, Y, weights, scale, allow_reflection):
    torch._check(X.dim() == 3 and X.shape[2] == 3)
    B = X.shape[0]
    factors = X.new_empty(B, _layout.KABSCH.rows, 3, dtype=_layout.FACTOR_DTYPE)
    return X.new_empty(B, 3, 3), X.new_empty(B, 3), X.new_empty(B), factors


@torch.library.register_fake(f"procrustes::{BACKWARD}")
def _backward_fake(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale, allow_reflection):
    # The kernels return contiguous tensors whatever the inputs' strides.
    grad_w = X.new_empty(weights.shape) if weights is not None else X.new_empty(0)
    return X.new_empty(X.shape), X.new_empty(Y.shape), grad_w


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------
def _setup(ctx, inputs, output):
    X, Y, weights, scale, allow_reflection = inputs
    R, t, s, factors = output
    ctx.scale = scale
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(X, Y, weights, R, s, factors)


def _backward(ctx, grad_R, grad_t, grad_s, grad_factors):
    X, Y, weights, R, s, factors = ctx.saved_tensors
    grad_X, grad_Y, grad_w = torch.ops.procrustes.kabsch_backward(
        or_zeros(grad_R, R), or_zeros(grad_t, R[..., 0]), or_zeros(grad_s, s),
        X, Y, weights, R, s, factors, ctx.scale, ctx.allow_reflection,
    )  # fmt: skip
    return grad_X, grad_Y, (grad_w if weights is not None else None), None, None


def _backward_setup(ctx, inputs, output):
    grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale, allow_reflection = inputs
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
        outs = kabsch_composite(fwd_inputs[0], fwd_inputs[1], weights, ctx.scale, ctx.allow_reflection)
        return first_order_grads(outs, fwd_inputs, (g_R, g_t, g_s))

    gg = (gg_X, gg_Y, gg_w) if ctx.has_weights else (gg_X, gg_Y)
    grads = differentiate(first_order, tuple(grad_outputs_first) + tuple(inputs), gg)
    d_gR, d_gt, d_gs = grads[:3]
    d_X, d_Y = grads[3], grads[4]
    d_w = grads[5] if ctx.has_weights else None
    return d_gR, d_gt, d_gs, d_X, d_Y, d_w, None, None, None, None, None


register_op_pair(FORWARD, BACKWARD, (_backward, _setup), (_double_backward, _backward_setup), "procrustes.kabsch")

# The public route (every autodiff mode and torch.func transform): procrustes/ops/_functional.py.
SPEC = _OpSpec(
    torch.ops.procrustes.kabsch.default, torch.ops.procrustes.kabsch_backward.default, kabsch_composite,
    n_tensors=3, n_outputs=4, n_differentiable=3, saved_outputs=(0, 2, 3),
)
Kabsch, KabschBackward, kabsch = differentiable_op(SPEC, "kabsch")


# ---------------------------------------------------------------------------------------------
# sample inputs
# ---------------------------------------------------------------------------------------------
# Outputs that are unique functions of the inputs, so compiled and reference kernels must agree
# on them (the saved factors hold singular vectors, unique only up to sign).
COMPARED_OUTPUTS = {FORWARD: (0, 1, 2), BACKWARD: (0, 1, 2)}


def samples(device="cpu", dtype=torch.float64):
    g = torch.Generator().manual_seed(1)
    X = torch.randn(3, 6, 3, generator=g, dtype=dtype).to(device)
    Y = (X @ torch.linalg.qr(torch.randn(3, 3, 3, generator=g, dtype=dtype))[0].to(device) + 0.05 * X.square())
    w = torch.rand(3, 6, generator=g, dtype=dtype).add(0.5).to(device)
    R, t, s, factors = torch.ops.procrustes.kabsch(X, Y, w, True, False)
    grads = [torch.randn(shape, generator=g, dtype=dtype).to(device) for shape in ((3, 3, 3), (3, 3), (3,))]
    return [
        (FORWARD, (X, Y, None, False, False)),
        (FORWARD, (X, Y, w, True, False)),
        (FORWARD, (X, Y, w, False, True)),
        (BACKWARD, (*grads, X, Y, w, R, s, factors, True, False)),
    ]
