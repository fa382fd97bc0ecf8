"""The ``special_procrustes`` op and its backward: schema, fake, autograd and reference kernels.

Kernels: csrc/ops/cpu/special_procrustes.cpp and csrc/ops/cuda/special_procrustes.cu over
csrc/core/polar3.h. Saved state: ``_layout.POLAR``. Derivation: docs/derivations.md, section 2.
The backward op takes M and allow_reflection although its kernel needs only the factors: the
double backward recomputes the first-order gradient from them.
"""
from __future__ import annotations

import torch

from .. import _layout, _library
from .. import reference as oracle
from ._autograd import contiguous_outputs, differentiate, or_zeros, register_op_pair
from ._functional import _OpSpec, differentiable_op, linearized

# Same constant as csrc/core/polar3.h: eps = POLAR_DAMPING * ||M||_F.
POLAR_DAMPING = 1e-5


# ---------------------------------------------------------------------------------------------
# math: the C++ backward's twin and the smooth form used for the double backward
# ---------------------------------------------------------------------------------------------
def polar_vjp_from_factors(grad_R, R, factors):
    """dL/dM = U' [(H - H^T) * d(sigma'_i + sigma'_j)] V^T with U' = R V, H = U'^T G V: the
    twin of csrc/core/polar3.h's polar3_vjp, in torch ops. Computed in the factors' dtype
    (float64, as the kernels), returned in grad_R's."""
    dtype = grad_R.dtype
    grad_R, R = grad_R.to(factors.dtype), R.to(factors.dtype)
    V = _layout.POLAR.get(factors, "V")
    sigma_p = _layout.POLAR.get(factors, "sigma_p")
    Up = R @ V
    H = Up.mT @ grad_R @ V
    # On sigma' / max|sigma'| as the kernel does (csrc/core/polar3.h): the damped reciprocal
    # squares the singular values, which leaves double's range at extreme scales.
    c = sigma_p.abs().amax(-1)
    c = torch.where(c > 0, c, torch.ones_like(c))[..., None]
    sp = sigma_p / c
    eps = POLAR_DAMPING * sp.norm(dim=-1)
    pair_sums = sp[..., :, None] + sp[..., None, :]
    Omega = (H - H.mT) * oracle.damped_reciprocal(pair_sums, eps[..., None, None]) / c[..., None]
    return (Up @ Omega @ V.mT).to(dtype)


def polar_derivative(T, M, R):
    """J T for J = dR/dM, the derivative of the polar factor R of M: T = dM gives the JVP dR,
    T = dL/dR the VJP dL/dM, because J is self-adjoint (docs/derivations.md, section 5):

        J T = R [h]x,  h = K^{-1} vee(R^T T - T^T R),  K = tr(Y) I - Y,  Y = sym(R^T M).

    K has eigenvalues sigma'_i + sigma'_j, so this equals ``polar_vjp_from_factors`` (same
    damping), but is a smooth function of (T, M, R): with R from the differentiable op it can be
    differentiated again in either mode. Runs on M / c for a power of two c near max|M| (R does
    not change, and J scales by 1/c exactly), in float64 whatever the input dtype: near a
    singular K the damping eps^2 sits far below float32 rounding of K^2."""
    dtype = T.dtype
    M, T, R = M.double(), T.double(), R.double()
    m = M.detach().abs().amax((-2, -1))
    c = torch.where((m > 0) & torch.isfinite(m), torch.ldexp(torch.ones_like(m), torch.frexp(m)[1]), torch.ones_like(m))
    c = c[..., None, None]
    M = M / c
    Y = R.mT @ M
    Y = 0.5 * (Y + Y.mT)
    eye = torch.eye(3, dtype=M.dtype, device=M.device)
    K = Y.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye - Y
    g = oracle.vee(R.mT @ T - T.mT @ R)
    eps = POLAR_DAMPING * M.detach().flatten(-2).norm(dim=-1)
    return (R @ oracle.hat(oracle.damped_symmetric_solve(K, g, eps)) / c).to(dtype)


def polar_vjp(grad_R, M, allow_reflection: bool = False):
    """dL/dM of the polar factor as a smooth function of (grad_R, M): ``polar_derivative`` with R
    from the differentiable op."""
    return polar_derivative(grad_R, M, special_procrustes(M, allow_reflection)[0])


# ---------------------------------------------------------------------------------------------
# reference kernels (registered where the extension provides none)
# ---------------------------------------------------------------------------------------------
def reference_kernel(M, allow_reflection):
    """In float64 inside, like the kernels; the factors stay float64 (_layout.FACTOR_DTYPE)."""
    R, factors = oracle.special_procrustes_svd(M.to(_layout.FACTOR_DTYPE), allow_reflection)
    return contiguous_outputs((R.to(M.dtype), factors))


def reference_backward_kernel(grad_R, M, R, factors, allow_reflection):
    return polar_vjp_from_factors(grad_R.to(M.dtype), R, factors.to(_layout.FACTOR_DTYPE)).contiguous()


