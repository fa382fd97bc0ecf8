"""The fused ``gpa_step`` op on 2-D points (csrc/core/gpa_step.h instantiated at D = 2, the
rotation in kabsch2d.h's closed form): parity with its torch twin, its composite and the two
torch paths the 2-D one_step ran on before (``_kabsch_step``, ``_torch_step``), in values and
gradients; every autodiff mode the one_step registry entry claims; masks, NaN isolation and the
argument checks."""
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck, gradgradcheck

import procrustes
from helpers import planar_sequences
from procrustes import _layout, _library, gpa_one_step
from procrustes.ops import gpa_step as gpa_step_op

F64 = torch.float64
OP = torch.ops.procrustes.gpa_step
BACKWARD = torch.ops.procrustes.gpa_step_backward
COMPILED = _library.kernel_sources()[("gpa_step", "CPU")] == "cpp"


def sequences(seed, B=2, F=5, P=7, deformation=0.2):
    return planar_sequences(seed, B, F, P, deformation)


def inputs(seed=40, B=2, F=5, P=7, weighted=True, zeros=False):
    S = sequences(seed, B, F, P)
    g = torch.Generator().manual_seed(seed + 1)
    w = torch.rand(B, F, P, dtype=F64, generator=g) + 0.2
    if zeros:
        w[0, 1, 2] = 0.0
        w[-1, :, 0] = 0.0  # a point masked in every frame of a sequence
    mean = procrustes.gpa(S, w).mean
    return S, (w if weighted else None), mean


def cotangents(outs, seed=1):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(o.shape, dtype=o.dtype, generator=g) for o in outs[:3])


def grads_of(step, S, w, G):
    x = S.clone().requires_grad_()
    wx = None if w is None else w.clone().requires_grad_()
    outs = step(x, wx)
    loss = sum((o * g).sum() for o, g in zip(outs[:3], G))
    return torch.autograd.grad(loss, (x,) + (() if w is None else (wx,)))


def test_the_op_serves_2d_compiled():
    if not COMPILED:
        pytest.skip("needs the compiled extension")
    S, w, mean = inputs()
    aligned, R, t, factors = OP(S, w, mean)
    assert aligned.shape == (2, 5, 7, 2) and R.shape == (2, 5, 2, 2) and t.shape == (2, 5, 2)
    assert factors.shape == (2, 5, _layout.STEP2D.rows, _layout.STEP2D.width) and factors.dtype == F64


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("weighted, zeros", [(False, False), (True, False), (True, True)])
def test_forward_and_backward_match_torch_twin_and_composite(weighted, zeros, dtype):
    S, w, mean = inputs(weighted=weighted, zeros=zeros)
    S, mean = S.to(dtype), mean.to(dtype)
    w = None if w is None else w.to(dtype)
    tol = dict(atol=1e-10, rtol=1e-10) if dtype == F64 else dict(atol=2e-5, rtol=2e-5)
    outs = OP(S, w, mean)
    ref = gpa_step_op.reference_kernel(S, w, mean)
    for a, b in zip(outs, ref):  # factors included: C, c, W and masked are unique
        torch.testing.assert_close(a, b, **tol)
    aligned, R, t, factors = outs
    torch.testing.assert_close(R.mT @ R, torch.eye(2, dtype=dtype).expand_as(R), **tol)
    assert (torch.linalg.det(R.double()) > 0).all()
    torch.testing.assert_close(aligned, S @ R.mT + t[..., None, :], **tol)
    G = cotangents(outs)
    kernel = BACKWARD(*G, S, w, mean, R, factors)
    twin = gpa_step_op.reference_backward_kernel(*G, S, w, mean, R, factors)
    composite = grads_of(lambda x, wx: gpa_step_op.gpa_step_composite(x, wx, mean), S, w, G)
    for k, (a, b) in enumerate(zip(kernel, twin)):
        if w is None and k == 1:
            assert a.numel() == 0
            continue
        torch.testing.assert_close(a, b, **tol)
        torch.testing.assert_close(a, composite[k], **(tol if dtype != F64 else dict(atol=1e-8, rtol=1e-8)))


