"""The fused ``gpa`` op on 2-D points (csrc/core/gpa.h instantiated at D = 2): parity with the
torch loop it shares its algorithm with, exactness on rigid sequences, masks, NaN isolation,
magnitudes, and the one_step backward (the compiled gpa_step op without scale, the 2-D Kabsch
op with it; tests/test_gpa_step_2d.py has the op itself)."""
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck, gradgradcheck

import procrustes
from helpers import planar_sequences, rotations_2d
from procrustes import _library, reference_gpa

F64 = torch.float64
OP = torch.ops.procrustes.gpa
COMPILED = _library.kernel_sources()[("gpa", "CPU")] == "cpp"


def sequences(seed, B=3, F=6, P=8, deformation=0.2):
    return planar_sequences(seed, B, F, P, deformation)


def test_the_op_serves_2d_compiled():
    assert COMPILED, "the CPU gpa kernel is the compiled one"
    result = OP(sequences(0), None, 1e-10, 50, False, True, False)
    assert [tuple(t.shape) for t in result[:5]] == [(3, 6, 8, 2), (3, 6, 2, 2), (3, 6, 2), (3, 6), (3, 8, 2)]


@settings(deadline=None, max_examples=40)
@given(st.integers(1, 3), st.integers(1, 7), st.integers(2, 11), st.booleans(), st.booleans(), st.booleans(),
       st.sampled_from([None, "positive", "masked"]), st.sampled_from([F64, torch.float32]), st.integers(0, 10**6))
def test_matches_the_torch_loop(B, F, P, scale, center, init_mean, weights, dtype, seed):
    S = sequences(seed, B, F, P, deformation=0.5)
    w = None
    if weights is not None:
        g = torch.Generator().manual_seed(seed + 1)
        w = torch.rand(B, F, P, dtype=F64, generator=g) + 0.1
        if weights == "masked":
            w = torch.where(torch.rand(B, F, P, generator=g, dtype=F64) < 0.25, 0.0, w)
    args = (1e-10, 60, scale, center, init_mean)
    ours = OP(S.to(dtype), None if w is None else w.to(dtype), *args)
    loop = reference_gpa.gpa_loop(S.to(dtype).double(), None if w is None else w.to(dtype).double(), *args)
    tol = 1e-9 if dtype == F64 else 2e-5
    for a, b in zip(ours[:5], loop[:5]):
        assert a.dtype == dtype
        torch.testing.assert_close(a.double(), b, atol=tol * (1 + float(b.abs().max())), rtol=0, equal_nan=True)
    if dtype == F64:  # float32 storage can move a borderline stopping test by one iteration
        assert torch.equal(ours[5], loop[5]) and torch.equal(ours[6], loop[6])


def test_rigid_sequences_are_recovered_exactly():
    g = torch.Generator().manual_seed(3)
    shape = torch.randn(2, 1, 9, 2, dtype=F64, generator=g)
    R = rotations_2d(2 * 5, g).reshape(2, 5, 2, 2)
    S = shape @ R.mT + 3.0
    result = procrustes.gpa(S, tol=1e-20, max_iter=200)
    assert result.converged.all()
    spread = (result.aligned - result.aligned[:, :1]).abs().max()
    assert float(spread) < 1e-13
    torch.testing.assert_close(result.rotations[:, 0], torch.eye(2, dtype=F64).expand(2, 2, 2), rtol=0, atol=0)
    det = torch.linalg.det(result.rotations)
    torch.testing.assert_close(det, torch.ones_like(det), rtol=0, atol=1e-14)


@pytest.mark.parametrize("magnitude", [1e-150, 1e-20, 1e20, 1e150])
def test_any_float64_magnitude_runs_the_same_iterations(magnitude):
    S = sequences(4)
    a = procrustes.gpa(S)
    b = procrustes.gpa(S * magnitude)
    assert torch.equal(a.n_iter, b.n_iter)
    torch.testing.assert_close(b.rotations, a.rotations, rtol=0, atol=1e-13)
    torch.testing.assert_close(b.aligned / magnitude, a.aligned, rtol=1e-12, atol=1e-12)


def test_nan_in_one_sequence_stays_there():
    S = sequences(5)
    S[1, 2, 3, 1] = float("nan")
    result = procrustes.gpa(S)
    assert torch.isnan(result.aligned[1]).all() and torch.isnan(result.mean[1]).all()
    assert not result.converged[1] and result.n_iter[1] == 0
    clean = procrustes.gpa(S[[0, 2]])
    for a, b in zip(result[:5], clean[:5]):
        torch.testing.assert_close(a[[0, 2]], b, rtol=0, atol=0)


