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
from ._autograd import contiguous_outputs, differentiate, or_zeros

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


def polar_vjp(grad_R, M, allow_reflection: bool = False):
    """dL/dM = R [h]x with h = (tr(Y) I - Y)^{-1} vee(R^T G - G^T R), Y = sym(R^T M).

    tr(Y) I - Y has eigenvalues sigma'_i + sigma'_j, so this equals ``polar_vjp_from_factors``
    (same damping); unlike it, it is a smooth function of (grad_R, M), with R from the
    differentiable op. Runs in float64 whatever the input dtype: near a singular K the
    damping eps^2 sits far below float32 rounding of K^2."""
    dtype = M.dtype
    M = M.double()
    grad_R = grad_R.double()
    R = torch.ops.procrustes.special_procrustes(M, allow_reflection)[0]
    Y = R.mT @ M
    Y = 0.5 * (Y + Y.mT)
    eye = torch.eye(3, dtype=M.dtype, device=M.device)
    K = Y.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye - Y
    g = oracle.vee(R.mT @ grad_R - grad_R.mT @ R)
    eps = POLAR_DAMPING * M.detach().flatten(-2).norm(dim=-1)
    return (R @ oracle.hat(oracle.damped_symmetric_solve(K, g, eps))).to(dtype)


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


torch.library.register_autograd(f"procrustes::{FORWARD}", _backward, setup_context=_setup)
torch.library.register_autograd(f"procrustes::{BACKWARD}", _double_backward, setup_context=_backward_setup)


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
