"""The 2-D Kabsch op pair kabsch2d / kabsch2d_backward (csrc/core/kabsch2d.h): the serving
kernels against the op's reference kernels and against the torch path
procrustes.kabsch_nd.kabsch_nd (D = 2), forward and backward, with weights, masks holding NaN,
scale, reflections, float32 and float64, P = 2 ... 100, extreme magnitudes, NaN isolation,
all-zero weights; gradcheck/gradgradcheck and torch.func through the public differentiable
function; opcheck; the argument contract. (The generic op tests, tests/test_ops_generic.py, cover
its samples too.)"""
import math
import re

import pytest
import torch

from procrustes import _library
from procrustes.kabsch_nd import kabsch_nd
from procrustes.ops import kabsch2d as op_module
from procrustes.ops.kabsch2d import kabsch2d

OP = torch.ops.procrustes.kabsch2d.default
OP_BACKWARD = torch.ops.procrustes.kabsch2d_backward.default
REFERENCE = _library._FALLBACKS["kabsch2d"]
REFERENCE_BACKWARD = _library._FALLBACKS["kabsch2d_backward"]
COMPILED = _library.kernel_sources()[("kabsch2d", "CPU")] == "cpp"
cpp_only = pytest.mark.skipif(not COMPILED, reason="checks the compiled kernels")