@pytest.mark.parametrize("weighted, zeros", [(False, False), (True, False), (True, True)])
def test_values_and_gradients_match_the_kabsch_and_torch_steps(weighted, zeros):
    """The op is the same step as the kabsch2d-op path and the torch path it replaces."""
    S, w, mean = inputs(seed=50, weighted=weighted, zeros=zeros)
    fused = gpa_one_step._fused_step(S, w, mean)
    for other in (gpa_one_step._kabsch_step(S, w, mean, False), gpa_one_step._torch_step(S, w, mean, False, True)):
        for a, b in zip(fused, other):
            torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    G = cotangents(fused, seed=3)
    ours = grads_of(lambda x, wx: gpa_one_step._fused_step(x, wx, mean), S, w, G)
    for step in (lambda x, wx: gpa_one_step._kabsch_step(x, wx, mean, False),
                 lambda x, wx: gpa_one_step._torch_step(x, wx, mean, False, True)):
        for a, b in zip(ours, grads_of(step, S, w, G)):
            torch.testing.assert_close(a, b, atol=1e-11, rtol=1e-10)


def test_one_step_runs_on_the_op_in_2d(monkeypatch):
    """procrustes.gpa's default backward in 2-D (center, no scale) is exactly the op's step."""

    def refuse(*args):
        raise AssertionError("2-D one_step without scale must not run the kabsch2d path")

    monkeypatch.setattr(gpa_one_step, "_kabsch_step", refuse)
    S, w, _ = inputs(seed=60)
    G = torch.randn(S.shape, dtype=F64, generator=torch.Generator().manual_seed(61))
    x, wx = S.clone().requires_grad_(), w.clone().requires_grad_()
    result = procrustes.gpa(x, wx)
    g_layer = torch.autograd.grad((result.aligned * G).sum() + result.rotations.sum(), (x, wx))
    mean = result.mean.detach()
    y, wy = S.clone().requires_grad_(), w.clone().requires_grad_()
    aligned, R, t, _ = gpa_step_op.gpa_step(y, wy, mean)
    g_op = torch.autograd.grad((aligned * G).sum() + R.sum(), (y, wy))
    for a, b in zip(g_layer, g_op):
        assert torch.equal(a, b)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), B=st.integers(1, 3), F=st.integers(1, 4), P=st.integers(2, 9),
       scale=st.sampled_from([1e-3, 1.0, 1e4]), zero_fraction=st.sampled_from([0.0, 0.3]))
def test_property_kernel_twin_and_composite_agree(seed, B, F, P, scale, zero_fraction):
    g = torch.Generator().manual_seed(seed)
    S = scale * torch.randn(B, F, P, 2, dtype=F64, generator=g)
    mean = scale * torch.randn(B, P, 2, dtype=F64, generator=g)
    w = torch.rand(B, F, P, dtype=F64, generator=g) + 0.1
    w = torch.where(torch.rand(B, F, P, generator=g, dtype=F64) < zero_fraction, torch.zeros_like(w), w)
    outs = OP(S, w, mean)
    ref = gpa_step_op.reference_kernel(S, w, mean)
    for a, b in zip(outs[:3], ref[:3]):
        torch.testing.assert_close(a, b, atol=1e-10 * scale, rtol=1e-9)
    aligned, R, t, factors = outs
    torch.testing.assert_close(R.mT @ R, torch.eye(2, dtype=F64).expand_as(R), atol=1e-12, rtol=0)
    G = cotangents(outs, seed)
    G = (G[0] * (w != 0)[..., None],) + G[1:]  # unused masked outputs, as a masked loss
    kernel = BACKWARD(*G, S, w, mean, R, factors)
    twin = gpa_step_op.reference_backward_kernel(*G, S, w, mean, R, factors)
    for a, b in zip(kernel, twin):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, atol=1e-9 * max(1.0, 1.0 / scale), rtol=1e-8)
    assert (kernel[0][w == 0] == 0).all() and (kernel[1][w == 0] == 0).all()


