"""Every autodiff mode and torch.func transform through the public functions.

Each case is checked against an independent answer: central finite differences for JVPs,
reverse mode for grad and jacrev, rev-over-rev for the Hessian, a Python loop for vmap. The
coverage is the table in docs/api.md ("Autodiff and torch.func"), and what is not supported
must raise, never return a silent zero.
"""
from __future__ import annotations

import warnings

import pytest
import torch
import torch.autograd.forward_ad as fwAD
from hypothesis import given, settings
from hypothesis import strategies as st

import procrustes
from procrustes.testing import random_rotations

DT = torch.float64


def _points(seed, B=2, P=6):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(B, P, 3, generator=g, dtype=DT)
    Y = X @ random_rotations(B, generator=g).mT + 0.1 * torch.randn(B, P, 3, generator=g, dtype=DT)
    w = torch.rand(B, P, generator=g, dtype=DT) + 0.5
    return X, Y, w


def _kabsch_outputs(X, Y, w=None, scale=True):
    r = procrustes.kabsch(X, Y, w, scale=scale)
    return r.rotation, r.translation, r.scale


def _polar(M):
    return procrustes.special_procrustes(M)


def _central_difference(f, primals, tangents, h=1e-6):
    plus = f(*(p + h * t for p, t in zip(primals, tangents)))
    minus = f(*(p - h * t for p, t in zip(primals, tangents)))
    if isinstance(plus, torch.Tensor):
        return (plus - minus) / (2 * h)
    return tuple((a - b) / (2 * h) for a, b in zip(plus, minus))


def _close(a, b, **kw):
    a, b = ((a,) if isinstance(a, torch.Tensor) else a), ((b,) if isinstance(b, torch.Tensor) else b)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, **kw)


CASES = {
    "special_procrustes": (_polar, lambda s: (torch.randn(4, 3, 3, generator=torch.Generator().manual_seed(s), dtype=DT),)),
    "kabsch_weighted_scaled": (_kabsch_outputs, lambda s: _points(s)),
    "kabsch_plain": (lambda X, Y: _kabsch_outputs(X, Y, None, False), lambda s: _points(s)[:2]),
    "align_points": (lambda X, Y, w: procrustes.align_points(X, Y, w, scale=True), lambda s: _points(s)),
}


