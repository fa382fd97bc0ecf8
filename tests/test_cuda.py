"""CUDA kernels: parity with the CPU kernels, gradients, no host sync, CUDA graphs, NaN
isolation. Every test skips cleanly on a machine without a CUDA device."""
import pytest
import torch

import procrustes
from procrustes.testing import (MATRIX_FAMILIES, POINT_FAMILIES, check_gradients, gpa_sequences, random_rotations,
                                well_conditioned)

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
cuda = torch.device("cuda")


def test_every_op_has_a_compiled_cuda_kernel():
    from procrustes import _library

    for name in _library.SCHEMAS:
        assert _library.kernel_sources()[(name, "CUDA")] == "cpp", name


# Families whose nearest rotation is unique, so CPU and GPU must agree on it; in the others
# (rank <= 1, sigma'_2 + sigma'_3 = 0) any rounding may pick another valid rotation.
UNIQUE_MATRICES = ("zero", "identity", "rank_two", "nearly_repeated", "triple_repeated")
UNIQUE_POINT_SETS = ("identical_cube", "rotated_cube", "coplanar", "all_coincident", "mirror_image")


@pytest.mark.parametrize("allow_reflection", [False, True])
def test_special_procrustes_parity_including_degenerate_families(allow_reflection):
    unique = [MATRIX_FAMILIES[k]()[None] for k in UNIQUE_MATRICES]
    M = torch.cat([torch.randn(500, 3, 3, dtype=torch.float64)] + unique).float()
    cpu = procrustes.special_procrustes(M, allow_reflection=allow_reflection)
    gpu = procrustes.special_procrustes(M.to(cuda), allow_reflection=allow_reflection).cpu()
    torch.testing.assert_close(gpu, cpu, atol=1e-5, rtol=0)
    others = torch.stack([f() for k, f in MATRIX_FAMILIES.items() if k not in UNIQUE_MATRICES]).float().to(cuda)
    R = procrustes.special_procrustes(others, allow_reflection=allow_reflection).double()
    torch.testing.assert_close(R.mT @ R, torch.eye(3, dtype=torch.float64, device=cuda).expand_as(R), atol=1e-6, rtol=0)


@pytest.mark.parametrize("allow_reflection", [False, True])
def test_special_procrustes2d_parity(allow_reflection):
    """The 2-D op: R, factors and gradient as on the CPU (the same core), M = 0 and NaN included."""
    g = torch.Generator().manual_seed(5)
    M = torch.randn(300, 2, 2, dtype=torch.float64, generator=g)
    M[7] = 0.0
    M[11, 0, 1] = float("nan")
    G = torch.randn(300, 2, 2, dtype=torch.float64, generator=g)
    for dtype in (torch.float32, torch.float64):
        op, backward = torch.ops.procrustes.special_procrustes2d, torch.ops.procrustes.special_procrustes2d_backward
        R, factors = op(M.to(dtype), allow_reflection)
        R_gpu, factors_gpu = op(M.to(dtype).to(cuda), allow_reflection)
        torch.testing.assert_close(R_gpu.cpu(), R, atol=1e-6, rtol=0, equal_nan=True)
        torch.testing.assert_close(factors_gpu.cpu(), factors, atol=1e-12, rtol=1e-12, equal_nan=True)
        g = backward(G.to(dtype), M.to(dtype), factors, allow_reflection)
        g_gpu = backward(G.to(dtype).to(cuda), M.to(dtype).to(cuda), factors_gpu, allow_reflection)
        torch.testing.assert_close(g_gpu.cpu(), g, atol=1e-5, rtol=1e-5, equal_nan=True)
    x = M[:4].to(cuda).requires_grad_()
    assert check_gradients(lambda m: procrustes.special_procrustes(m, allow_reflection=allow_reflection), (x,))