def _rotations(theta):
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def _data(B=5, P=17, dtype=torch.float64, weights="positive", seed=0):
    """Y = 1.4 R X + t + noise; every third item reflected, so both branches of allow_reflection
    are taken. weights: None, "positive" or "masked" (about a quarter zero, NaN at those points)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(B, P, 2, generator=g, dtype=torch.float64)
    Q = _rotations(torch.rand(B, generator=g, dtype=torch.float64) * 2 * math.pi)
    Q[::3] = Q[::3] @ torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)
    Y = 1.4 * X @ Q.mT + torch.randn(B, 1, 2, generator=g, dtype=torch.float64)
    Y = Y + 0.1 * torch.randn(B, P, 2, generator=g, dtype=torch.float64)
    w = None
    if weights is not None:
        w = torch.rand(B, P, generator=g, dtype=torch.float64) + 0.2
        if weights == "masked":
            zero = torch.rand(B, P, generator=g) < 0.25
            zero[:, :2] = False  # at least 2 live points per item
            w = torch.where(zero, torch.zeros_like(w), w)
            X = torch.where(zero[..., None], torch.full_like(X, float("nan")), X)
            Y[..., 0] = torch.where(zero, torch.full_like(Y[..., 0], float("inf")), Y[..., 0])
    cast = (lambda t: None if t is None else t.to(dtype))
    return cast(X), cast(Y), cast(w)


def _cotangents(B, dtype, seed=1):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(shape, generator=g, dtype=torch.float64).to(dtype) for shape in ((B, 2, 2), (B, 2), (B,)))


def _public_grads(X, Y, w, scale, reflect, cot):
    leaves = [X.clone().requires_grad_(), Y.clone().requires_grad_()]
    wl = None if w is None else w.clone().requires_grad_()
    R, t, s, _ = kabsch2d(leaves[0], leaves[1], wl, scale, reflect)
    loss = (cot[0] * R).sum() + (cot[1] * t).sum() + (cot[2] * s).sum()
    inputs = leaves + ([wl] if wl is not None else [])
    return (R, t, s), torch.autograd.grad(loss, inputs)


def _nd_grads(X, Y, w, scale, reflect, cot):
    leaves = [X.clone().requires_grad_(), Y.clone().requires_grad_()]
    wl = None if w is None else w.clone().requires_grad_()
    R, t, s = kabsch_nd(leaves[0], leaves[1], wl, scale, reflect)
    loss = (cot[0] * R).sum() + (cot[1] * t).sum() + (cot[2] * s).sum()
    inputs = leaves + ([wl] if wl is not None else [])
    return (R, t, s), torch.autograd.grad(loss, inputs)


def _close(a, b, dtype, scale_of=None, msg=""):
    """|a - b| <= tol * max|b| (+ elementwise rtol): gradients can be large where others are 0."""
    a, b = a.detach(), b.detach()
    tol = 1e-10 if dtype == torch.float64 else 2e-5
    if b.numel() == 0:
        assert a.shape == b.shape, msg
        return
    ref = max(float(b[torch.isfinite(b)].abs().max()), 1.0) if scale_of is None else scale_of  # O(1) data
    torch.testing.assert_close(a, b, atol=float(tol * ref), rtol=tol, equal_nan=True, msg=msg)


CASES = [
    pytest.param(dtype, P, weights, scale, reflect,
                 id=f"{str(dtype)[6:]}-P{P}-{weights}-{'scale' if scale else 'noscale'}-{'refl' if reflect else 'rot'}")
    for dtype in (torch.float64, torch.float32)
    for P in (2, 3, 17, 100)
    for weights in (None, "positive", "masked")
    for scale in (False, True)
    for reflect in (False, True)
    # P = 2: M has rank 1, where the best rotation and the best reflection tie (r = rho).
    if not (P == 2 and (weights == "masked" or reflect))
]


@pytest.mark.parametrize("dtype, P, weights, scale, reflect", CASES)
def test_forward_and_backward_match_kabsch_nd_and_the_reference_kernels(dtype, P, weights, scale, reflect):
    X, Y, w = _data(B=6, P=P, dtype=dtype, weights=weights, seed=P)
    cot = _cotangents(6, dtype)
    served = OP(X, Y, w, scale, reflect)
    ref = REFERENCE(X, Y, w, scale, reflect)
    for k, name in enumerate(("R", "t", "s", "state")):
        assert served[k].dtype == (torch.float64 if k == 3 else dtype)
        _close(served[k], ref[k], dtype, msg=f"{name} vs the reference kernel")
    assert torch.isfinite(served[0]).all()
    outs, grads = _public_grads(X, Y, w, scale, reflect, cot)
    nd_outs, nd_grads = _nd_grads(X, Y, w, scale, reflect, cot)
    for a, b, name in zip(outs, nd_outs, ("R", "t", "s")):
        _close(a, b, dtype, msg=f"{name} vs kabsch_nd")
    for a, b, name in zip(grads, nd_grads, ("X", "Y", "weights")):
        assert torch.isfinite(a).all(), name
        _close(a, b, dtype, msg=f"grad {name} vs kabsch_nd")
    ref_grads = REFERENCE_BACKWARD(*cot, X, Y, w, served[3], scale, reflect)
    served_grads = OP_BACKWARD(*cot, X, Y, w, served[3], scale, reflect)
    for a, b in zip(served_grads, ref_grads):
        _close(a, b, dtype, msg="backward vs the reference kernel")
    if w is not None:  # masks: exactly 0, though NaN and Inf sit there
        zero = w == 0
        assert (grads[0][zero] == 0).all() and (grads[1][zero] == 0).all() and (grads[2][zero] == 0).all()


def test_reflection_branch_is_taken_and_is_a_reflection():
    X, Y, w = _data(B=6, P=17)
    R = OP(X, Y, w, False, True)[0]
    det = torch.linalg.det(R)
    assert (det[::3] < 0).all() and (det[1::3] > 0).all()
    torch.testing.assert_close(R @ R.mT, torch.eye(2, dtype=R.dtype).expand_as(R), atol=1e-15, rtol=0)
    assert (torch.linalg.det(OP(X, Y, w, False, False)[0]) > 0).all()


@pytest.mark.parametrize("dtype, k", [(torch.float64, 1e150), (torch.float64, 1e-150),
                                      (torch.float32, 1e30), (torch.float32, 1e-30)])
@pytest.mark.parametrize("scale", [False, True])
def test_extreme_magnitudes(dtype, k, scale):
    """R(kX, kY) = R(X, Y), t scales by k, s is invariant; with the loss gR.R + gt.t / k + gs.s
    the point gradients scale by 1 / k and the weights' are invariant."""
    X, Y, w = _data(B=6, P=17, dtype=torch.float64, weights="masked", seed=3)
    cot = _cotangents(6, torch.float64)
    (R1, t1, s1), g1 = _public_grads(X.to(dtype), Y.to(dtype), w.to(dtype), scale, True,
                                     tuple(c.to(dtype) for c in cot))
    Xk, Yk = (X * k).to(dtype), (Y * k).to(dtype)
    cot_k = (cot[0].to(dtype), (cot[1] / k).to(dtype), cot[2].to(dtype))
    (Rk, tk, sk), gk = _public_grads(Xk, Yk, w.to(dtype), scale, True, cot_k)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for a, b in ((Rk, R1), (tk / k, t1), (sk, s1), (gk[0] * k, g1[0]), (gk[1] * k, g1[1]), (gk[2], g1[2])):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a.detach().to(torch.float64), b.detach().to(torch.float64), rtol=tol,
                                   atol=tol * float(b.detach().abs().max()))
    if dtype == torch.float64 and not scale:  # the torch path, where its autograd stays in range
        nd_outs, nd_grads = _nd_grads(Xk, Yk, w, scale, True, cot_k)
        for a, b in zip((Rk, tk, sk) + tuple(gk), nd_outs + nd_grads):
            torch.testing.assert_close(a.detach(), b.detach(), rtol=1e-9, atol=1e-9 * float(b.detach().abs().max()))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("weighted", [False, True])
