"""The 2-D polar op pair special_procrustes2d / special_procrustes2d_backward
(csrc/core/special_procrustes2d.h): the serving kernels against the op's reference kernels
(polar_nd's torch closed form) and against procrustes.polar_nd.special_procrustes_nd, forward and
backward, both branches, float32 and float64, extreme magnitudes, NaN/Inf isolation, M = 0 and
other degenerate M; hypothesis properties; gradcheck/gradgradcheck, forward mode and torch.func
through the public function; torch.compile; the argument contract. (The generic op tests,
tests/test_ops_generic.py, cover its samples too.)"""
import math
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import procrustes
from procrustes import _library
from procrustes.ops import special_procrustes2d as op_module
from procrustes.ops.special_procrustes2d import special_procrustes2d
from procrustes.polar_nd import special_procrustes_nd

OP = torch.ops.procrustes.special_procrustes2d.default
OP_BACKWARD = torch.ops.procrustes.special_procrustes2d_backward.default
REFERENCE = _library._FALLBACKS["special_procrustes2d"]
REFERENCE_BACKWARD = _library._FALLBACKS["special_procrustes2d_backward"]
COMPILED = _library.kernel_sources()[("special_procrustes2d", "CPU")] == "cpp"
cpp_only = pytest.mark.skipif(not COMPILED, reason="checks the compiled kernels")
F64 = torch.float64


def _rotations(theta):
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def _matrices(B=12, dtype=F64, seed=0):
    """M = rot(alpha) diag(sigma1, sigma2) rot(beta) with sigma1 > |sigma2| + 0.2, sigma2 < 0 for
    every third item (det M < 0: the best reflection), so both branches of allow_reflection are
    taken, well away from their tie."""
    g = torch.Generator().manual_seed(seed)
    angles = torch.rand(2, B, generator=g, dtype=F64) * 2 * math.pi
    sigma2 = torch.rand(B, generator=g, dtype=F64) + 0.1
    sigma1 = sigma2 + 0.2 + torch.rand(B, generator=g, dtype=F64)
    sigma2[::3] = -sigma2[::3]
    M = _rotations(angles[0]) @ torch.diag_embed(torch.stack((sigma1, sigma2), -1)) @ _rotations(angles[1])
    return M.to(dtype)


def _grads_public(M, G, reflect):
    x = M.clone().requires_grad_()
    R = procrustes.special_procrustes(x, allow_reflection=reflect)
    (g,) = torch.autograd.grad((R * G).sum(), x)
    return R, g


def _grads_nd(M, G, reflect):
    x = M.clone().requires_grad_()
    R = special_procrustes_nd(x, reflect)
    (g,) = torch.autograd.grad((R * G).sum(), x)
    return R, g


