"""torch.library.opcheck on every op, and torch.compile(fullgraph=True) over the public API."""
import pytest
import torch

import procrustes
from helpers import well_conditioned

ops = torch.ops.procrustes


def _kabsch_args(dtype, weighted, requires_grad, B=3, P=7):
    g = torch.Generator().manual_seed(0)
    X = torch.randn(B, P, 3, dtype=dtype, generator=g)
    Y = torch.randn(B, P, 3, dtype=dtype, generator=g)
    w = torch.rand(B, P, dtype=dtype, generator=g) + 0.1 if weighted else None
    if requires_grad:
        X.requires_grad_()
        Y.requires_grad_()
        if w is not None:
            w.requires_grad_()
    return X, Y, w


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("requires_grad", [False, True])
@pytest.mark.parametrize("allow_reflection", [False, True])
def test_opcheck_special_procrustes(dtype, requires_grad, allow_reflection):
    M = well_conditioned(4).to(dtype).requires_grad_(requires_grad)
    torch.library.opcheck(ops.special_procrustes, (M, allow_reflection))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_opcheck_special_procrustes_backward(dtype):
    M = well_conditioned(4).to(dtype)
    R, factors = ops.special_procrustes(M, False)
    G = torch.randn(4, 3, 3, dtype=dtype)
    torch.library.opcheck(ops.special_procrustes_backward, (G, M, R, factors, False))
    torch.library.opcheck(
        ops.special_procrustes_backward, (G.requires_grad_(), M.requires_grad_(), R, factors, False)
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("requires_grad", [False, True])
@pytest.mark.parametrize("scale", [False, True])
def test_opcheck_kabsch(dtype, weighted, requires_grad, scale):
    X, Y, w = _kabsch_args(dtype, weighted, requires_grad)
    torch.library.opcheck(ops.kabsch, (X, Y, w, scale, False))


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("requires_grad", [False, True])
def test_opcheck_kabsch_backward(weighted, requires_grad):
    X, Y, w = _kabsch_args(torch.float64, weighted, False)
    R, t, s, factors = ops.kabsch(X, Y, w, True, False)
    g = torch.Generator().manual_seed(1)
    gR = torch.randn(3, 3, 3, dtype=torch.float64, generator=g)
    gt = torch.randn(3, 3, dtype=torch.float64, generator=g)
    gs = torch.randn(3, dtype=torch.float64, generator=g)
    if requires_grad:
        for a in (gR, gt, gs, X, Y) + ((w,) if w is not None else ()):
            a.requires_grad_()
    torch.library.opcheck(ops.kabsch_backward, (gR, gt, gs, X, Y, w, R, s, factors, True, False))


@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
def test_compile_fullgraph_forward_and_backward(backend):
    torch._dynamo.reset()

    def loss_fn(X, Y, w, M):
        R, t, s = procrustes.kabsch(X, Y, w, scale=True)
        aligned = procrustes.align_points(X, Y, w)
        Rm = procrustes.special_procrustes(M)
        return (R.square().sum() + t.sum() + s.sum() + (aligned - Y).square().mean() + Rm.sum())

    compiled = torch.compile(loss_fn, fullgraph=True, backend=backend)
    # Inductor's on-disk graph cache does not see a rebuilt extension's changed fake kernels.
    torch._inductor.config.fx_graph_cache = False
    X, Y, w = _kabsch_args(torch.float32, True, True, B=4, P=9)
    M = well_conditioned(5).float().requires_grad_()
    expected = loss_fn(X, Y, w, M)
    expected_grads = torch.autograd.grad(expected, (X, Y, w, M))
    got = compiled(X, Y, w, M)
    got_grads = torch.autograd.grad(got, (X, Y, w, M))
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    for a, b in zip(got_grads, expected_grads):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_compile_with_leading_batch_dims_and_dynamic_shapes():
    torch._dynamo.reset()
    fn = torch.compile(lambda X, Y: procrustes.kabsch(X, Y).rotation, fullgraph=True, backend="aot_eager", dynamic=True)
    for B in (2, 5):
        X, Y = torch.randn(B, 3, 11, 3), torch.randn(B, 3, 11, 3)
        torch.testing.assert_close(fn(X, Y), procrustes.kabsch(X, Y).rotation)