@pytest.mark.parametrize("scale", [False, True])
def test_kabsch_parity_including_degenerate_families(scale):
    for name in UNIQUE_POINT_SETS:
        X, Y, _ = POINT_FAMILIES[name]()
        for dtype in (torch.float32, torch.float64):
            a = procrustes.kabsch(X.to(dtype), Y.to(dtype), scale=scale)
            b = procrustes.kabsch(X.to(dtype).to(cuda), Y.to(dtype).to(cuda), scale=scale)
            torch.testing.assert_close(b.rotation.cpu(), a.rotation, atol=1e-5, rtol=0)
    X, Y = torch.randn(300, 17, 3), torch.randn(300, 17, 3)
    w = torch.rand(300, 17)
    for a, b in zip(procrustes.kabsch(X, Y, w, scale=scale), procrustes.kabsch(X.to(cuda), Y.to(cuda), w.to(cuda), scale=scale)):
        torch.testing.assert_close(b.cpu(), a, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("scale", [False, True])
def test_gpa_parity(scale):
    S = gpa_sequences(8, 16, 17, seed=3).S.float()
    w = torch.rand(8, 16, 17) + 0.1
    a = procrustes.gpa(S, w, scale=scale)
    b = procrustes.gpa(S.to(cuda), w.to(cuda), scale=scale)
    torch.testing.assert_close(b.rotations.cpu(), a.rotations, atol=1e-5, rtol=0)
    torch.testing.assert_close(b.aligned.cpu(), a.aligned, atol=1e-4, rtol=1e-5)
    assert torch.equal(b.n_iter.cpu(), a.n_iter) and torch.equal(b.converged.cpu(), a.converged)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gpa_step_2d_parity_with_masks_and_nan(dtype):
    """The 2-D gpa_step (kabsch2d.h's closed form per frame): outputs, factors and gradients
    as the CPU kernels, a masked NaN point and a NaN frame included."""
    g = torch.Generator().manual_seed(21)
    S = torch.randn(4, 6, 9, 2, dtype=torch.float64, generator=g)
    w = torch.rand(4, 6, 9, dtype=torch.float64, generator=g) + 0.2
    w[0, 1, 2] = 0.0
    S[0, 1, 2] = float("nan")  # masked: reaches nothing
    S[3, 4, 5, 1] = float("nan")  # unmasked: frame (3, 4) alone is NaN
    mean = torch.randn(4, 9, 2, dtype=torch.float64, generator=g)
    S, w, mean = S.to(dtype), w.to(dtype), mean.to(dtype)
    tol = dict(atol=1e-5, rtol=1e-5) if dtype == torch.float32 else dict(atol=1e-12, rtol=1e-12)
    cpu = torch.ops.procrustes.gpa_step(S, w, mean)
    gpu = torch.ops.procrustes.gpa_step(S.to(cuda), w.to(cuda), mean.to(cuda))
    for a, b in zip(cpu, gpu):
        torch.testing.assert_close(b.cpu(), a, equal_nan=True, **tol)
    grads = [torch.randn(x.shape, dtype=dtype, generator=g) for x in cpu[:3]]
    grads[0][0, 1, 2] = 0.0
    gc = torch.ops.procrustes.gpa_step_backward(*grads, S, w, mean, cpu[1], cpu[3])
    gg = torch.ops.procrustes.gpa_step_backward(*(x.to(cuda) for x in grads), S.to(cuda), w.to(cuda), mean.to(cuda),
                                                gpu[1], gpu[3])
    for a, b in zip(gc, gg):
        torch.testing.assert_close(b.cpu(), a, equal_nan=True, **tol)
    assert gg[0][0, 1, 2].eq(0).all() and gg[1][0, 1, 2].eq(0)


def test_gradcheck_on_cuda_float64():
    M = well_conditioned(3).to(cuda).requires_grad_()
    assert check_gradients(procrustes.special_procrustes, (M,))
    X = torch.randn(2, 6, 3, dtype=torch.float64, device=cuda, requires_grad=True)
    Y = (X.detach() @ random_rotations(1)[0].to(cuda).mT + 0.3 * torch.randn_like(X)).requires_grad_()
    assert check_gradients(lambda x, y: tuple(procrustes.kabsch(x, y, scale=True)), (X, Y), gradgrad=False)
    S = gpa_sequences(1, 3, 5, seed=4).S.to(cuda).requires_grad_()
    mean = procrustes.gpa(S.detach()).mean
    assert check_gradients(lambda s: torch.ops.procrustes.gpa_step(s, None, mean)[:3], (S,), gradgrad=False)
    S2 = torch.randn(1, 3, 5, 2, dtype=torch.float64, device=cuda, requires_grad=True)
    mean2 = S2.detach().mean(1) + 0.1
    assert check_gradients(lambda s: torch.ops.procrustes.gpa_step(s, None, mean2)[:3], (S2,), gradgrad=False)
    assert check_gradients(lambda s: procrustes.gpa(s, tol=0.0, max_iter=3, backward="unroll").aligned, (S,),
                           gradgrad=False)


def test_no_host_sync_in_the_ops():
    S = gpa_sequences(4, 8, 9, seed=5).S.float().to(cuda).requires_grad_()
    X, Y = torch.randn(64, 17, 3, device=cuda, requires_grad=True), torch.randn(64, 17, 3, device=cuda)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        R, t, s = procrustes.kabsch(X, Y)
        aligned = procrustes.GPALayer()(S)
        torch.autograd.grad(R.sum() + t.sum() + aligned.square().sum(), (X, S))
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_cuda_graph_capture_of_gpa_layer_forward_and_backward():
    layer = procrustes.GPALayer()
    static_S = gpa_sequences(4, 8, 9, seed=6).S.float().to(cuda).requires_grad_()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(2):  # warm-up outside the graph
            torch.autograd.grad(layer(static_S).square().sum(), static_S)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        static_out = layer(static_S)
        (static_grad,) = torch.autograd.grad(static_out.square().sum(), static_S)
    new = gpa_sequences(4, 8, 9, seed=7).S.float().to(cuda)
    with torch.no_grad():
        static_S.copy_(new)
    graph.replay()
    x = new.clone().requires_grad_()
    expected = layer(x)
    (expected_grad,) = torch.autograd.grad(expected.square().sum(), x)
    torch.testing.assert_close(static_out, expected)
    torch.testing.assert_close(static_grad, expected_grad)


def test_nan_isolation_between_items():
    M = torch.randn(10, 3, 3, device=cuda)
    M[3, 1, 1] = float("nan")
    R = procrustes.special_procrustes(M)
    assert torch.isnan(R[3]).all() and torch.isfinite(R[[0, 1, 2, 4, 5, 6, 7, 8, 9]]).all()
    S = gpa_sequences(3, 5, 6, seed=8).S.float().to(cuda)
    S[1, 2, 3, 0] = float("nan")
    out = procrustes.gpa(S)
    assert torch.isnan(out.aligned[1]).all() and not out.converged[1].item()
    torch.testing.assert_close(out.aligned[[0, 2]], procrustes.gpa(S[[0, 2]]).aligned)


def test_bad_arguments_fail_alike_on_both_devices():
    """One argument contract (csrc/ops/checks.h): the same calls raise the same ValueError."""
    X, Y = torch.randn(4, 6, 3, dtype=torch.float64), torch.randn(4, 6, 3, dtype=torch.float64)
    w = torch.rand(4, 6, dtype=torch.float64)
    w[2, 3] = -1.0
    S = torch.randn(2, 3, 6, 3, dtype=torch.float64)
    calls = [
        lambda d: torch.ops.procrustes.kabsch(X.to(d), Y.to(d), w.to(d), False, False),
        lambda d: torch.ops.procrustes.kabsch(X.to(d), Y[:, :4].to(d), None, False, False),
        lambda d: torch.ops.procrustes.gpa(S.to(d), w[:2, None].expand(2, 3, 6).to(d), 1e-8, 10, False, True, False),
        lambda d: torch.ops.procrustes.gpa_step(S.to(d), None, S[:, 0, :4].to(d)),
        lambda d: torch.ops.procrustes.special_procrustes(X.to(d), False),
    ]
    for call in calls:
        messages = []
        for device in ("cpu", cuda):
            with pytest.raises(ValueError) as info:
                call(device)
            messages.append(str(info.value))
        assert messages[0] == messages[1]