def _tol(dtype):
    return 1e-12 if dtype == F64 else 2e-6


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("reflect", [False, True])
def test_forward_and_backward_match_the_reference_kernels_and_polar_nd(dtype, reflect):
    M = _matrices(dtype=dtype)
    G = torch.randn(M.shape, dtype=F64, generator=torch.Generator().manual_seed(1)).to(dtype)
    R, factors = OP(M, reflect)
    R_ref, factors_ref = REFERENCE(M, reflect)
    assert R.dtype == dtype and factors.dtype == F64 and factors.shape == (12, op_module.FACTOR_SIZE)
    torch.testing.assert_close(R, R_ref, rtol=0, atol=_tol(dtype))
    torch.testing.assert_close(factors, factors_ref, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(OP_BACKWARD(G, M, factors, reflect), REFERENCE_BACKWARD(G, M, factors, reflect),
                               rtol=1e-12 if dtype == F64 else 1e-6, atol=_tol(dtype))
    # The public function (the op) against the torch path it replaces, value and damped gradient.
    R_pub, g_pub = _grads_public(M, G, reflect)
    R_nd, g_nd = _grads_nd(M, G, reflect)
    torch.testing.assert_close(R_pub, R_nd, rtol=0, atol=_tol(dtype))
    torch.testing.assert_close(g_pub, g_nd, rtol=1e-10 if dtype == F64 else 1e-5, atol=_tol(dtype))
    det = torch.linalg.det(R.double())
    if reflect:
        assert (det[::3] < 0).all() and (det[1::3] > 0).all()
    else:
        assert (det > 0).all()


@settings(max_examples=60, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(1e-3, 1e3), st.floats(0, 1e3), st.booleans(), st.booleans(),
       st.integers(-300, 300))
def test_property_compiled_matches_the_torch_closed_form(theta, s1, s2, flip, reflect, exponent):
    """M = 10^e rot(theta) diag(sigma1, +-sigma2), sigma1 > sigma2: the op's R is the torch closed
    form's (and rot(theta) without reflections), its gradient is polar_nd's, at any magnitude."""
    c, s = math.cos(theta), math.sin(theta)
    Rt = torch.tensor([[c, -s], [s, c]], dtype=F64)
    sigma1, sigma2 = s1 + s2 + 1e-3, (-s2 if flip else s2)
    M = (10.0 ** exponent) * (Rt @ torch.diag(torch.tensor([sigma1, sigma2], dtype=F64)))[None]
    G = torch.tensor([[[0.3, -1.1], [0.7, 0.2]]], dtype=F64)
    R, g = _grads_public(M, G, reflect)
    R_ref = REFERENCE(M, reflect)[0]
    kappa = (sigma1 + s2) / (sigma1 + sigma2)
    torch.testing.assert_close(R, R_ref, rtol=0, atol=1e-15 * (1 + kappa) * 8)
    if not reflect:
        torch.testing.assert_close(R[0], Rt, rtol=0, atol=1e-15 * (1 + kappa) * 8)
    _, g_nd = _grads_nd(M / 10.0 ** exponent, G, reflect)  # polar_nd's autograd at unit scale
    torch.testing.assert_close(g * 10.0 ** exponent, g_nd, rtol=1e-9, atol=1e-9 * float(g_nd.abs().max()))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_subnormal=False), min_size=4, max_size=4), st.booleans())
def test_property_orthogonal_and_optimal(entries, reflect):
    """Any finite M: R orthonormal, det +1 unless reflections are allowed, and tr(R^T M) at least
    that of the other branch's solution and of the identity; the factors' trace is that objective."""
    M = torch.tensor(entries, dtype=F64).reshape(1, 2, 2)
    R, factors = OP(M, reflect)
    torch.testing.assert_close(R[0] @ R[0].mT, torch.eye(2, dtype=F64), rtol=0, atol=1e-15)
    objective = (R * M).sum()
    scale = float(M.abs().max()) + 1e-300
    if not reflect:
        assert torch.linalg.det(R[0]) > 0
    for other in (torch.eye(2, dtype=F64), OP(M, not reflect)[0][0]):
        if reflect or torch.linalg.det(other) > 0:
            assert objective >= (other * M[0]).sum() - 1e-14 * scale
    torch.testing.assert_close(factors[0, op_module.FACTORS["trace"]], objective, rtol=1e-14, atol=1e-14 * scale)


@pytest.mark.parametrize("dtype, k", [(F64, 1e300), (F64, 1e-300), (torch.float32, 1e30),
                                      (torch.float32, 1e-30)])