def test_a_non_finite_item_is_nan_alone(dtype, weighted):
    X, Y, w = _data(B=5, P=9, dtype=dtype, weights="positive" if weighted else None, seed=4)
    cot = _cotangents(5, dtype)
    bad_X = X.clone()
    bad_X[2, 4, 1] = float("nan")
    bad_Y = Y.clone()
    bad_Y[3, 0, 0] = float("inf")
    outs, grads = _public_grads(bad_X, bad_Y, w, True, True, cot)
    ref_outs, ref_grads = _public_grads(X, Y, w, True, True, cot)
    for a, b in zip(outs, ref_outs):
        assert torch.isnan(a[2:4]).all()
        assert torch.equal(a[[0, 1, 4]], b[[0, 1, 4]])
    for a, b in zip(grads, ref_grads):
        assert torch.equal(a[[0, 1, 4]], b[[0, 1, 4]])
        assert torch.isnan(a[2:4]).all()
    if weighted:  # a NaN weight poisons its item too
        bad_w = w.clone()
        bad_w[1, 3] = float("nan")
        R = OP(X, Y, bad_w, False, False)[0]
        assert torch.isnan(R[1]).all() and torch.isfinite(R[[0, 2, 3, 4]]).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_all_zero_weights_give_identity_and_zero_gradients(dtype):
    X, Y, w = _data(B=4, P=6, dtype=dtype, seed=5)
    w[1] = 0
    X[1, 2] = float("nan")
    Y[1, 3] = float("-inf")
    cot = _cotangents(4, dtype)
    (R, t, s), grads = _public_grads(X, Y, w, True, True, cot)
    assert torch.equal(R[1], torch.eye(2, dtype=dtype)) and torch.equal(t[1], torch.zeros(2, dtype=dtype))
    assert s[1].item() == 1.0
    for gr in grads:
        assert torch.equal(gr[1], torch.zeros_like(gr[1]))
    ref = REFERENCE(X, Y, w, True, True)
    for a, b in zip(OP(X, Y, w, True, True), ref):
        _close(a, b, dtype)


def test_collapsed_sets_give_finite_zero_rotation_gradients():
    """M = 0 (X a single repeated point): R = I, s = 1, no NaN in any gradient."""
    X = torch.ones(2, 5, 2, dtype=torch.float64)
    Y = torch.randn(2, 5, 2, dtype=torch.float64)
    (R, t, s), grads = _public_grads(X, Y, None, True, True, _cotangents(2, torch.float64))
    assert torch.equal(R, torch.eye(2, dtype=R.dtype).expand_as(R)) and torch.equal(s, torch.ones_like(s))
    assert all(torch.isfinite(gr).all() for gr in grads)


@pytest.mark.parametrize("weights", [None, "positive", "masked"])
@pytest.mark.parametrize("scale, reflect", [(False, False), (True, False), (True, True)])
def test_gradcheck_and_gradgradcheck_of_the_public_function(weights, scale, reflect):
    X, Y, w = _data(B=3, P=5, weights=weights, seed=6)
    if w is not None:
        keep = w != 0
        X, Y = torch.where(keep[..., None], X, 0.0), torch.where(keep[..., None], Y, 0.0)  # finite-difference safe
    inputs = (X, Y) + (() if w is None else (w,))
    positive = None if w is None else w > 0

    def fn(X, Y, *ws):
        wt = None if not ws else torch.where(positive, ws[0], 0.0)  # keep the masks masks
        return kabsch2d(X, Y, wt, scale, reflect)[:3]

    leaves = tuple(a.clone().requires_grad_() for a in inputs)
    assert torch.autograd.gradcheck(fn, leaves)
    assert torch.autograd.gradgradcheck(fn, leaves)


def test_torch_func_transforms_match_kabsch_nd():
    X, Y, w = _data(B=3, P=7, seed=7)

    def ours(X, Y, w):
        R, t, s, _ = kabsch2d(X, Y, w, True, True)
        return R.sum() + t.square().sum() + s.sum()

    def theirs(X, Y, w):
        R, t, s = kabsch_nd(X, Y, w, True, True)
        return R.sum() + t.square().sum() + s.sum()

    for a, b in zip(torch.func.grad(ours, argnums=(0, 1, 2))(X, Y, w), torch.func.grad(theirs, argnums=(0, 1, 2))(X, Y, w)):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    tangents = tuple(torch.randn_like(a) for a in (X, Y, w))
    _, jvp_ours = torch.func.jvp(ours, (X, Y, w), tangents)
    _, jvp_theirs = torch.func.jvp(theirs, (X, Y, w), tangents)
    torch.testing.assert_close(jvp_ours, jvp_theirs, atol=1e-10, rtol=1e-10)
    H = torch.func.hessian(lambda X: ours(X, Y[:1], w[:1]))(X[:1])
    H_nd = torch.func.hessian(lambda X: theirs(X, Y[:1], w[:1]))(X[:1])
    torch.testing.assert_close(H, H_nd, atol=1e-9, rtol=1e-9)
    per_item = torch.func.vmap(lambda X, Y, w: kabsch2d(X[None], Y[None], w[None], True, True)[0][0])(X, Y, w)
    torch.testing.assert_close(per_item, kabsch2d(X, Y, w, True, True)[0])


