"""torch.compile(fullgraph=True) over the public API (opcheck of every op: test_ops_generic.py)."""
import pytest
import torch

import procrustes
from helpers import well_conditioned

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


def test_compile_fullgraph_with_strided_inputs():
    """Transposed views: the fakes must promise the contiguous outputs the kernels return."""
    torch._dynamo.reset()

    def loss_fn(Xt, Yt, St):
        X, Y, S = Xt.transpose(-1, -2), Yt.transpose(-1, -2), St.transpose(-1, -2)
        R, t, s = procrustes.kabsch(X, Y, scale=True)
        aligned = procrustes.gpa(S).aligned
        return R.sum() + t.square().sum() + s.sum() + aligned.square().sum()

    compiled = torch.compile(loss_fn, fullgraph=True, backend="aot_eager")
    g = torch.Generator().manual_seed(5)
    Xt = torch.randn(4, 3, 9, generator=g, requires_grad=True)
    Yt = torch.randn(4, 3, 9, generator=g, requires_grad=True)
    St = torch.randn(2, 5, 3, 7, generator=g, requires_grad=True)
    expected = torch.autograd.grad(loss_fn(Xt, Yt, St), (Xt, Yt, St))
    got = torch.autograd.grad(compiled(Xt, Yt, St), (Xt, Yt, St))
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
