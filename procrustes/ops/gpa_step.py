"""The ``gpa_step`` op (one Procrustes step of every frame against a fixed, detached reference:
the differentiable part of the GPA layer's one_step mode) and its backward, for points in
D = 2 or 3 dimensions: S (B, F, P, D), mean (B, P, D).

Kernels: csrc/ops/cpu/gpa_step.cpp and csrc/ops/cuda/gpa_step.cu over csrc/core/gpa_step.h.
Saved state: ``_layout.STEP`` (D = 3) or ``_layout.STEP2D`` (D = 2). Derivation: the header of
csrc/core/gpa_step.h and docs/gpa.md. The 2-D rotation is kabsch2d's closed form, with its
damped derivative (``kabsch2d.rotation_vjp``).

Zero weights are masks (docs/api.md): a point of weight 0 in frame i reaches neither the
frame's centroid nor its covariance, whatever it or the reference there holds, and gets no
gradient from them (nor does its weight); only its own ``aligned`` is computed from its given
coordinates, and an unused one (zero cotangent) reaches no gradient at all.
"""
from __future__ import annotations

import torch

from .. import _layout, _library
from .. import reference as oracle
from ..reference import masked, zero_weight_masks
from ..reference_gpa import centre_frames, pose_outputs, special_polar
from ._autograd import contiguous_outputs, differentiate, first_order_grads, or_zeros, register_op_pair
from ._functional import _OpSpec, differentiable_op
from .kabsch2d import _rotation_of, rotation_vjp
from .special_procrustes import polar_vjp_from_factors


def _covariance(w, keep, mean, X):
    """sum_p w_ip m_p x~_ip^T per frame, with masked points (and the reference there) left out."""
    if keep is None:
        return torch.einsum("bfp,bpi,bfpj->bfij", w, mean, X)
    return torch.einsum("bfp,bfpi,bfpj->bfij", w, masked(keep, mean[:, None].expand_as(X)), masked(keep, X))


def gpa_step_composite(S, weights, mean, polar=special_polar):
    """(aligned, R, t) from torch ops and the differentiable polar op (centred frames, no scale)."""
    w, keep = zero_weight_masks(weights)
    w = torch.ones_like(S[..., 0]) if w is None else w
    c, X = centre_frames(S, w, True)
    R = polar(_covariance(w, keep, mean, X))
    aligned, t = pose_outputs(X, c, R, torch.ones_like(c[..., 0]), keep)
    return aligned, R, t


def reference_kernel(S, weights, mean):
    """(aligned, R, t, factors) by torch.linalg.svd, in float64 inside like the kernels."""
    if weights is not None and bool((weights < 0).any()):
        raise ValueError("gpa_step: weights must be non-negative; got a negative weight")
    dtype, wide = S.dtype, _layout.FACTOR_DTYPE
    S, mean = S.to(wide), mean.to(wide)
    w, keep = zero_weight_masks(None if weights is None else weights.to(wide))
    w = torch.ones_like(S[..., 0]) if w is None else w
    c, X = centre_frames(S, w, True)
    C = _covariance(w, keep, mean, X)
    stats = dict(centroid=c, weight_sum=w.sum(-1), masked=(w == 0).any(-1).to(w.dtype))
    if S.shape[-1] == 2:
        R = _rotation_of(C, False)[0]
        factors = _layout.STEP2D.pack(C=C, **stats)
    else:
        R, polar_factors = oracle.special_procrustes_svd(C)
        P = _layout.POLAR
        factors = _layout.STEP.pack(V=P.get(polar_factors, "V"), sigma_p=P.get(polar_factors, "sigma_p"), **stats)
    aligned, t = pose_outputs(X, c, R, torch.ones_like(c[..., 0]), keep)
    return contiguous_outputs((aligned.to(dtype), R.to(dtype), t.to(dtype), factors))


def reference_backward_kernel(grad_aligned, grad_R, grad_t, S, weights, mean, R, factors):
    """Torch twin of csrc/core/gpa_step.h's backward: (grad_S, grad_weights), in float64 inside."""
    dtype, wide = S.dtype, _layout.FACTOR_DTYPE
    grad_aligned, grad_R, grad_t, S, mean, R, factors = (
        a.to(wide) for a in (grad_aligned, grad_R, grad_t, S, mean, R, factors))
    w, keep = zero_weight_masks(None if weights is None else weights.to(wide))
    w = torch.ones_like(S[..., 0]) if w is None else w
    layout = _layout.step_layout(S.shape[-1])
    c, W = layout.get(factors, "centroid"), layout.get(factors, "weight_sum")
    X = S - c[..., None, :]
    frame_mean = mean[:, None].expand_as(X)
    X_used = X
    if keep is not None:  # masked: out of every weighted sum; unused masked outputs add nothing to G_R
        X_used = masked(keep | (grad_aligned != 0).any(-1), X)
        X, frame_mean = masked(keep, X), masked(keep, frame_mean)
    G_R = grad_R + grad_aligned.mT @ X_used - grad_t[..., :, None] * c[..., None, :]
    if S.shape[-1] == 2:  # the closed form's damped derivative, recomputed from the saved C
        _, reflection, cos, sin, u0, u1, den, _, unit = _rotation_of(layout.get(factors, "C"), False)
        G_C = rotation_vjp(G_R, reflection, cos, sin, u0, u1, den, unit)
    else:
        G_C = polar_vjp_from_factors(G_R, R, _layout.polar_part(factors))
    g_X = grad_aligned @ R + w[..., None] * torch.einsum("bfji,bfpj->bfpi", G_C, frame_mean)
    h = -(R.mT @ grad_t[..., None])[..., 0] - g_X.sum(-2)
    inv_W = oracle._safe_reciprocal(W)
    grad_S = g_X + (w * inv_W[..., None])[..., None] * h[..., None, :]
    if weights is None:
        return contiguous_outputs((grad_S.to(dtype), S.new_empty(0, dtype=dtype)))
    grad_w = torch.einsum("bfpi,bfij,bfpj->bfp", frame_mean, G_C, X) + (X * h[..., None, :]).sum(-1) * inv_W[..., None]
    grad_w = torch.where(keep, grad_w, torch.zeros_like(grad_w))  # a mask is not a variable
    return contiguous_outputs((grad_S.to(dtype), grad_w.to(dtype)))


