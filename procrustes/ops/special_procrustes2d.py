"""The ``special_procrustes2d`` op and its backward: the nearest rotation (or orthogonal matrix)
to 2x2 matrices in closed form (schema, fake, autograd and reference kernels).

Kernels: csrc/ops/cpu/special_procrustes2d.cpp and csrc/ops/cuda/special_procrustes2d.cu over
csrc/core/special_procrustes2d.h, which reuses kabsch2d's rotation step. Saved factors:
``FACTORS`` below (csrc/core/special_procrustes2d.h's Rotation2dFactors). Math: docs/kabsch2d.md
and docs/derivations.md section 6. The torch closed form procrustes.polar_nd._rotation_2d is the
reference the kernels match. The backward op takes M and allow_reflection although its kernel
needs only the factors: the double backward recomputes the first-order gradient from M.
"""
from __future__ import annotations

import torch

from .. import _layout, _library
from ..polar_nd import _rotation_2d
from ..reference import _nan_where
from ._autograd import contiguous_outputs, differentiate, or_zeros, register_op_pair
from ._functional import _OpSpec, differentiable_op
from .kabsch2d import _angle_derivative, _rotation_of, rotation_vjp

# Columns of the (B, 8) float64 factors: R's cosine and sine, the reflection flag, (u0, u1) and
# den = r^2 + eps^2 of M at unit scale, that unit (a power of two), and tr(R^T M).
FACTOR_SIZE = 8
FACTORS = {"c": 0, "s": 1, "reflection": 2, "u": slice(3, 5), "den": 5, "unit": 6, "trace": 7}


def _get(factors, field):
    return factors[..., FACTORS[field]]


# ---------------------------------------------------------------------------------------------
# math: the C++ backward's twin and the smooth forms used for forward mode and the double backward
# ---------------------------------------------------------------------------------------------
def _pieces(M, allow_reflection: bool):
    """(reflection, c, s, u0, u1, den, unit) of M, as rotation_vjp takes them."""
    _, reflection, c, s, u0, u1, den, _, unit = _rotation_of(M, allow_reflection)
    return reflection, c, s, u0, u1, den, unit


def factors_of(M, allow_reflection: bool):
    """The factors (B, 8) of M in M's dtype; twin of csrc/core/special_procrustes2d.h."""
    _, reflection, c, s, u0, u1, den, trace, unit = _rotation_of(M, allow_reflection)
    return torch.stack((c, s, reflection.to(M.dtype), u0, u1, den, unit, trace), -1)


def rotation2d_vjp_from_factors(grad_R, factors):
    """dL/dM from the saved factors, in their dtype (float64, as the kernels), returned in
    grad_R's: twin of csrc/core/special_procrustes2d.h's backward. NaN factors (a non-finite
    item) give a NaN gradient."""
    dtype = grad_R.dtype
    G = grad_R.to(factors.dtype)
    u = _get(factors, "u")
    grad_M = rotation_vjp(G, _get(factors, "reflection") != 0, _get(factors, "c"), _get(factors, "s"),
                          u[..., 0], u[..., 1], _get(factors, "den"), _get(factors, "unit"))
    return _nan_where(~torch.isfinite(factors).all(-1), grad_M).to(dtype)


def rotation2d_vjp(grad_R, M, allow_reflection: bool):
    """dL/dM as a smooth function of (grad_R, M) in plain torch ops (so that torch.func can
    differentiate it again in either mode): the same formula as the kernels, with R, u and den
    recomputed from M."""
    return rotation_vjp(grad_R, *_pieces(M, allow_reflection))


def rotation2d_jvp(dM, M, allow_reflection: bool):
    """dR = dR/dtheta d theta with the kernels' damped d theta = (u0 du1 - u1 du0) / den, at unit
    scale (du from dM times the unit, as rotation_vjp's)."""
    reflection, c, s, u0, u1, den, unit = _pieces(M, allow_reflection)
    du0 = torch.where(reflection, dM[..., 0, 0] - dM[..., 1, 1], dM[..., 0, 0] + dM[..., 1, 1])
    du1 = torch.where(reflection, dM[..., 1, 0] + dM[..., 0, 1], dM[..., 1, 0] - dM[..., 0, 1])
    positive = den > 0
    safe_den = torch.where(positive, den, torch.ones_like(den))
    d_angle = torch.where(positive, (u0 * du1 - u1 * du0) / safe_den * unit, torch.zeros_like(den))
    return _angle_derivative(reflection, c, s) * d_angle[..., None, None]


# ---------------------------------------------------------------------------------------------
# reference kernels (registered where the extension provides none)
# ---------------------------------------------------------------------------------------------
def _check_matrices(op, M):
    if M.dim() != 3 or M.shape[1] != 2 or M.shape[2] != 2:
        raise ValueError(f"{op}: M must have shape (B, 2, 2); got {tuple(M.shape)}")


