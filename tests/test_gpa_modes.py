"""Every registered GPA backward mode against what procrustes.gpa_modes says it supports.

The rows come from the registry: a new mode gets these checks by being registered. A
capability declared True is measured (gradcheck, gradgradcheck, ...); one declared False must
raise a clear error when asked for, never give a silent zero or wrong derivative. Tiny float64
inputs (B=2, F=3, P=5) keep the whole file to seconds.
"""
import re
from pathlib import Path

import pytest
import torch
import torch.autograd.forward_ad as fwAD
from torch.autograd import gradcheck, gradgradcheck

import procrustes
from procrustes import gpa_modes
from procrustes.gpa_modes import DIFFERENTIABLE_OUTPUTS, FIXED_POINT, FIXED_POINT_INVARIANT, ITERATIONS, MODES, STEP
from test_gpa import TIGHT, sequences

DOCS = Path(__file__).resolve().parents[1] / "docs" / "gpa.md"
TABLE_BEGIN = "<!-- capability table: procrustes.gpa_modes.capability_table(), checked by tests/test_gpa_modes.py -->"
TABLE_END = "<!-- end of capability table -->"

# option rows: name -> (gpa keyword arguments, the capability field the row needs)
OPTIONS = {
    "plain": ({}, None),
    "weights": ({"weights": True}, "weights"),
    "scale": ({"scale": True}, "scale"),
    "uncentered": ({"center": False}, "uncentered"),
}
ROWS = [(name, option) for name in MODES for option in OPTIONS]
SUPPORTED = [(n, o) for n, o in ROWS if OPTIONS[o][1] is None or getattr(MODES[n], OPTIONS[o][1])]
UNSUPPORTED = [(n, o) for n, o in ROWS if (n, o) not in SUPPORTED]
GRADCHECK_TOL = dict(atol=1e-6, rtol=1e-4, nondet_tol=1e-10)  # prn's lstsq is not bitwise repeatable


