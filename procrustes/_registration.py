"""Fake (meta) kernels and autograd formulas for the ``torch.ops.procrustes`` ops.

First-order gradients run the dedicated backward ops (C++ kernels). Those backward ops are
themselves differentiable: their backward recomputes the first-order gradient with the
smooth torch formulations in ``reference`` and differentiates it, so ``gradgradcheck`` and
higher orders work without ever differentiating a generic SVD.
"""
from __future__ import annotations

import torch

from . import _backend  # noqa: F401  (the ops must exist before they can be registered)
from . import reference, reference_gpa

_ops = torch.ops.procrustes


# ---------------------------------------------------------------------------------------------
# fake kernels: shapes and dtypes only, for torch.compile / export / opcheck
# ---------------------------------------------------------------------------------------------
@torch.library.register_fake("procrustes::special_procrustes")
def _special_procrustes_fake(M, allow_reflection):
    torch._check(M.dim() == 3 and M.shape[1] == 3 and M.shape[2] == 3)
    B = M.shape[0]
    return M.new_empty(B, 3, 3), M.new_empty(B, 4, 3)


@torch.library.register_fake("procrustes::special_procrustes_backward")
def _special_procrustes_backward_fake(grad_R, M, R, factors, allow_reflection):
    return torch.empty_like(R)


@torch.library.register_fake("procrustes::kabsch")
def _kabsch_fake(X, Y, weights, scale, allow_reflection):
    torch._check(X.dim() == 3 and X.shape[2] == 3)
    B = X.shape[0]
    return X.new_empty(B, 3, 3), X.new_empty(B, 3), X.new_empty(B), X.new_empty(B, 7, 3)


@torch.library.register_fake("procrustes::kabsch_backward")
def _kabsch_backward_fake(grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale, allow_reflection):
    grad_w = torch.empty_like(weights) if weights is not None else X.new_empty(0)
    return torch.empty_like(X), torch.empty_like(Y), grad_w


@torch.library.register_fake("procrustes::gpa")
def _gpa_fake(S, weights, tol, max_iter, scale, center, init_mean):
    torch._check(S.dim() == 4 and S.shape[3] == 3)
    B, F, P = S.shape[0], S.shape[1], S.shape[2]
    return (
        S.new_empty(B, F, P, 3), S.new_empty(B, F, 3, 3), S.new_empty(B, F, 3), S.new_empty(B, F),
        S.new_empty(B, P, 3), S.new_empty(B, dtype=torch.long), S.new_empty(B, dtype=torch.bool),
    )  # fmt: skip


@torch.library.register_fake("procrustes::gpa_step")
def _gpa_step_fake(S, weights, mean):
    torch._check(S.dim() == 4 and S.shape[3] == 3)
    B, F, P = S.shape[0], S.shape[1], S.shape[2]
    return S.new_empty(B, F, P, 3), S.new_empty(B, F, 3, 3), S.new_empty(B, F, 3), S.new_empty(B, F, 6, 3)


@torch.library.register_fake("procrustes::gpa_step_backward")
def _gpa_step_backward_fake(grad_aligned, grad_R, grad_t, S, weights, mean, R, factors):
    return torch.empty_like(S), (torch.empty_like(weights) if weights is not None else S.new_empty(0))


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def _or_zeros(grad, like):
    return torch.zeros_like(like) if grad is None else grad


def _differentiate(fn, inputs, grad_outputs):
    """Vector-Jacobian product of ``fn`` at ``inputs``.

    When a higher-order graph is being built (grad mode on inside a backward), inputs that
    already require grad are differentiated in place so the result stays connected to them.
    Returns one gradient per input (None where unused)."""
    create_graph = torch.is_grad_enabled()
    with torch.enable_grad():
        leaves = [x if (create_graph and x.requires_grad) else x.detach().requires_grad_(True) for x in inputs]
        outputs = fn(*leaves)
        pairs = [(o, g) for o, g in zip(outputs, grad_outputs) if g is not None and o.requires_grad]
        if not pairs:
            return [None] * len(inputs)
        outs, grads = zip(*pairs)
        return torch.autograd.grad(outs, leaves, grads, allow_unused=True, create_graph=create_graph)


# ---------------------------------------------------------------------------------------------
# special_procrustes
# ---------------------------------------------------------------------------------------------
def _special_procrustes_setup(ctx, inputs, output):
    M, allow_reflection = inputs
    R, factors = output
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(M, R, factors)


def _special_procrustes_backward(ctx, grad_R, grad_factors):
    # `factors` is an internal output; its gradient is ignored by design.
    M, R, factors = ctx.saved_tensors
    grad_M = _ops.special_procrustes_backward(_or_zeros(grad_R, R), M, R, factors, ctx.allow_reflection)
    return grad_M, None


torch.library.register_autograd(
    "procrustes::special_procrustes", _special_procrustes_backward, setup_context=_special_procrustes_setup
)


def _special_procrustes_backward_setup(ctx, inputs, output):
    grad_R, M, R, factors, allow_reflection = inputs
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(grad_R, M)


def _special_procrustes_double_backward(ctx, grad_grad_M):
    grad_R, M = ctx.saved_tensors
    d_grad_R, d_M = _differentiate(
        lambda g, m: (reference.polar_vjp(g, m, ctx.allow_reflection),), (grad_R, M), (grad_grad_M,)
    )
    # R and factors are functions of M: their influence is already inside d_M.
    return d_grad_R, d_M, None, None, None