def test_gradcheck_gradgradcheck_and_forward_ad():
    S, w, mean = inputs(seed=41, B=1, F=3, P=5, zeros=False)
    S, w = S.requires_grad_(), w.requires_grad_()

    def op(s, ws):
        return OP(s, ws, mean)[:3]

    def public(s, ws):
        return gpa_step_op.gpa_step(s, ws, mean)[:3]

    assert gradcheck(op, (S, w))
    assert gradgradcheck(op, (S, w))
    assert gradcheck(public, (S, w), check_forward_ad=True, check_backward_ad=False, check_undefined_grad=False,
                     check_batched_grad=False)
    # the forward-mode tangent is the reverse-mode Jacobian applied to the direction
    dS = torch.randn(S.shape, dtype=F64, generator=torch.Generator().manual_seed(5))
    _, tangent = torch.func.jvp(lambda s: public(s, w.detach())[0], (S.detach(),), (dS,))
    J = torch.autograd.functional.jacobian(lambda s: public(s, w.detach())[0], S.detach())
    torch.testing.assert_close(tangent, (J.reshape(tangent.numel(), -1) @ dS.reshape(-1)).reshape(tangent.shape),
                               atol=1e-10, rtol=1e-10)


def test_one_step_layer_gradcheck_gradgradcheck_with_weights():
    S, w, mean = inputs(seed=42, B=1, F=3, P=5)

    def f(x, wx):
        return gpa_one_step._fused_step(x, wx, mean)[:3]

    x, wx = S.clone().requires_grad_(), w.clone().requires_grad_()
    assert gradcheck(f, (x, wx))
    assert gradgradcheck(f, (x, wx))


def test_torch_func_transforms():
    S, w, _ = inputs(seed=43, B=3, F=4, P=6)

    def loss(s):
        return procrustes.gpa(s, backward="one_step").aligned.square().sum()

    x = S.clone().requires_grad_()
    (expected,) = torch.autograd.grad(loss(x), x)
    torch.testing.assert_close(torch.func.grad(loss)(S), expected, atol=1e-12, rtol=0)
    out, pull = torch.func.vjp(lambda s: procrustes.gpa(s).aligned, S)
    (g,) = pull(2 * out)
    torch.testing.assert_close(g, expected, atol=1e-12, rtol=0)
    per_item = torch.func.vmap(torch.func.grad(lambda s: loss(s[None])))(S)
    torch.testing.assert_close(per_item, expected, atol=1e-12, rtol=0)
    small = S[:1, :2, :4]
    J = torch.func.jacrev(lambda s: procrustes.gpa(s).rotations)(small)
    J_ref = torch.autograd.functional.jacobian(lambda s: procrustes.gpa(s).rotations, small)
    torch.testing.assert_close(J, J_ref, atol=1e-12, rtol=0)


def test_compile_fullgraph():
    torch._dynamo.reset()
    S, w, mean = inputs(seed=44)
    S, w, mean = S.float(), w.float(), mean.float()

    def step(s, ws):
        aligned, R, t, _ = gpa_step_op.gpa_step(s, ws, mean)
        return aligned.square().sum() + R.sum() + t.sum()

    compiled = torch.compile(step, fullgraph=True, backend="aot_eager")
    x, wx = S.clone().requires_grad_(), w.clone().requires_grad_()
    y, wy = S.clone().requires_grad_(), w.clone().requires_grad_()
    a, b = compiled(x, wx), step(y, wy)
    torch.testing.assert_close(a, b)
    for ga, gb in zip(torch.autograd.grad(a, (x, wx)), torch.autograd.grad(b, (y, wy))):
        torch.testing.assert_close(ga, gb)


def test_opcheck():
    S, w, mean = inputs(seed=45, zeros=True)
    torch.library.opcheck(OP, (S, w, mean))
    torch.library.opcheck(OP, (S.float().requires_grad_(), None, mean.float()))


def test_masked_points_may_hold_nan():
    """NaN at masked points (and at the reference where every frame masks the point) gives the
    outputs and gradients of finite garbage there, bitwise, and exactly zero gradient there,
    first and second order."""
    S, w, mean = inputs(seed=46, zeros=True)
    keep = w != 0
    never = ~keep.any(1)
    results = {}
    for name, fill in (("garbage", 7.5), ("nan", float("nan"))):
        Sp = torch.where(keep[..., None], S, torch.full_like(S, fill)).requires_grad_()
        wp = w.clone().requires_grad_()
        mp = torch.where(never[..., None], torch.full_like(mean, fill), mean)
        aligned, R, t, _ = gpa_step_op.gpa_step(Sp, wp, mp)
        G = cotangents((aligned, R, t), 7)
        loss = (torch.where(keep[..., None], aligned, 0.0) * G[0]).sum() + (R * G[1]).sum() + (t * G[2]).sum()
        gS, gw = torch.autograd.grad(loss, (Sp, wp), create_graph=True)
        ggS, ggw = torch.autograd.grad(gS.square().sum() + gw.square().sum(), (Sp, wp))
        results[name] = (aligned[keep], R, t, gS, gw, ggS, ggw)
    for a, b in zip(results["garbage"], results["nan"]):
        assert torch.isfinite(b).all()
        assert torch.equal(a, b)
    _, _, _, gS, gw, ggS, ggw = results["nan"]
    assert (gS[~keep] == 0).all() and (gw[~keep] == 0).all() and (ggS[~keep] == 0).all() and (ggw[~keep] == 0).all()