def _inputs(option):
    S = sequences(16, B=2, F=3, P=5)
    kwargs, _ = OPTIONS[option]
    w = None
    if kwargs.get("weights"):
        w = torch.rand(2, 3, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + 0.5
    return S, w, {k: v for k, v in kwargs.items() if k != "weights"}


def _invariant(field, x):
    """Features of an output invariant to a global rotation of the aligned sequence."""
    if field == "rotations":
        return torch.einsum("bfji,bgjk->bfgik", x, x)  # R_i^T R_k
    if field == "scales":
        return x
    points = x.reshape(x.shape[0], -1, 3)
    return points @ points.mT  # Gram matrix of every point (aligned, mean, translations)


def _target(name, S, w, kw):
    """The function whose exact derivative the mode's gradient is (the registry's ``derivative``),
    of (S, w) -> the outputs that carry a gradient; ``w`` as given (None or a tensor)."""
    mode = MODES[name]
    fields = mode.differentiated_outputs(kw.get("scale", False))
    idx = [DIFFERENTIABLE_OUTPUTS.index(f) for f in fields]
    if mode.derivative in (STEP, ITERATIONS):
        # the fused forward frozen: the step's mean, or the iteration count, held fixed
        options = gpa_modes.GPAOptions(1e-8, 100, kw.get("scale", False), kw.get("center", True), False)
        fixed_point = torch.ops.procrustes.gpa(S, w, *options)
        return lambda s, ws=w: tuple(mode.backward(s, ws, fixed_point, options)[i] for i in idx)
    assert mode.derivative in (FIXED_POINT, FIXED_POINT_INVARIANT), mode.derivative

    def target(s, ws=w):
        result = procrustes.gpa(s, ws, backward=name, **TIGHT, **kw)
        if mode.derivative == FIXED_POINT_INVARIANT:
            return tuple(_invariant(f, result[i]) for f, i in zip(fields, idx))
        return tuple(result[i] for i in idx)

    return target


def _gpa_kwargs(name, kw):
    return dict(backward=name, **(TIGHT if MODES[name].derivative in (FIXED_POINT, FIXED_POINT_INVARIANT) else {}),
                **kw)


# ---------------------------------------------------------------------------------------------
# the registry itself
# ---------------------------------------------------------------------------------------------
def test_registry_is_consistent():
    assert gpa_modes.names() == tuple(MODES) and len(MODES) >= 1
    assert gpa_modes.DEFAULT in MODES
    for name, mode in MODES.items():
        assert mode.name == name and callable(mode.backward)
        assert mode.summary and "\n" not in mode.summary
        for cap in gpa_modes.CAPABILITIES:
            assert isinstance(getattr(mode, cap), bool), (name, cap)
        assert not mode.weight_grad or mode.weights
    with pytest.raises(Exception):
        MODES[gpa_modes.DEFAULT].weights = False  # frozen


def test_get_mode_lists_the_valid_names():
    assert gpa_modes.get_mode(gpa_modes.DEFAULT) is MODES[gpa_modes.DEFAULT]
    for bad in ("nope", None, 3):
        with pytest.raises(ValueError, match="backward must be one of") as info:
            gpa_modes.get_mode(bad)
        assert all(name in str(info.value) for name in MODES)


def test_docstring_lists_every_mode():
    for name, mode in MODES.items():
        assert f"``{name}``: {mode.summary}" in procrustes.gpa.__doc__


def test_capability_table_in_docs_matches_the_registry():
    text = DOCS.read_text()
    assert TABLE_BEGIN in text and TABLE_END in text, f"{DOCS} lost its capability-table markers"
    documented = text.split(TABLE_BEGIN, 1)[1].split(TABLE_END, 1)[0].strip("\n") + "\n"
    assert documented == gpa_modes.capability_table(), (
        "docs/gpa.md's capability table is out of date; paste the output of\n"
        "  python -c 'import procrustes; print(procrustes.gpa_modes.capability_table())'")
    assert len(re.findall(r"^\| `", documented, flags=re.M)) == len(MODES)


def test_config_accepts_exactly_the_registered_modes():
    from nrsfm_models.config import GPA_BACKWARDS
    assert tuple(GPA_BACKWARDS) == gpa_modes.names()


# ---------------------------------------------------------------------------------------------
# options: weights, scale=True, center=False
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,option", UNSUPPORTED)
def test_unsupported_option_raises(name, option):
    S, w, kw = _inputs(option)
    pattern = rf"backward={name!r} .*supports"
    for x in (S, S.clone().requires_grad_()):
        with pytest.raises(ValueError, match=pattern):
            procrustes.gpa(x, w, backward=name, **kw)
    if kw:
        with pytest.raises(ValueError, match=pattern):
            procrustes.GPALayer(backward=name, **kw)


@pytest.mark.parametrize("name,option", SUPPORTED)
def test_supported_option_gives_the_declared_gradient(name, option):
    """Same forward values as without grad, gradients on exactly the declared outputs, and
    gradcheck against the function the mode declares to differentiate."""
    mode = MODES[name]
    S, w, kw = _inputs(option)
    x = S.clone().requires_grad_()
    kwargs = _gpa_kwargs(name, kw)
    with_grad, without = procrustes.gpa(x, w, **kwargs), procrustes.gpa(S, w, **kwargs)
    for field in DIFFERENTIABLE_OUTPUTS:
        torch.testing.assert_close(getattr(with_grad, field), getattr(without, field), atol=1e-10, rtol=1e-10)
    differentiated = mode.differentiated_outputs(kw.get("scale", False))
    assert tuple(f for f in DIFFERENTIABLE_OUTPUTS if getattr(with_grad, f).requires_grad) == differentiated
    assert not with_grad.n_iter.requires_grad and not with_grad.converged.requires_grad

    target = _target(name, S, w, kw)
    assert gradcheck(target, (S.clone().requires_grad_(),), fast_mode=True, **GRADCHECK_TOL)
    if mode.derivative in (STEP, ITERATIONS):  # gpa() gives the frozen target's gradient
        g = torch.Generator().manual_seed(5)
        outputs = [getattr(with_grad, f) for f in differentiated]
        cotangents = [torch.randn(o.shape, dtype=torch.float64, generator=g) for o in outputs]
        (ours,) = torch.autograd.grad(outputs, x, cotangents)
        y = S.clone().requires_grad_()
        (expected,) = torch.autograd.grad(target(y), y, cotangents)
        torch.testing.assert_close(ours, expected, atol=1e-10, rtol=1e-10)


# ---------------------------------------------------------------------------------------------
# gradients to weights
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(MODES))
def test_weight_gradient(name):
    mode = MODES[name]
    S, w, kw = _inputs("weights")
    wg = w.clone().requires_grad_()
    if mode.weight_grad:
        target = _target(name, S, w, kw)
        assert gradcheck(lambda s, ws: target(s, ws), (S.clone().requires_grad_(), wg), fast_mode=True,
                         **GRADCHECK_TOL)
        (grad,) = torch.autograd.grad(procrustes.gpa(S, wg, **_gpa_kwargs(name, kw)).aligned.square().sum(), wg)
        assert grad.abs().max() > 0
        return
    match = "gives weights no gradient" if mode.weights else rf"backward={name!r} .*supports"
    for x in (S, S.clone().requires_grad_()):
        with pytest.raises(ValueError, match=match):
            procrustes.gpa(x, wg, **_gpa_kwargs(name, kw))
    if mode.weights:  # weights that need no gradient are fine, as is asking for none
        x = S.clone().requires_grad_()
        procrustes.gpa(x, w, **_gpa_kwargs(name, kw))
        with torch.no_grad():
            procrustes.gpa(x, wg, **_gpa_kwargs(name, kw))