def test_masked_points_may_hold_nan():
    S = sequences(6)
    mask = torch.ones(3, 6, 8, dtype=torch.bool)
    mask[:, 1, 2] = False
    Sn = S.clone()
    Sn[:, 1, 2] = float("nan")
    a = procrustes.gpa(Sn, mask)
    b = procrustes.gpa(S, mask.to(F64))
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=0)
    torch.testing.assert_close(a.rotations, b.rotations, rtol=0, atol=0)
    assert torch.isnan(a.aligned[:, 1, 2]).all() and torch.isfinite(a.aligned[:, 1, :2]).all()


def test_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"gpa: S must have shape \(B, F, P, D\) with D = 2 or 3; got \(2, 3, 5, 4\)"):
        OP(torch.zeros(2, 3, 5, 4, dtype=F64), None, 1e-8, 10, False, True, False)
    with pytest.raises(ValueError, match="gpa: weights must be non-negative"):
        OP(sequences(7), -torch.ones(3, 6, 8, dtype=F64), 1e-8, 10, False, True, False)


def test_vmap_of_the_forward_equals_the_batched_call():
    S = sequences(8)
    per_item = torch.func.vmap(lambda s: procrustes.gpa(s).aligned)(S)
    torch.testing.assert_close(per_item, procrustes.gpa(S).aligned, rtol=0, atol=1e-14)


def test_compile_fullgraph_one_step_in_2d():
    torch._dynamo.reset()
    layer = procrustes.GPALayer()
    compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
    S = sequences(9).float()
    x, y = S.clone().requires_grad_(), S.clone().requires_grad_()
    a, b = compiled(x), layer(y)
    torch.testing.assert_close(a, b)
    (ga,) = torch.autograd.grad(a.square().sum(), x)
    (gb,) = torch.autograd.grad(b.square().sum(), y)
    torch.testing.assert_close(ga, gb, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("scale", [False, True])
@pytest.mark.parametrize("weighted", [False, True])
def test_one_step_on_the_kabsch_op_equals_the_torch_step(scale, weighted):
    """In 2-D the one_step backward runs on the compiled kabsch2d op; the torch step (polar_nd's
    closed form) is the same derivative."""
    from procrustes import gpa_one_step

    S = sequences(10, B=2, F=4, P=6)
    w = torch.rand(2, 4, 6, dtype=F64, generator=torch.Generator().manual_seed(11)) + 0.2 if weighted else None
    mean = procrustes.gpa(S, w, scale=scale).mean
    G = torch.randn(2, 4, 6, 2, dtype=F64, generator=torch.Generator().manual_seed(12))
    x, y = S.clone().requires_grad_(), S.clone().requires_grad_()
    fast = gpa_one_step._kabsch_step(x, w, mean, scale)
    slow = gpa_one_step._torch_step(y, w, mean, scale, True)
    for a, b in zip(fast, slow):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    (gx,) = torch.autograd.grad((fast[0] * G).sum() + fast[1].sum() + fast[2].sum(), x)
    (gy,) = torch.autograd.grad((slow[0] * G).sum() + slow[1].sum() + slow[2].sum(), y)
    torch.testing.assert_close(gx, gy, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("scale", [False, True])
def test_one_step_gradcheck_gradgradcheck_and_forward_ad(scale):
    """one_step is the derivative of one step against the detached mean, so it is checked on
    that step (the mean a constant), in every autodiff mode the registry claims for it."""
    from procrustes import gpa_one_step

    S = sequences(13, B=1, F=3, P=5)
    w = torch.rand(1, 3, 5, dtype=F64, generator=torch.Generator().manual_seed(14)) + 0.2
    mean = procrustes.gpa(S, w, scale=scale).mean

    def f(x):
        return gpa_one_step._kabsch_step(x, w, mean, scale)[:3]

    x = S.clone().requires_grad_()
    assert gradcheck(f, (x,), atol=1e-7, rtol=1e-5)
    assert gradgradcheck(f, (x,), atol=1e-6, rtol=1e-4)
    assert gradcheck(f, (x,), atol=1e-7, rtol=1e-5, check_forward_ad=True, check_backward_ad=False,
                     check_undefined_grad=False, check_batched_grad=False)
    # and procrustes.gpa's one_step gives exactly this step's gradient
    G = torch.randn(1, 3, 5, 2, dtype=F64, generator=torch.Generator().manual_seed(15))
    y = S.clone().requires_grad_()
    (g_layer,) = torch.autograd.grad((procrustes.gpa(y, w, scale=scale).aligned * G).sum(), y)
    (g_step,) = torch.autograd.grad((f(x)[0] * G).sum(), x)
    torch.testing.assert_close(g_layer, g_step, rtol=0, atol=1e-13)