def test_extreme_magnitudes(dtype, k):
    """R(kM) = R(M) and dL/d(kM) = dL/dM / k: the exact power-of-two scaling."""
    M = _matrices(B=6, seed=2)
    G = torch.randn(M.shape, dtype=F64, generator=torch.Generator().manual_seed(3))
    R1, g1 = _grads_public(M.to(dtype), G.to(dtype), True)
    Rk, gk = _grads_public((M * k).to(dtype), G.to(dtype), True)
    assert torch.isfinite(Rk).all() and torch.isfinite(gk).all()
    tol = 1e-12 if dtype == F64 else 2e-6
    torch.testing.assert_close(Rk, R1, rtol=0, atol=tol)
    torch.testing.assert_close(gk.double() * k, g1.double(), rtol=tol, atol=tol * float(g1.abs().max()))


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_item_is_nan_alone(dtype, bad):
    M = _matrices(B=5, dtype=dtype, seed=4)
    G = torch.randn(M.shape, dtype=F64, generator=torch.Generator().manual_seed(5)).to(dtype)
    Mb = M.clone()
    Mb[2, 1, 0] = bad
    for reflect in (False, True):
        R, g = _grads_public(Mb, G, reflect)
        R_ok, g_ok = _grads_public(M, G, reflect)
        keep = [0, 1, 3, 4]
        assert torch.isnan(R[2]).all() and torch.isnan(g[2]).all()
        assert torch.equal(R[keep], R_ok[keep]) and torch.equal(g[keep], g_ok[keep])
        R_ref, factors_ref = REFERENCE(Mb, reflect)
        _, factors = OP(Mb, reflect)
        assert torch.isnan(R_ref[2]).all() and torch.isnan(factors[2]).all() and torch.isnan(factors_ref[2]).all()
        assert torch.isnan(REFERENCE_BACKWARD(G, Mb, factors, reflect)[2]).all()


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("reflect", [False, True])
def test_degenerate_matrices_give_finite_gradients(dtype, reflect):
    """M = 0 gives I and a zero gradient; a pure reflection (r = 0, R undetermined without
    reflections), rank 1 (rotation and reflection tie) and I stay finite; all match polar_nd."""
    cases = torch.stack((torch.zeros(2, 2), torch.tensor([[1.0, 0.0], [0.0, -1.0]]),
                         torch.tensor([[1.0, 2.0], [2.0, 4.0]]), torch.eye(2))).to(dtype)
    G = torch.randn(cases.shape, dtype=F64, generator=torch.Generator().manual_seed(6)).to(dtype)
    R, g = _grads_public(cases, G, reflect)
    assert torch.isfinite(R).all() and torch.isfinite(g).all()
    assert torch.equal(R[0], torch.eye(2, dtype=dtype)) and torch.equal(g[0], torch.zeros(2, 2, dtype=dtype))
    torch.testing.assert_close(R.double() @ R.double().mT, torch.eye(2, dtype=F64).expand(4, 2, 2), rtol=0,
                               atol=1e-7)
    R_nd, g_nd = _grads_nd(cases, G, reflect)
    torch.testing.assert_close(g, g_nd, rtol=1e-9 if dtype == F64 else 1e-5, atol=1e-9 if dtype == F64 else 1e-5)
    if not reflect:  # the tie of rank 1 may break either way under reflections
        torch.testing.assert_close(R, R_nd, rtol=0, atol=_tol(dtype))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, F64])
def test_dtypes_in_and_out(dtype):
    M = _matrices(B=7, seed=7)
    R = procrustes.special_procrustes(M.to(dtype))
    assert R.dtype == dtype
    tol = {torch.float16: 1e-3, torch.bfloat16: 1e-2, torch.float32: 1e-6, F64: 1e-15}[dtype]
    torch.testing.assert_close(R.double(), procrustes.special_procrustes(M.to(dtype).double()), rtol=0, atol=tol)


def test_batch_dims_and_empty_batches():
    M = _matrices(B=12, seed=8)
    R = procrustes.special_procrustes(M.reshape(3, 4, 2, 2))
    assert R.shape == (3, 4, 2, 2)
    torch.testing.assert_close(R.reshape(12, 2, 2), procrustes.special_procrustes(M), rtol=0, atol=0)
    assert procrustes.special_procrustes(M[0]).shape == (2, 2)
    R0, f0 = OP(M[:0], False)
    assert R0.shape == (0, 2, 2) and f0.shape == (0, op_module.FACTOR_SIZE)
    assert OP_BACKWARD(M[:0], M[:0], f0, False).shape == (0, 2, 2)


@pytest.mark.parametrize("reflect", [False, True])
def test_gradcheck_gradgradcheck_and_forward_mode(reflect):
    M = _matrices(B=4, seed=9).requires_grad_()
    f = lambda m: procrustes.special_procrustes(m, allow_reflection=reflect)  # noqa: E731
    assert torch.autograd.gradcheck(f, (M,))
    assert torch.autograd.gradgradcheck(f, (M,))
    assert torch.autograd.gradcheck(f, (M,), check_forward_ad=True, check_backward_ad=False,
                                    check_undefined_grad=False, check_batched_grad=False)
    # The raw op's registered autograd too.
    assert torch.autograd.gradcheck(lambda m: OP(m, reflect)[0], (M,))
    assert torch.autograd.gradgradcheck(lambda m: OP(m, reflect)[0], (M,))