torch.library.register_autograd(
    "procrustes::special_procrustes_backward",
    _special_procrustes_double_backward,
    setup_context=_special_procrustes_backward_setup,
)


# ---------------------------------------------------------------------------------------------
# kabsch
# ---------------------------------------------------------------------------------------------
def _kabsch_setup(ctx, inputs, output):
    X, Y, weights, scale, allow_reflection = inputs
    R, t, s, factors = output
    ctx.scale = scale
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(X, Y, weights, R, s, factors)


def _kabsch_backward(ctx, grad_R, grad_t, grad_s, grad_factors):
    X, Y, weights, R, s, factors = ctx.saved_tensors
    grad_X, grad_Y, grad_w = _ops.kabsch_backward(
        _or_zeros(grad_R, R), _or_zeros(grad_t, R[..., 0]), _or_zeros(grad_s, s),
        X, Y, weights, R, s, factors, ctx.scale, ctx.allow_reflection,
    )  # fmt: skip
    return grad_X, grad_Y, (grad_w if weights is not None else None), None, None


torch.library.register_autograd("procrustes::kabsch", _kabsch_backward, setup_context=_kabsch_setup)


def _kabsch_backward_setup(ctx, inputs, output):
    grad_R, grad_t, grad_s, X, Y, weights, R, s, factors, scale, allow_reflection = inputs
    ctx.scale = scale
    ctx.allow_reflection = allow_reflection
    ctx.has_weights = weights is not None
    ctx.save_for_backward(grad_R, grad_t, grad_s, X, Y, weights)


def _kabsch_double_backward(ctx, gg_X, gg_Y, gg_w):
    saved = ctx.saved_tensors
    grad_outputs_first = saved[:3]
    inputs = saved[3:] if ctx.has_weights else saved[3:5]

    def first_order(g_R, g_t, g_s, *fwd_inputs):
        weights = fwd_inputs[2] if ctx.has_weights else None
        outs = reference.kabsch_composite(fwd_inputs[0], fwd_inputs[1], weights, ctx.scale, ctx.allow_reflection)
        return _first_order_grads(outs, fwd_inputs, (g_R, g_t, g_s))

    gg = (gg_X, gg_Y, gg_w) if ctx.has_weights else (gg_X, gg_Y)
    grads = _differentiate(first_order, tuple(grad_outputs_first) + tuple(inputs), gg)
    d_gR, d_gt, d_gs = grads[:3]
    d_X, d_Y = grads[3], grads[4]
    d_w = grads[5] if ctx.has_weights else None
    return d_gR, d_gt, d_gs, d_X, d_Y, d_w, None, None, None, None, None


def _first_order_grads(outputs, inputs, grad_outputs):
    """First-order VJP with a graph, so it can be differentiated again; zeros where unused."""
    pairs = [(o, g) for o, g in zip(outputs, grad_outputs) if o.requires_grad]
    outs, grads = zip(*pairs)
    result = torch.autograd.grad(outs, inputs, grads, allow_unused=True, create_graph=True)
    return tuple(torch.zeros_like(x) if r is None else r for x, r in zip(inputs, result))


torch.library.register_autograd(
    "procrustes::kabsch_backward", _kabsch_double_backward, setup_context=_kabsch_backward_setup
)


# ---------------------------------------------------------------------------------------------
# gpa_step (the one_step mode): the reference `mean` is detached by design
# ---------------------------------------------------------------------------------------------
def _gpa_step_setup(ctx, inputs, output):
    S, weights, mean = inputs
    aligned, R, t, factors = output
    ctx.save_for_backward(S, weights, mean, R, factors)


def _gpa_step_backward(ctx, g_aligned, g_R, g_t, g_factors):
    S, weights, mean, R, factors = ctx.saved_tensors
    grad_S, grad_w = _ops.gpa_step_backward(
        _or_zeros(g_aligned, S), _or_zeros(g_R, R), _or_zeros(g_t, R[..., 0]), S, weights, mean, R, factors
    )
    return grad_S, (grad_w if weights is not None else None), None


torch.library.register_autograd("procrustes::gpa_step", _gpa_step_backward, setup_context=_gpa_step_setup)


def _gpa_step_backward_setup(ctx, inputs, output):
    g_aligned, g_R, g_t, S, weights, mean, R, factors = inputs
    ctx.has_weights = weights is not None
    ctx.save_for_backward(g_aligned, g_R, g_t, S, weights, mean)


def _gpa_step_double_backward(ctx, gg_S, gg_w):
    g_aligned, g_R, g_t, S, weights, mean = ctx.saved_tensors
    n_fwd = 2 if ctx.has_weights else 1

    def first_order(ga, gr, gt, *fwd_inputs):
        w = fwd_inputs[1] if ctx.has_weights else None
        outs = reference_gpa.gpa_step_composite(fwd_inputs[0], w, mean.detach())
        return _first_order_grads(outs, fwd_inputs, (ga, gr, gt))

    inputs = (g_aligned, g_R, g_t, S) + ((weights,) if ctx.has_weights else ())
    grads = _differentiate(first_order, inputs, (gg_S, gg_w)[:n_fwd])
    d_w = grads[4] if ctx.has_weights else None
    return grads[0], grads[1], grads[2], grads[3], d_w, None, None, None


torch.library.register_autograd(
    "procrustes::gpa_step_backward", _gpa_step_double_backward, setup_context=_gpa_step_backward_setup
)