def reference_kernel(M, allow_reflection):
    """polar_nd's closed form (atan2, cos, sin), in float64 inside like the kernels; a non-finite
    item (Inf too, where atan2 could still give an angle) is NaN, as in the kernels."""
    _check_matrices("special_procrustes2d", M)
    Mw = M.to(_layout.FACTOR_DTYPE)
    bad = ~torch.isfinite(Mw).flatten(-2).all(-1)
    R = _nan_where(bad, _rotation_2d(Mw, allow_reflection))
    factors = _nan_where(bad, factors_of(Mw, allow_reflection))
    return contiguous_outputs((R.to(M.dtype), factors))


def reference_backward_kernel(grad_R, M, factors, allow_reflection):
    _check_matrices("special_procrustes2d_backward", M)
    return rotation2d_vjp_from_factors(grad_R.to(M.dtype), factors.to(_layout.FACTOR_DTYPE)).contiguous()


FORWARD = _library.define("special_procrustes2d(Tensor M, bool allow_reflection) -> (Tensor, Tensor)",
                          reference_kernel)
BACKWARD = _library.define(
    "special_procrustes2d_backward(Tensor grad_R, Tensor M, Tensor factors, bool allow_reflection) -> Tensor",
    reference_backward_kernel,
)


# ---------------------------------------------------------------------------------------------
# fakes
# ---------------------------------------------------------------------------------------------
@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(M, allow_reflection):
    torch._check(M.dim() == 3 and M.shape[1] == 2 and M.shape[2] == 2)
    B = M.shape[0]
    return M.new_empty(B, 2, 2), M.new_empty(B, FACTOR_SIZE, dtype=_layout.FACTOR_DTYPE)


@torch.library.register_fake(f"procrustes::{BACKWARD}")
def _backward_fake(grad_R, M, factors, allow_reflection):
    return M.new_empty(M.shape[0], 2, 2)


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------
def _setup(ctx, inputs, output):
    M, allow_reflection = inputs
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(M, output[1])


def _backward(ctx, grad_R, grad_factors):
    # `factors` is an internal output; its gradient is ignored by design.
    M, factors = ctx.saved_tensors
    grad_M = torch.ops.procrustes.special_procrustes2d_backward(
        or_zeros(grad_R, M), M, factors, ctx.allow_reflection)
    return grad_M, None


def _backward_setup(ctx, inputs, output):
    grad_R, M, factors, allow_reflection = inputs
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(grad_R, M)


def _double_backward(ctx, grad_grad_M):
    grad_R, M = ctx.saved_tensors
    d_grad_R, d_M = differentiate(lambda g, m: (rotation2d_vjp(g, m, ctx.allow_reflection),), (grad_R, M),
                                  (grad_grad_M,))
    # The factors are functions of M: their influence is already inside d_M.
    return d_grad_R, d_M, None, None


register_op_pair(FORWARD, BACKWARD, (_backward, _setup), (_double_backward, _backward_setup),
                 "procrustes.special_procrustes")


# ---------------------------------------------------------------------------------------------
# the public route: Functions for every autodiff mode and torch.func transform
# ---------------------------------------------------------------------------------------------
def _jvp(tangents, tensors, saved, statics):
    # From M, not the saved factors: under nested transforms M carries the outer levels.
    (dM,), (M,), (allow_reflection,) = tangents, tensors, statics
    wide = _layout.FACTOR_DTYPE
    return (rotation2d_jvp(dM.to(wide), M.to(wide), allow_reflection),)


def _first_order(grads, tensors, statics):
    (M,), (allow_reflection,) = tensors, statics
    return (rotation2d_vjp(grads[0], M, allow_reflection),)


SPEC = _OpSpec(
    torch.ops.procrustes.special_procrustes2d.default, torch.ops.procrustes.special_procrustes2d_backward.default,
    composite=None, n_tensors=1, n_outputs=2, n_differentiable=1, saved_outputs=(1,),
    jvp=_jvp, first_order=_first_order,
)
SpecialProcrustes2d, SpecialProcrustes2dBackward, special_procrustes2d = differentiable_op(
    SPEC, "special_procrustes2d")


# ---------------------------------------------------------------------------------------------
# sample inputs, for the generic opcheck and gradient tests
# ---------------------------------------------------------------------------------------------
# The outputs the generic tests compare and differentiate: R and the gradient. The factors are
# unique too (no SVD signs in them), but internal and not differentiable; their parity is
# checked in tests/test_special_procrustes2d_op.py.
COMPARED_OUTPUTS = {FORWARD: (0,), BACKWARD: (0,)}


def samples(device="cpu", dtype=torch.float64):
    """(op name, args) pairs that exercise both ops and both branches, well conditioned."""
    g = torch.Generator().manual_seed(3)
    M = torch.randn(4, 2, 2, generator=g, dtype=dtype) + 2 * torch.eye(2, dtype=dtype)
    M[3] = M[3] @ torch.tensor([[1.0, 0.0], [0.0, -3.0]], dtype=dtype)  # best reflected: det M < 0
    M = M.to(device)
    _, factors = torch.ops.procrustes.special_procrustes2d(M, True)
    grad_R = torch.randn(4, 2, 2, generator=g, dtype=dtype).to(device)
    return [
        (FORWARD, (M, False)),
        (FORWARD, (M, True)),
        (BACKWARD, (grad_R, M, factors, True)),
    ]