FORWARD = _library.define(
    "gpa_step(Tensor S, Tensor? weights, Tensor mean) -> (Tensor, Tensor, Tensor, Tensor)", reference_kernel
)
BACKWARD = _library.define(
    "gpa_step_backward(Tensor grad_aligned, Tensor grad_R, Tensor grad_t, Tensor S, Tensor? weights, Tensor mean, "
    "Tensor R, Tensor factors) -> (Tensor, Tensor)",
    reference_backward_kernel,
)


@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(S, weights, mean):
    torch._check(S.dim() == 4 and S.shape[3] in (2, 3))
    B, F, P, D = S.shape
    layout = _layout.step_layout(D)
    factors = S.new_empty(B, F, layout.rows, layout.width, dtype=_layout.FACTOR_DTYPE)
    return S.new_empty(B, F, P, D), S.new_empty(B, F, D, D), S.new_empty(B, F, D), factors


@torch.library.register_fake(f"procrustes::{BACKWARD}")
def _backward_fake(grad_aligned, grad_R, grad_t, S, weights, mean, R, factors):
    return S.new_empty(S.shape), (S.new_empty(weights.shape) if weights is not None else S.new_empty(0))


def _setup(ctx, inputs, output):
    S, weights, mean = inputs
    aligned, R, t, factors = output
    ctx.save_for_backward(S, weights, mean, R, factors)


def _backward(ctx, g_aligned, g_R, g_t, g_factors):
    S, weights, mean, R, factors = ctx.saved_tensors
    grad_S, grad_w = torch.ops.procrustes.gpa_step_backward(
        or_zeros(g_aligned, S), or_zeros(g_R, R), or_zeros(g_t, R[..., 0]), S, weights, mean, R, factors
    )
    # `mean` is the detached reference by design: no gradient.
    return grad_S, (grad_w if weights is not None else None), None


def _backward_setup(ctx, inputs, output):
    g_aligned, g_R, g_t, S, weights, mean, R, factors = inputs
    ctx.has_weights = weights is not None
    ctx.save_for_backward(g_aligned, g_R, g_t, S, weights, mean)


def _double_backward(ctx, gg_S, gg_w):
    g_aligned, g_R, g_t, S, weights, mean = ctx.saved_tensors
    n_fwd = 2 if ctx.has_weights else 1

    def first_order(ga, gr, gt, *fwd_inputs):
        w = fwd_inputs[1] if ctx.has_weights else None
        outs = gpa_step_composite(fwd_inputs[0], w, mean.detach())
        return first_order_grads(outs, fwd_inputs, (ga, gr, gt))

    inputs = (g_aligned, g_R, g_t, S) + ((weights,) if ctx.has_weights else ())
    grads = differentiate(first_order, inputs, (gg_S, gg_w)[:n_fwd])
    d_w = grads[4] if ctx.has_weights else None
    return grads[0], grads[1], grads[2], grads[3], d_w, None, None, None


register_op_pair(FORWARD, BACKWARD, (_backward, _setup), (_double_backward, _backward_setup), "procrustes.gpa(backward='one_step')")

# The public route (every autodiff mode and torch.func transform): procrustes/ops/_functional.py.
SPEC = _OpSpec(
    torch.ops.procrustes.gpa_step.default, torch.ops.procrustes.gpa_step_backward.default, gpa_step_composite,
    n_tensors=3, n_outputs=4, n_differentiable=3, saved_outputs=(1, 3), detached=(2,),
)
GPAStep, GPAStepBackward, gpa_step = differentiable_op(SPEC, "gpa_step")


# Outputs that are unique functions of the inputs, so compiled and reference kernels must agree
# on them (the saved factors hold singular vectors, unique only up to sign).
COMPARED_OUTPUTS = {FORWARD: (0, 1, 2), BACKWARD: (0, 1)}
# The reference shape `mean` is detached by design (docs/gpa.md, one_step): no gradient.
DETACHED_ARGUMENTS = {FORWARD: (2,)}


def samples(device="cpu", dtype=torch.float64):
    out = []
    for D in (3, 2):
        g = torch.Generator().manual_seed(2)
        S = torch.randn(2, 3, 5, D, generator=g, dtype=dtype).to(device)
        w = torch.rand(2, 3, 5, generator=g, dtype=dtype).add(0.5).to(device)
        mean = S.mean(1) + 0.1
        aligned, R, t, factors = torch.ops.procrustes.gpa_step(S, w, mean)
        grads = [torch.randn(x.shape, generator=g, dtype=dtype).to(device) for x in (aligned, R, t)]
        out += [
            (FORWARD, (S, None, mean)),
            (FORWARD, (S, w, mean)),
            (BACKWARD, (*grads, S, w, mean, R, factors)),
        ]
    return out