@pytest.mark.parametrize("case", list(CASES))
@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_jvp_matches_finite_differences(case, seed):
    f, make = CASES[case]
    primals = make(seed)
    g = torch.Generator().manual_seed(seed + 1)
    tangents = tuple(torch.randn(p.shape, generator=g, dtype=DT) for p in primals)
    _, jvp = torch.func.jvp(f, primals, tangents)
    _close(jvp, _central_difference(f, primals, tangents), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("case", list(CASES))
def test_dual_tensors_match_torch_func_jvp(case):
    f, make = CASES[case]
    primals = make(3)
    tangents = tuple(torch.randn_like(p) for p in primals)
    _, expected = torch.func.jvp(f, primals, tangents)
    with fwAD.dual_level():
        out = f(*(fwAD.make_dual(p, t) for p, t in zip(primals, tangents)))
        out = (out,) if isinstance(out, torch.Tensor) else out
        got = tuple(fwAD.unpack_dual(o).tangent for o in out)
    assert all(t is not None for t in got)
    _close(got, expected, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("case", list(CASES))
def test_jacfwd_equals_jacrev(case):
    f, make = CASES[case]
    primals = make(5)
    argnums = tuple(range(len(primals)))
    fwd = torch.func.jacfwd(f, argnums=argnums)(*primals)
    rev = torch.func.jacrev(f, argnums=argnums)(*primals)
    for a, b in zip(torch.utils._pytree.tree_leaves(fwd), torch.utils._pytree.tree_leaves(rev)):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-8)


def _scalar(f):
    def loss(*args):
        out = f(*args)
        out = (out,) if isinstance(out, torch.Tensor) else out
        return sum((o * torch.linspace(0.5, 1.5, o.numel(), dtype=o.dtype).reshape(o.shape)).sum() ** 2 for o in out)
    return loss


@pytest.mark.parametrize("case", list(CASES))
def test_grad_matches_autograd(case):
    f, make = CASES[case]
    primals = make(7)
    loss = _scalar(f)
    got = torch.func.grad(loss, argnums=tuple(range(len(primals))))(*primals)
    leaves = [p.clone().requires_grad_() for p in primals]
    expected = torch.autograd.grad(loss(*leaves), leaves)
    _close(got, expected, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("case", list(CASES))
def test_hessian_is_symmetric_and_matches_reverse_over_reverse(case):
    f, make = CASES[case]
    (x, *rest) = make(9)
    x = x[:1]
    rest = [r[:1] for r in rest]
    loss = _scalar(lambda a: f(a, *rest))
    H = torch.func.hessian(loss)(x)
    H_rr = torch.func.jacrev(torch.func.jacrev(loss))(x)
    torch.testing.assert_close(H, H_rr, atol=1e-8, rtol=1e-7)
    n = x.numel()
    torch.testing.assert_close(H.reshape(n, n), H.reshape(n, n).mT, atol=1e-8, rtol=1e-7)


@pytest.mark.parametrize("case", list(CASES))
def test_vmap_matches_a_loop_without_the_slow_fallback(case):
    f, make = CASES[case]
    stacked = tuple(torch.stack([p, 2 * p + 0.1]) for p in make(11))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*performance drop.*")
        got = torch.func.vmap(f)(*stacked)
    for k in range(2):
        _close(torch.utils._pytree.tree_map(lambda t: t[k], got), f(*(s[k] for s in stacked)), atol=1e-12, rtol=0)


@pytest.mark.parametrize("case", list(CASES))
def test_vmap_of_grad_is_per_sample_gradients(case):
    f, make = CASES[case]
    primals = make(13)
    loss = _scalar(f)
    per_item = torch.func.vmap(torch.func.grad(loss))(*(p[:, None] for p in primals))
    for k in range(primals[0].shape[0]):
        leaf = primals[0][k:k + 1].clone().requires_grad_()
        (expected,) = torch.autograd.grad(loss(leaf, *(p[k:k + 1] for p in primals[1:])), leaf)
        torch.testing.assert_close(per_item[k], expected, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("case", list(CASES))
def test_gradcheck_every_mode(case):
    f, make = CASES[case]
    primals = tuple(p.clone().requires_grad_() for p in make(15))
    assert torch.autograd.gradcheck(f, primals, check_forward_ad=True, check_batched_grad=True,
                                    check_batched_forward_grad=True)
    assert torch.autograd.gradgradcheck(f, primals, check_fwd_over_rev=True, check_rev_over_rev=True,
                                        check_batched_grad=True)


def test_float32_tangents_are_computed_in_float64():
    (M,) = CASES["special_procrustes"][1](17)
    T = torch.randn_like(M)
    _, t64 = torch.func.jvp(_polar, (M,), (T,))
    _, t32 = torch.func.jvp(_polar, (M.float(),), (T.float(),))
    assert t32.dtype == torch.float32
    torch.testing.assert_close(t32.double(), t64, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("scale", [1e-150, 1e150])
def test_polar_tangent_is_scale_covariant(scale):
    # R(cM) = R(M), so the tangent along c T at c M equals the tangent along T at M.
    (M,) = CASES["special_procrustes"][1](19)
    T = torch.randn_like(M)
    _, base = torch.func.jvp(_polar, (M,), (T,))
    _, scaled = torch.func.jvp(_polar, (scale * M,), (scale * T,))
    torch.testing.assert_close(scaled, base, atol=1e-12, rtol=1e-10)


# ---------------------------------------------------------------------------------------------
# what is not supported raises
# ---------------------------------------------------------------------------------------------
def test_forward_over_forward_raises():
    (M,) = CASES["special_procrustes"][1](21)
    with pytest.raises(NotImplementedError, match="forward-mode over forward-mode"):
        torch.func.jacfwd(torch.func.jacfwd(lambda m: _polar(m).sum()))(M[0])


@pytest.mark.parametrize("op, args", [
    ("special_procrustes", lambda: (torch.randn(2, 3, 3, dtype=DT), False)),
    ("kabsch", lambda: (*_points(0)[:2], None, False, False)),
])
def test_raw_ops_refuse_forward_mode_instead_of_a_silent_zero(op, args):
    fn = getattr(torch.ops.procrustes, op)
    a = args()
    with pytest.raises(NotImplementedError, match=f"call procrustes.{op}"):
        torch.func.jvp(lambda x: fn(x, *a[1:])[0], (a[0],), (torch.ones_like(a[0]),))
    with fwAD.dual_level(), pytest.raises(NotImplementedError, match="forward-mode"):
        fn(fwAD.make_dual(a[0], torch.ones_like(a[0])), *a[1:])


def test_compile_still_traces_the_public_functions():
    X, Y, w = _points(23)
    compiled = torch.compile(lambda X, Y, w: procrustes.kabsch(X, Y, w, scale=True).rotation.square().sum(),
                             fullgraph=True, backend="aot_eager")
    a = X.clone().requires_grad_()
    compiled(a, Y, w).backward()
    b = X.clone().requires_grad_()
    procrustes.kabsch(b, Y, w, scale=True).rotation.square().sum().backward()
    torch.testing.assert_close(a.grad, b.grad)


# ---------------------------------------------------------------------------------------------
# the GPA layer
# ---------------------------------------------------------------------------------------------
def _sequences(seed, B=2, F=4, P=6):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(P, 3, generator=g, dtype=DT)
    S = base @ random_rotations((B, F), generator=g).mT + 0.05 * torch.randn(B, F, P, 3, generator=g, dtype=DT)
    return S, torch.rand(B, F, P, generator=g, dtype=DT) + 0.5


@pytest.mark.parametrize("options", [{}, {"scale": True}, {"center": False}])
def test_gpa_unroll_jvp_matches_finite_differences(options):
    # tol=0 runs exactly max_iter iterations at every point, so the function differentiated
    # (the iterations as executed) is the one finite differences see.
    S, w = _sequences(31)
    f = lambda s, ww: procrustes.gpa(s, ww, backward="unroll", tol=0.0, max_iter=6, **options).aligned  # noqa: E731
    tS, tw = torch.randn_like(S), torch.randn_like(w)
    _, jvp = torch.func.jvp(f, (S, w), (tS, tw))
    torch.testing.assert_close(jvp, _central_difference(f, (S, w), (tS, tw)), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("mode", ["one_step", "unroll"])
def test_gpa_torch_func_grad_matches_autograd(mode):
    S, w = _sequences(33)
    loss = lambda s: procrustes.gpa(s, w, backward=mode).aligned[..., 0].square().sum()  # noqa: E731
    got = torch.func.grad(loss)(S)
    leaf = S.clone().requires_grad_()
    (expected,) = torch.autograd.grad(loss(leaf), leaf)
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-10)


def test_gpa_one_step_per_sequence_gradients_under_vmap():
    S, w = _sequences(35, B=3)
    loss = lambda s, ww: procrustes.gpa(s, ww, backward="one_step").aligned[..., 1].sum()  # noqa: E731
    per_item = torch.func.vmap(torch.func.grad(loss))(S, w)
    for k in range(3):
        leaf = S[k].clone().requires_grad_()
        (expected,) = torch.autograd.grad(loss(leaf, w[k]), leaf)
        torch.testing.assert_close(per_item[k], expected, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("mode", [m for m in procrustes.gpa_modes.MODES if not procrustes.gpa_modes.MODES[m].vmap])
def test_gpa_modes_without_vmap_refuse_it_by_name(mode):
    S, _ = _sequences(37)
    with pytest.raises(NotImplementedError, match=rf"backward={mode!r} does not run under torch.func.vmap"):
        torch.func.vmap(torch.func.grad(lambda s: procrustes.gpa(s, backward=mode).aligned.sum()))(S)
    # Without a gradient the forward runs under vmap in every mode.
    out = torch.func.vmap(lambda s: procrustes.gpa(s, backward=mode).aligned)(S)
    torch.testing.assert_close(out, procrustes.gpa(S, backward=mode).aligned)


@pytest.mark.parametrize("mode", procrustes.gpa_modes.names_with("torch_func", False))
def test_gpa_modes_without_torch_func_refuse_it_by_name(mode):
    S, _ = _sequences(39)
    with pytest.raises(NotImplementedError, match=rf"backward={mode!r} does not support the torch.func"):
        torch.func.grad(lambda s: procrustes.gpa(s, backward=mode).aligned.sum())(S)
