"""The ``gpa_implicit_backward`` op: the whole implicit backward of GPA (docs/gpa.md,
"implicit") in one call, dL/dS at the converged fixed point from the cotangents of (aligned,
rotations, translations, mean).

Kernels: csrc/ops/cpu/gpa_implicit.cpp and csrc/ops/cuda/gpa_implicit.cu over
csrc/core/gpa_implicit.h (and csrc/core/gpa_implicit2d.h for 2-D points: aligned (B, F, P, 2),
R (B, F, 2, 2), t (B, F, 2), mean (B, P, 2)), in double whatever the dtype. The reference kernel
is the torch code of ``procrustes.gpa_implicit`` (``torch_backward``), and for 2-D that of
``procrustes.gpa_implicit_nd`` (its dense solve; it reports 1). In 2-D the kernels have the
iterative solve only: every ``solve`` runs it, and what it cannot vouch for comes back 0. ``solve``: 0 picks the cheapest of the
iterative (conjugate gradients), structured (Woodbury) and dense solves per shape, 1, 2 and 3
force the dense, structured or iterative one (the iterative one falls back to the cheaper direct
one for a sequence it cannot vouch for). Returns (grad_S, solved): solved (B,) int8 says per
sequence which solve answered (3 iterative, 2 structured, 1 dense; F = 1 needs none and reads 1),
or 0 where none could vouch for it (an indefinite system, a non-finite input; the CUDA kernel
also gives 0 where the structured solve fails, without trying the dense one): grad_S is NaN there and ``procrustes.gpa_implicit.backward_vjp`` redoes those
sequences with the torch code. The reference kernel never leaves one unsolved and reports the
solve torch's rule picks.

First order only: the op has no derivative (the implicit mode refuses double backward before
it would be needed). Zero weights are masks (docs/api.md), as in the torch code.
"""
from __future__ import annotations

import torch

from .. import _library
from ..gpa_implicit import solve_method, torch_backward
from ._autograd import contiguous_outputs

_METHODS = {0: "auto", 1: "dense", 2: "structured", 3: "iterative"}
_SOLVED = {"dense": 1, "structured": 2, "iterative": 3}


def reference_kernel(aligned, weights, R, t, mean, grad_aligned, grad_R, grad_t, grad_mean, center, solve):
    if solve not in _METHODS:
        raise ValueError(
            f"gpa_implicit_backward: solve must be 0 (auto), 1 (dense), 2 (structured) or 3 (iterative); got {solve}")
    if aligned.dim() != 4 or aligned.shape[3] not in (2, 3):
        raise ValueError("gpa_implicit_backward: aligned must have shape (B, F, P, 3) or (B, F, P, 2); got "
                         f"{tuple(aligned.shape)}")
    B, F, P, D = aligned.shape
    method = _METHODS[solve]
    with torch.no_grad():
        if D == 2:  # the so(D) code has one solve, the dense one
            from ..gpa_implicit_nd import torch_backward as nd_backward  # lazy: it imports gpa_implicit
            grad_S = nd_backward(weights, aligned, R, t, mean, grad_aligned, grad_R, grad_t, grad_mean, center)
        else:
            grad_S = torch_backward(weights, aligned, R, t, mean, grad_aligned, grad_R, grad_t, grad_mean, center,
                                    method)
    code = _SOLVED["dense" if D == 2 else solve_method(F, P, method, B)]
    return contiguous_outputs((grad_S, torch.full((B,), code, dtype=torch.int8, device=aligned.device)))


FORWARD = _library.define(
    "gpa_implicit_backward(Tensor aligned, Tensor? weights, Tensor R, Tensor t, Tensor mean, Tensor? grad_aligned, "
    "Tensor? grad_R, Tensor? grad_t, Tensor? grad_mean, bool center, int solve) -> (Tensor, Tensor)",
    reference_kernel,
)


@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(aligned, weights, R, t, mean, grad_aligned, grad_R, grad_t, grad_mean, center, solve):
    torch._check(aligned.dim() == 4 and aligned.shape[3] in (2, 3))
    return aligned.new_empty(aligned.shape), aligned.new_empty(aligned.shape[0], dtype=torch.int8)


def _not_differentiable(ctx, *grads):
    raise RuntimeError(
        "procrustes::gpa_implicit_backward is first order only: it is the backward of "
        "procrustes.gpa(..., backward='implicit'), which refuses double backward (docs/gpa.md)"
    )


def _setup(ctx, inputs, output):
    pass


torch.library.register_autograd(f"procrustes::{FORWARD}", _not_differentiable, setup_context=_setup)

# Only the gradient is a unique function of the inputs (the reference reports its own rule's solve).
COMPARED_OUTPUTS = {FORWARD: (0,)}
# Ops without a derivative of their own: the generic tests skip their autograd checks.
NOT_DIFFERENTIABLE = (FORWARD,)


def _converged(g, B, F, P, dtype, device, weights=None, D=3):
    """A GPA problem at its fixed point: frames near one shape, randomly rotated (D = 2 or 3)."""
    shape = torch.randn(P, D, generator=g, dtype=dtype)
    Q, _ = torch.linalg.qr(torch.randn(B, F, D, D, generator=g, dtype=dtype))
    S = (shape + 0.1 * torch.randn(B, F, P, D, generator=g, dtype=dtype)) @ Q.mT
    S = (S + torch.randn(B, F, 1, D, generator=g, dtype=dtype)).to(device)
    w = None if weights is None else weights.to(device)
    return S, torch.ops.procrustes.gpa(S, w, 1e-24, 500, False, True, False)


def samples(device="cpu", dtype=torch.float64):
    g = torch.Generator().manual_seed(4)
    w = torch.rand(2, 5, 6, generator=g, dtype=dtype).add(0.5)
    w[0, 2, 1] = 0.0
    out = []
    # 2-D last, so that the 3-D samples draw what they drew before 2-D had a kernel.
    for weights, center, solve, D in ((None, True, 0, 3), (w, True, 1, 3), (w, False, 2, 3), (w, True, 3, 3),
                                      (None, True, 0, 2), (w, False, 3, 2)):
        S, (aligned, R, t, _, mean, _, _) = _converged(g, 2, 5, 6, dtype, device, weights, D)
        grads = [torch.randn(x.shape, generator=g, dtype=dtype).to(device) for x in (aligned, R, t, mean)]
        if solve == 2:
            grads[1] = None  # an absent cotangent
        wd = None if weights is None else weights.to(device)
        out.append((FORWARD, (aligned, wd, R, t, mean, *grads, center, solve)))
    return out
