"""The compiled implicit backward of GPA in 2-D (op gpa_implicit_backward on aligned (B, F, P, 2),
csrc/core/gpa_implicit2d.h) against the torch code it replaces (procrustes.gpa_implicit_nd, the
so(D) formulation with a dense solve; docs/derivations.md, section 7): parity over weights,
masks, centring and cotangent subsets, hard families, the solved codes, NaN isolation, the torch
fallback for what the iterative solve cannot vouch for, and gradcheck through procrustes.gpa."""
import os
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck

import procrustes
from helpers import planar_sequences, rotations_2d
from procrustes import _library
from procrustes import gpa_implicit as gi
from procrustes import gpa_implicit_nd as nd

pytestmark = pytest.mark.skipif(not _library.serves_compiled(gi.COMPILED_OP, torch.device("cpu")),
                                reason="needs the compiled CPU kernel")

F64 = torch.float64
TIGHT = dict(tol=1e-24, max_iter=3000)
OP = torch.ops.procrustes.gpa_implicit_backward
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def weights_for(kind, B, F, P, seed, dtype=F64):
    g = torch.Generator().manual_seed(seed + 1000)
    if kind == "none":
        return None
    if kind == "positive":
        return torch.rand(B, F, P, generator=g, dtype=dtype) + 0.5
    if kind == "spread":  # 1e-12 .. 1
        return (10 ** (-12 * torch.rand(B, F, P, generator=g, dtype=F64))).to(dtype)
    fraction = 0.5 if kind == "half" else 0.25
    w = (torch.rand(B, F, P, generator=g) >= fraction).to(dtype)
    w[..., :2] = 1.0  # every frame keeps two points, every point is seen somewhere
    w[:, 0] = 1.0
    return w


def solve_fixed_point(S, w, center=True):
    """gpa's converged outputs and random cotangents of all four; masked points are NaN in S (the
    aligned output is NaN there too), so their aligned cotangent is zero."""
    if w is not None:
        S = S.masked_fill((w == 0)[..., None], float("nan"))
    r = procrustes.gpa(S, w, center=center, **TIGHT)
    fixed = (r.aligned, r.rotations, r.translations, r.mean)
    return fixed