def test_nan_stays_in_its_frame_and_sequence():
    S, w, mean = inputs(seed=47, B=3)
    bad = S.clone()
    bad[1, 2, 3, 0] = float("nan")  # an unmasked point of frame (1, 2)
    clean, dirty = OP(S, w, mean), OP(bad, w, mean)
    frame = torch.zeros(3, 5, dtype=torch.bool)
    frame[1, 2] = True
    for a, b in zip(clean[:3], dirty[:3]):
        assert torch.isnan(b[frame]).all()
        assert torch.equal(a[~frame], b[~frame])
    G = cotangents(clean, 8)
    g_clean = BACKWARD(*G, S, w, mean, clean[1], clean[3])
    g_dirty = BACKWARD(*G, bad, w, mean, dirty[1], dirty[3])
    for a, b in zip(g_clean, g_dirty):
        assert torch.equal(a[~frame], b[~frame])
    # through the layer: a NaN sequence leaves the others' gradients finite and unchanged
    x, y = S.clone().requires_grad_(), bad.clone().requires_grad_()
    (gx,) = torch.autograd.grad(procrustes.gpa(x, w).aligned.nansum(), x)
    (gy,) = torch.autograd.grad(procrustes.gpa(y, w).aligned.nansum(), y)
    assert torch.isfinite(gy[[0, 2]]).all()
    torch.testing.assert_close(gx[[0, 2]], gy[[0, 2]], atol=0, rtol=0)


def test_an_all_masked_frame_is_the_identity_with_zero_gradients():
    S, w, mean = inputs(seed=48)
    w = w.clone()
    w[0, 3] = 0.0
    aligned, R, t, factors = OP(S, w, mean)
    assert torch.equal(R[0, 3], torch.eye(2, dtype=F64)) and torch.equal(t[0, 3], torch.zeros(2, dtype=F64))
    G = cotangents((aligned, R, t), 9)
    gS, gw = BACKWARD(torch.zeros_like(G[0]), *G[1:], S, w, mean, R, factors)
    assert (gS[0, 3] == 0).all() and (gw[0, 3] == 0).all()


@pytest.mark.skipif(not COMPILED, reason="the messages are the compiled kernels' (csrc/ops/checks.h)")
def test_errors_name_the_argument_and_the_expected_shape():
    S, w, mean = inputs(seed=49, B=2, F=3, P=6)

    def raises(message):
        return pytest.raises(ValueError, match=re.escape(message))

    with raises("gpa_step: mean must have shape (2, 6, 2); got (2, 6, 3)"):
        OP(S, w, torch.zeros(2, 6, 3, dtype=F64))
    with raises("gpa_step: S must have shape (B, F, P, D) with D = 2 or 3; got (2, 3, 6, 4)"):
        OP(torch.zeros(2, 3, 6, 4, dtype=F64), w, mean)
    with raises("gpa_step: weights must have shape (2, 3, 6); got (2, 3, 5)"):
        OP(S, w[..., :5], mean)
    aligned, R, t, factors = OP(S, w, mean)
    G = cotangents((aligned, R, t))
    with raises("gpa_step_backward: factors must have shape (2, 3, 4, 2); got (2, 3, 6, 3)"):
        BACKWARD(*G, S, w, mean, R, torch.zeros(2, 3, 6, 3, dtype=F64))
    with raises("gpa_step_backward: grad_R must have shape (2, 3, 2, 2); got (2, 3, 3, 3)"):
        BACKWARD(G[0], torch.zeros(2, 3, 3, 3, dtype=F64), G[2], S, w, mean, R, factors)
    with raises("gpa_step: weights must be non-negative"):
        OP(S, -w, mean)