@pytest.mark.parametrize("P, weights, scale, reflect", [(2, None, True, True), (9, "masked", True, False),
                                                          (9, "masked", False, True), (4, "positive", True, True)])
def test_opcheck(P, weights, scale, reflect):
    X, Y, w = _data(B=3, P=P, weights=weights, seed=8)
    torch.library.opcheck(OP, (X, Y, w, scale, reflect))
    R, t, s, state = OP(X, Y, w, scale, reflect)
    torch.library.opcheck(OP_BACKWARD, (*_cotangents(3, X.dtype), X, Y, w, state, scale, reflect))
    if weights != "masked":  # finite inputs, for the autograd checks
        leaves = (X.requires_grad_(), Y.requires_grad_(), None if w is None else w.requires_grad_())
        torch.library.opcheck(OP, (*leaves, scale, reflect))


def test_raw_op_gradients_and_double_backward():
    X, Y, w = _data(B=2, P=5, seed=9)
    leaves = tuple(a.clone().requires_grad_() for a in (X, Y, w))
    assert torch.autograd.gradcheck(lambda *a: OP(*a, True, True)[:3], leaves)
    assert torch.autograd.gradgradcheck(lambda *a: OP(*a, True, True)[:3], leaves)


BAD_CALLS = {
    "kabsch2d: X must have shape (B, P, 2); got (4, 6, 3)":
        lambda X, Y, w: OP(torch.cat((X, X[..., :1]), -1), Y, None, False, False),
    "kabsch2d: X needs at least 2 points (shape (B, P, 2) with P >= 2); got (4, 1, 2)":
        lambda X, Y, w: OP(X[:, :1], Y[:, :1], None, False, False),
    "kabsch2d: Y must have shape (4, 6, 2); got (4, 5, 2)":
        lambda X, Y, w: OP(X, Y[:, :5], None, False, False),
    "kabsch2d: weights must have shape (4, 6); got (4, 5)":
        lambda X, Y, w: OP(X, Y, w[:, :5], False, False),
    "kabsch2d: weights must have the dtype of X (float64); got float32":
        lambda X, Y, w: OP(X, Y, w.float(), False, False),
    "kabsch2d: weights must be non-negative; got a negative weight":
        lambda X, Y, w: OP(X, Y, -w, False, False),
    "kabsch2d_backward: factors must have shape (4, 12); got (4, 7)":
        lambda X, Y, w: OP_BACKWARD(X[:, :2], X[:, 0], X[:, 0, 0], X, Y, None, X.new_zeros(4, 7), False, False),
    "kabsch2d_backward: grad_R must have shape (4, 2, 2); got (4, 2)":
        lambda X, Y, w: OP_BACKWARD(X[:, 0], X[:, 0], X[:, 0, 0], X, Y, None, X.new_zeros(4, 12), False, False),
}


@cpp_only
@pytest.mark.parametrize("message", list(BAD_CALLS))
def test_direct_op_calls_get_the_contract_error(message):
    X, Y, w = _data(B=4, P=6, seed=10)
    with pytest.raises(ValueError, match=re.escape(message)):
        BAD_CALLS[message](X, Y, w)


def test_reference_kernel_refuses_negative_weights_like_the_compiled_one():
    X, Y, w = _data(B=2, P=4, seed=11)
    with pytest.raises(ValueError, match="kabsch2d: weights must be non-negative; got a negative weight"):
        REFERENCE(X, Y, -w, False, False)


def test_module_is_part_of_the_generic_op_tests():
    from procrustes.ops import OP_MODULES

    assert op_module in OP_MODULES
    assert {name for name, _ in op_module.samples()} == {"kabsch2d", "kabsch2d_backward"}


def test_torch_compile_fullgraph_forward_and_backward():
    torch._dynamo.reset()
    X, Y, w = _data(B=4, P=9, dtype=torch.float32, seed=12)

    def loss_fn(X, Y, w):
        R, t, s, _ = kabsch2d(X, Y, w, True, True)
        return R.square().sum() + R.sum() + t.sum() + s.sum()

    leaves = tuple(a.clone().requires_grad_() for a in (X, Y, w))
    expected = torch.autograd.grad(loss_fn(*leaves), leaves)
    got = torch.autograd.grad(torch.compile(loss_fn, fullgraph=True, backend="aot_eager")(*leaves), leaves)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