FORWARD = _library.define("special_procrustes(Tensor M, bool allow_reflection) -> (Tensor, Tensor)", reference_kernel)
BACKWARD = _library.define(
    "special_procrustes_backward(Tensor grad_R, Tensor M, Tensor R, Tensor factors, bool allow_reflection) -> Tensor",
    reference_backward_kernel,
)


# ---------------------------------------------------------------------------------------------
# fakes: shapes and dtypes only, for torch.compile, export and opcheck
# ---------------------------------------------------------------------------------------------
@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(M, allow_reflection):
    torch._check(M.dim() == 3 and M.shape[1] == 3 and M.shape[2] == 3)
    B = M.shape[0]
    return M.new_empty(B, 3, 3), M.new_empty(B, _layout.POLAR.rows, 3, dtype=_layout.FACTOR_DTYPE)


@torch.library.register_fake(f"procrustes::{BACKWARD}")
def _backward_fake(grad_R, M, R, factors, allow_reflection):
    return M.new_empty(M.shape[0], 3, 3)


# ---------------------------------------------------------------------------------------------
# autograd
# ---------------------------------------------------------------------------------------------
def _setup(ctx, inputs, output):
    M, allow_reflection = inputs
    R, factors = output
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(M, R, factors)


def _backward(ctx, grad_R, grad_factors):
    # `factors` is an internal output; its gradient is ignored by design.
    M, R, factors = ctx.saved_tensors
    grad_M = torch.ops.procrustes.special_procrustes_backward(or_zeros(grad_R, R), M, R, factors, ctx.allow_reflection)
    return grad_M, None


def _backward_setup(ctx, inputs, output):
    grad_R, M, R, factors, allow_reflection = inputs
    ctx.allow_reflection = allow_reflection
    ctx.save_for_backward(grad_R, M)


def _double_backward(ctx, grad_grad_M):
    grad_R, M = ctx.saved_tensors
    d_grad_R, d_M = differentiate(lambda g, m: (polar_vjp(g, m, ctx.allow_reflection),), (grad_R, M), (grad_grad_M,))
    # R and factors are functions of M: their influence is already inside d_M.
    return d_grad_R, d_M, None, None, None


register_op_pair(FORWARD, BACKWARD, (_backward, _setup), (_double_backward, _backward_setup), "procrustes.special_procrustes")


# ---------------------------------------------------------------------------------------------
# the public route: Functions for every autodiff mode and torch.func transform
# ---------------------------------------------------------------------------------------------
def _polar_jvp(tangents, tensors, saved, statics):
    (dM,), (M,), R = tangents, tensors, saved[0]
    return (polar_derivative(dM, M, R),)


def _polar_first_order(grads, tensors, statics):
    (M,), (allow_reflection,) = tensors, statics
    return (polar_derivative(grads[0], M, special_procrustes(M, allow_reflection)[0]),)


def _polar_backward_jvp(tangents, inputs, statics):
    # The tangent of polar_derivative(g, M, R) with R's own tangent (given, or from M), in plain
    # torch ops: see _functional._OpSpec on why no Function may be called here.
    grad_R, M, R, _ = inputs
    d_grad, d_M, d_R = tangents[:3]
    d_grad = torch.zeros_like(grad_R) if d_grad is None else d_grad
    d_M = torch.zeros_like(M) if d_M is None else d_M
    if d_R is None:
        d_R = polar_derivative(d_M, M, R)
    return linearized(polar_derivative, (grad_R, M, R), (d_grad, d_M, d_R))[0]


SPEC = _OpSpec(
    torch.ops.procrustes.special_procrustes.default, torch.ops.procrustes.special_procrustes_backward.default,
    composite=None, n_tensors=1, n_outputs=2, n_differentiable=1, saved_outputs=(0, 1),
    jvp=_polar_jvp, first_order=_polar_first_order, backward_jvp=_polar_backward_jvp,
)
SpecialProcrustes, SpecialProcrustesBackward, special_procrustes = differentiable_op(SPEC, "special_procrustes")


# ---------------------------------------------------------------------------------------------
# sample inputs, for the generic opcheck and gradient tests
# ---------------------------------------------------------------------------------------------
# Outputs that are unique functions of the inputs, so compiled and reference kernels must agree
# on them (the saved factors hold singular vectors, unique only up to sign).
COMPARED_OUTPUTS = {FORWARD: (0,), BACKWARD: (0,)}


def samples(device="cpu", dtype=torch.float64):
    """(op name, args) pairs that exercise both ops, well conditioned (gradcheck-safe)."""
    g = torch.Generator().manual_seed(0)
    M = (torch.randn(4, 3, 3, generator=g, dtype=dtype) + 2 * torch.eye(3, dtype=dtype)).to(device)
    R, factors = torch.ops.procrustes.special_procrustes(M, False)
    grad_R = torch.randn(4, 3, 3, generator=g, dtype=dtype).to(device)
    return [
        (FORWARD, (M, False)),
        (FORWARD, (M, True)),
        (BACKWARD, (grad_R, M, R, factors, False)),
    ]
