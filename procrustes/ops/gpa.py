"""The fused ``gpa`` op: the whole GPA iteration of each sequence of 2-D or 3-D points in one call. It has no
autograd formula of its own: ``procrustes.gpa`` builds the backward modes around it.

Kernels: csrc/ops/cpu/gpa.cpp and csrc/ops/cuda/gpa.cu over csrc/core/gpa.h; the reference
kernel is the torch loop of ``procrustes.reference_gpa`` (same algorithm and gauge).
Returns (aligned, rotations, translations, scales, mean, n_iter, converged).
"""
from __future__ import annotations

import torch

from .. import _library
from ..reference_gpa import gpa_loop
from ._autograd import contiguous_outputs, register_batching_rule


def reference_kernel(S, weights, tol, max_iter, scale, center, init_mean):
    if S.dim() != 4 or S.shape[3] not in (2, 3):
        raise ValueError(f"gpa: S must have shape (B, F, P, D) with D = 2 or 3; got {tuple(S.shape)}")
    if weights is not None and bool((weights < 0).any()):
        raise ValueError("gpa: weights must be non-negative; got a negative weight")
    if max_iter < 1:
        raise ValueError(f"gpa: max_iter must be >= 1; got {max_iter}")
    with torch.no_grad():
        return contiguous_outputs(gpa_loop(S, weights, tol, max_iter, scale, center, init_mean))


FORWARD = _library.define(
    "gpa(Tensor S, Tensor? weights, float tol, int max_iter, bool scale, bool center, bool init_mean) "
    "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)",
    reference_kernel,
)


@torch.library.register_fake(f"procrustes::{FORWARD}")
def _fake(S, weights, tol, max_iter, scale, center, init_mean):
    torch._check(S.dim() == 4 and S.shape[3] in (2, 3))
    B, F, P, D = S.shape
    return (
        S.new_empty(B, F, P, D), S.new_empty(B, F, D, D), S.new_empty(B, F, D), S.new_empty(B, F),
        S.new_empty(B, P, D), S.new_empty(B, dtype=torch.long), S.new_empty(B, dtype=torch.bool),
    )  # fmt: skip


# Outputs that are unique functions of the inputs, so compiled and reference kernels must agree
# on them (the saved factors hold singular vectors, unique only up to sign).
COMPARED_OUTPUTS = {FORWARD: (0, 1, 2, 3, 4, 5, 6)}
# Ops without a derivative of their own: the generic tests skip their autograd checks.
NOT_DIFFERENTIABLE = (FORWARD,)


def _not_differentiable(ctx, *grads):
    raise RuntimeError(
        "procrustes::gpa is not differentiable itself: call procrustes.gpa(..., backward=...) or "
        "procrustes.GPALayer, which wrap it in one of the backward modes (docs/gpa.md)"
    )


def _setup(ctx, inputs, output):
    pass


torch.library.register_autograd(f"procrustes::{FORWARD}", _not_differentiable, setup_context=_setup)
register_batching_rule(f"procrustes::{FORWARD}")


def samples(device="cpu", dtype=torch.float64):
    g = torch.Generator().manual_seed(3)
    S = torch.randn(2, 4, 6, 3, generator=g, dtype=dtype).to(device)
    w = torch.rand(2, 4, 6, generator=g, dtype=dtype).add(0.5).to(device)
    planar = torch.randn(2, 4, 6, 2, generator=g, dtype=dtype).to(device)
    return [
        (FORWARD, (S, None, 1e-10, 50, False, True, False)),
        (FORWARD, (S, w, 1e-10, 50, True, True, True)),
        (FORWARD, (S, w, 1e-10, 50, False, False, False)),
        (FORWARD, (planar, None, 1e-10, 50, False, True, False)),
        (FORWARD, (planar, w, 1e-10, 50, True, True, True)),
    ]