def cotangents(fixed, w, seed, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    grads = [torch.randn(x.shape, generator=g, dtype=F64).to(dtype) for x in fixed]
    if w is not None:
        grads[0] = grads[0].masked_fill((w == 0)[..., None], 0.0)
    return grads


def problem(B, F, P, seed, *, weights="none", center=True, dtype=F64, deformation=0.2):
    S = planar_sequences(seed, B, F, P, deformation=deformation).to(dtype)
    w = weights_for(weights, B, F, P, seed, dtype)
    fixed = solve_fixed_point(S, w, center)
    return w, fixed, cotangents(fixed, w, seed, dtype)


def compiled(w, fixed, grads, center, solve=0):
    aligned, R, t, mean = fixed
    return OP(aligned, w, R, t, mean, *grads, center, solve)


def reference(w, fixed, grads, center):
    aligned, R, t, mean = fixed
    return nd.torch_backward(w, aligned, R, t, mean, *grads, center)


def relative(x, y):
    return ((x - y).norm() / y.norm().clamp_min(1e-300)).item()


class TestParity:
    @settings(max_examples=40, deadline=None)
    @given(present=st.lists(st.booleans(), min_size=4, max_size=4),
           weights=st.sampled_from(["none", "positive", "zeros"]), center=st.booleans(), B=st.integers(1, 3),
           F=st.integers(1, 12), P=st.integers(3, 9), seed=st.integers(0, 2**16))
    def test_float64_matches_the_torch_code(self, present, weights, center, B, F, P, seed):
        w, fixed, grads = problem(B, F, P, seed, weights=weights, center=center)
        grads = [g if keep else None for g, keep in zip(grads, present)]
        grad_S, solved = compiled(w, fixed, grads, center)
        assert grad_S.shape == fixed[0].shape and grad_S.dtype == F64
        assert solved.tolist() == [1 if F == 1 else 3] * B
        assert torch.isfinite(grad_S).all()
        if not any(present):
            assert torch.equal(grad_S, torch.zeros_like(grad_S))
        else:
            assert relative(grad_S, reference(w, fixed, grads, center)) < 1e-12

    @settings(max_examples=20, deadline=None)
    @given(weights=st.sampled_from(["none", "zeros"]), center=st.booleans(), F=st.integers(2, 20),
           P=st.integers(3, 12), seed=st.integers(0, 2**16))
    def test_float32_matches_the_torch_code(self, weights, center, F, P, seed):
        """Both compute in double and round once: they agree to float32's rounding."""
        w, fixed, grads = problem(2, F, P, seed, weights=weights, center=center, dtype=torch.float32)
        grad_S, solved = compiled(w, fixed, grads, center)
        assert grad_S.dtype == torch.float32 and solved.tolist() == [3, 3]
        assert relative(grad_S.double(), reference(w, fixed, grads, center).double()) < 1e-6

    def test_every_solve_argument_runs_the_iterative_solve(self):
        """2-D has one compiled solve; F = 1 needs none and reads 1, as in 3-D."""
        for F, code in ((1, 1), (2, 3), (17, 3)):
            w, fixed, grads = problem(2, F, 6, seed=F, weights="zeros")
            expected = compiled(w, fixed, grads, True, 0)[0]
            for solve in (0, 1, 2, 3):
                grad_S, solved = compiled(w, fixed, grads, True, solve)
                assert solved.tolist() == [code, code]
                assert torch.equal(grad_S, expected)


class TestHardFamilies:
    def _check(self, S, w, tol, center=True):
        fixed = solve_fixed_point(S, w, center)
        grads = cotangents(fixed, w, 5)
        grad_S, solved = compiled(w, fixed, grads, center)
        assert solved.tolist() == [3] * S.shape[0]
        assert torch.isfinite(grad_S).all()
        assert relative(grad_S, reference(w, fixed, grads, center)) < tol

    def test_collinear_frames(self):
        S = planar_sequences(1, 2, 20, 7).clone()
        line = torch.linspace(-1, 1, 7, dtype=F64)[:, None]
        S[0, 4] = line * torch.tensor([[0.0, 1.0]], dtype=F64)
        S[1] = (line * torch.tensor([[1.0, 2.0]], dtype=F64)) @ rotations_2d(20, torch.Generator().manual_seed(2)).mT
        self._check(S, None, 1e-6)  # the conditioning of the damped direction

    def test_zero_frames(self):
        S = planar_sequences(2, 2, 16, 6).clone()
        S[0, 5] = 0.0
        S[1, [2, 9]] = 0.0
        self._check(S, None, 1e-6)

    def test_an_all_zero_padding_sequence(self):
        """Every rotation is undetermined: with cotangents of the points and the mean only, u = 0
        and the gradient is the torch code's (a rotation's or translation's cotangent would
        meet the bare shift, 1e-7 of the smallest normal number, and overflow; such a sequence
        comes back unsolved, as in 3-D)."""
        S = planar_sequences(8, 3, 30, 6).clone()
        S[2] = 0.0
        x = S.clone().requires_grad_()
        r = procrustes.gpa(x, backward="implicit", **TIGHT)
        (grad,) = torch.autograd.grad(r.aligned.square().sum() + r.mean.sum(), x)
        assert torch.isfinite(grad).all()
        fixed = tuple(v.detach() for v in (r.aligned, r.rotations, r.translations, r.mean))
        grads = [2 * fixed[0], None, None, torch.ones_like(fixed[3])]
        grad_S, solved = compiled(None, fixed, grads, True)
        assert solved.tolist() == [3, 3, 3]
        torch.testing.assert_close(grad_S, reference(None, fixed, grads, True), rtol=1e-11, atol=1e-12)

    def test_heavy_deformation(self):
        self._check(planar_sequences(3, 2, 60, 12, deformation=3.0), None, 1e-9)

    def test_half_the_points_missing(self):
        self._check(planar_sequences(4, 2, 40, 12, deformation=1.0), weights_for("half", 2, 40, 12, 4), 1e-9)

    def test_weights_spanning_1e_12_to_1(self):
        self._check(planar_sequences(5, 2, 40, 12, deformation=1.0), weights_for("spread", 2, 40, 12, 5), 1e-9)


class TestIsolationAndFallback:
    def test_a_nan_sequence_reaches_no_other(self):
        w, fixed, grads = problem(4, 24, 7, seed=7)
        clean = compiled(w, fixed, grads, True)[0]
        aligned = fixed[0].clone()
        aligned[1, 3, 2, 0] = float("nan")
        grad_S, solved = compiled(w, (aligned,) + fixed[1:], grads, True)
        assert solved.tolist() == [3, 0, 3, 3]
        assert torch.isnan(grad_S[1]).all()
        assert torch.equal(grad_S[[0, 2, 3]], clean[[0, 2, 3]])
        alone = compiled(w, [x[2:3] for x in fixed], [g[2:3] for g in grads], True)[0]
        assert torch.equal(alone[0], clean[2])  # a sequence's result does not depend on its batch

    def test_an_item_the_iterative_solve_cannot_vouch_for_falls_back_to_the_torch_code(self):
        """A loosely converged input (tol=1e-1, max_iter=1 on random frames) is no fixed point:
        its system is indefinite, the op leaves it unsolved, and backward_vjp redoes it, and only
        it, with gpa_implicit_nd (whose LU fallback answers)."""
        _, good, _ = problem(1, 20, 6, seed=13)
        g = torch.Generator().manual_seed(4)
        early = procrustes.gpa(torch.randn(1, 20, 6, 2, dtype=F64, generator=g), tol=1e-1, max_iter=1)
        fixed = [torch.cat(parts) for parts in zip(good, (early.aligned, early.rotations, early.translations,
                                                          early.mean))]
        grads = [torch.randn(x.shape, generator=g, dtype=F64) for x in fixed]
        grad_S, solved = compiled(None, fixed, grads, True)
        assert solved.tolist() == [3, 0] and torch.isnan(grad_S[1]).all()
        full = gi.backward_vjp(None, *fixed, *grads, True)
        assert torch.isfinite(full).all()
        torch.testing.assert_close(full[1:], reference(None, [x[1:] for x in fixed], [x[1:] for x in grads], True),
                                   rtol=0, atol=0)
        torch.testing.assert_close(full[:1], grad_S[:1], rtol=0, atol=0)

    def test_direct_calls_get_the_contract_errors(self):
        w, (a, R, t, m), grads = problem(1, 3, 4, seed=0)
        with pytest.raises(ValueError, match=r"mean must have shape \(1, 4, 2\)"):
            OP(a, w, R, t, m[:, :3], *grads, True, 0)
        with pytest.raises(ValueError, match=r"R must have shape \(1, 3, 2, 2\)"):
            OP(a, w, torch.zeros(1, 3, 3, 3, dtype=F64), t, m, *grads, True, 0)
        with pytest.raises(ValueError, match=r"aligned must have shape \(B, F, P, 3\) or \(B, F, P, 2\)"):
            OP(torch.zeros(1, 3, 4, 4, dtype=F64), None, R, t, m, None, None, None, None, True, 0)


class TestAutograd:
    @pytest.mark.parametrize("weights", ["none", "zeros"])
    @pytest.mark.parametrize("center", [True, False])
    def test_gradcheck_through_gpa(self, weights, center):
        S = planar_sequences(22, 1, 5, 5)
        w = weights_for(weights, 1, 5, 5, 22)
        x = S.clone().requires_grad_()

        def outputs(s):
            r = procrustes.gpa(s, w, center=center, backward="implicit", **TIGHT)
            return r.aligned, r.rotations, r.translations, r.mean

        assert gradcheck(outputs, (x,), fast_mode=True, atol=1e-6, rtol=1e-4)

    def test_through_gpa_matches_the_torch_path(self, monkeypatch):
        S = planar_sequences(4, 3, 30, 8)
        w = weights_for("zeros", 3, 30, 8, 4)
        grads = {}
        for method in ("auto", "torch"):
            monkeypatch.setattr(gi, "SOLVE_METHOD", method)
            x = S.clone().requires_grad_()
            r = procrustes.gpa(x, w, backward="implicit", **TIGHT)
            loss = r.aligned.square().sum() + r.rotations.sum() + r.translations.pow(3).sum() + r.mean.sin().sum()
            (grads[method],) = torch.autograd.grad(loss, x)
        assert relative(grads["auto"], grads["torch"]) < 1e-12

    def test_opcheck(self):
        for F, weights, center, present in ((1, "none", True, (1, 1, 1, 1)), (4, "zeros", False, (1, 0, 0, 1)),
                                            (30, "positive", True, (0, 1, 1, 0))):
            w, fixed, grads = problem(2, F, 5, seed=F, weights=weights, center=center)
            grads = [g if keep else None for g, keep in zip(grads, present)]
            torch.library.opcheck(OP.default, (*fixed[:1], w, *fixed[1:], *grads, center, 0))


def _gradients():
    """The op's 2-D gradients for a spread of problems (run in a child process per SIMD build)."""
    out = {}
    for dtype in (F64, torch.float32):
        for F in (2, 9, 33):
            w, fixed, grads = problem(3, F, 11, seed=F, weights="zeros", dtype=dtype)
            out[f"{dtype} {F}"] = compiled(w, fixed, grads, True)[0]
    return out


def test_sse2_and_default_builds_agree_bitwise(tmp_path):
    path = tmp_path / "sse2.pt"
    code = ("import sys, torch; sys.path.insert(0, sys.argv[2]); import test_gpa_implicit_2d_op as t; "
            "torch.save(t._gradients(), sys.argv[1])")
    env = {**os.environ, "PROCRUSTES_CPU_SIMD": "sse2", "PYTHONPATH": ROOT}
    subprocess.run([sys.executable, "-c", code, str(path), os.path.join(ROOT, "tests")], env=env, check=True,
                   timeout=300)
    baseline, default = torch.load(path), _gradients()
    for key, value in default.items():
        assert torch.equal(value, baseline[key]), key