def test_torch_func_transforms_match_polar_nd():
    M = _matrices(B=1, seed=10)[0]
    for reflect in (False, True):
        ours = lambda m: special_procrustes2d(m[None], reflect)[0][0]  # noqa: E731
        theirs = lambda m: special_procrustes_nd(m, reflect)  # noqa: E731
        torch.testing.assert_close(torch.func.jacrev(ours)(M), torch.func.jacrev(theirs)(M), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(torch.func.jacfwd(ours)(M), torch.func.jacfwd(theirs)(M), rtol=1e-10, atol=1e-12)
        H = torch.func.hessian(lambda m: (ours(m) * M).sum())(M)
        H_nd = torch.func.hessian(lambda m: (theirs(m) * M).sum())(M)
        torch.testing.assert_close(H, H_nd, rtol=1e-8, atol=1e-10)
        batch = _matrices(B=5, seed=11)
        torch.testing.assert_close(torch.func.vmap(ours)(batch), special_procrustes2d(batch, reflect)[0])
    with pytest.raises(NotImplementedError, match="forward-mode over forward-mode"):
        torch.func.jacfwd(torch.func.jacfwd(lambda m: procrustes.special_procrustes(m)[0, 0]))(M)


@pytest.mark.parametrize("reflect", [False, True])
def test_opcheck(reflect):
    M = _matrices(B=5, seed=12)
    torch.library.opcheck(OP, (M, reflect))
    torch.library.opcheck(OP, (M.clone().requires_grad_(), reflect))
    _, factors = OP(M, reflect)
    G = torch.randn(M.shape, dtype=F64, generator=torch.Generator().manual_seed(13))
    torch.library.opcheck(OP_BACKWARD, (G, M, factors, reflect))


def test_torch_compile_fullgraph_forward_and_backward():
    torch._dynamo.reset()
    M = _matrices(B=6, dtype=torch.float32, seed=14)

    def loss_fn(M):
        R = procrustes.special_procrustes(M, allow_reflection=True)
        return R.square().sum() + (R * M).sum()

    x = M.clone().requires_grad_()
    expected = torch.autograd.grad(loss_fn(x), x)[0]
    got = torch.autograd.grad(torch.compile(loss_fn, fullgraph=True, backend="aot_eager")(x), x)[0]
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)


BAD_CALLS = {
    "special_procrustes2d: M must have shape (B, 2, 2); got (4, 3, 3)":
        lambda M: OP(torch.zeros(4, 3, 3, dtype=F64), False),
    "special_procrustes2d: M must have shape (B, 2, 2); got (2, 2)":
        lambda M: OP(M[0], False),
    "special_procrustes2d: M must be float32 or float64":
        lambda M: OP(M.int(), False),
    "special_procrustes2d_backward: grad_R must have shape (4, 2, 2); got (3, 2, 2)":
        lambda M: OP_BACKWARD(M[:3], M, OP(M, False)[1], False),
    "special_procrustes2d_backward: factors must have shape (4, 8); got (4, 7)":
        lambda M: OP_BACKWARD(M, M, M.new_zeros(4, 7), False),
    "special_procrustes2d_backward: factors must be float32 or float64":
        lambda M: OP_BACKWARD(M, M, OP(M, False)[1].int(), False),
}


@cpp_only
@pytest.mark.parametrize("message", list(BAD_CALLS))
def test_direct_op_calls_get_the_contract_error(message):
    M = _matrices(B=4, seed=15)
    with pytest.raises(ValueError, match=re.escape(message)):
        BAD_CALLS[message](M)


def test_reference_kernel_refuses_wrong_shapes_like_the_compiled_one():
    with pytest.raises(ValueError, match=re.escape("special_procrustes2d: M must have shape (B, 2, 2); got (4, 3, 3)")):
        REFERENCE(torch.zeros(4, 3, 3, dtype=F64), False)


def test_public_2d_route_runs_the_op(monkeypatch):
    assert _library.serves_compiled("special_procrustes2d", torch.device("cpu")) == COMPILED
    calls = []
    forward_op = op_module.SPEC.forward_op

    def counting(*args):
        calls.append(args[0].shape)
        return forward_op(*args)

    monkeypatch.setattr(op_module.SPEC, "forward_op", counting)
    R = procrustes.special_procrustes(_matrices(B=6, seed=16).reshape(2, 3, 2, 2))
    assert calls == [(6, 2, 2)] and R.shape == (2, 3, 2, 2)


def test_module_is_part_of_the_generic_op_tests():
    from procrustes.ops import OP_MODULES

    assert op_module in OP_MODULES
    assert {name for name, _ in op_module.samples()} == {"special_procrustes2d", "special_procrustes2d_backward"}