# ---------------------------------------------------------------------------------------------
# double backward
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,option", SUPPORTED)
def test_double_backward(name, option):
    mode = MODES[name]
    S, w, kw = _inputs(option)
    if mode.double_backward:
        target = _target(name, S, w, kw)
        inputs = (S.clone().requires_grad_(),)
        if w is not None and mode.weight_grad:
            inputs += (w.clone().requires_grad_(),)
        assert gradgradcheck(target, inputs, fast_mode=True, **GRADCHECK_TOL)
        return
    x = S.clone().requires_grad_()
    loss = procrustes.gpa(x, w, **_gpa_kwargs(name, kw)).aligned.square().sum()
    (plain,) = torch.autograd.grad(loss, x, retain_graph=True)
    (graph,) = torch.autograd.grad(loss, x, create_graph=True)  # the first derivative still works
    torch.testing.assert_close(graph, plain, atol=1e-12, rtol=1e-12)  # prn: lstsq is not bitwise repeatable
    with pytest.raises(RuntimeError, match=rf"backward={name!r} does not support double backward"):
        torch.autograd.grad(graph.square().sum(), x)


# ---------------------------------------------------------------------------------------------
# forward-mode AD
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(MODES))
def test_forward_ad(name):
    mode = MODES[name]
    S, _, _ = _inputs("plain")
    tangent = torch.randn(S.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    kwargs = _gpa_kwargs(name, {})

    def aligned(s):
        return procrustes.gpa(s, **kwargs).aligned

    if mode.forward_ad:  # the tangent agrees with reverse mode: <g, J t> = <J^T g, t>
        _, jvp = torch.func.jvp(aligned, (S,), (tangent,))
        g = torch.randn(S.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
        x = S.clone().requires_grad_()
        (vjp,) = torch.autograd.grad(aligned(x), x, g)
        torch.testing.assert_close((g * jvp).sum(), (vjp * tangent).sum(), atol=1e-9, rtol=1e-7)
        return
    match = rf"backward={name!r} does not support forward-mode AD"
    with pytest.raises(NotImplementedError, match=match):
        torch.func.jvp(aligned, (S,), (tangent,))
    with fwAD.dual_level(), pytest.raises(NotImplementedError, match=match):
        aligned(fwAD.make_dual(S, tangent))
    if mode.weights:
        _, w, _ = _inputs("weights")
        with fwAD.dual_level(), pytest.raises(NotImplementedError, match=match):
            procrustes.gpa(S, fwAD.make_dual(w, torch.ones_like(w)), **kwargs)


@pytest.mark.parametrize("name", list(MODES))
def test_an_all_zero_padding_sequence_stays_in_its_item(name):
    """A batch padded with an all-zero sequence: the others' gradients are exactly those of the
    batch without it, and the padding's own gradient is finite (the PRN solve used to fail for
    the whole batch)."""
    S = sequences(11, B=3, F=4, P=6)
    padded = S.clone()
    padded[1] = 0
    x = padded.clone().requires_grad_()
    procrustes.gpa(x, backward=name).aligned.square().sum().backward()
    y = S[[0, 2]].clone().requires_grad_()
    procrustes.gpa(y, backward=name).aligned.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    torch.testing.assert_close(x.grad[[0, 2]], y.grad, atol=1e-12, rtol=1e-10)


@pytest.mark.parametrize("name", [n for n, m in MODES.items() if m.scale])
def test_the_forward_does_not_depend_on_requires_grad(name):
    """gpa(scale=True) once gave other outputs, even NaN, when S required grad."""
    S = sequences(12, B=3, F=5, P=7)
    plain = procrustes.gpa(S, scale=True, backward=name)
    tracked = procrustes.gpa(S.clone().requires_grad_(), scale=True, backward=name)
    for field in ("aligned", "rotations", "translations", "scales", "mean"):
        torch.testing.assert_close(getattr(tracked, field).detach(), getattr(plain, field), atol=1e-12, rtol=1e-12)
    assert torch.equal(tracked.n_iter, plain.n_iter) and torch.equal(tracked.converged, plain.converged)
