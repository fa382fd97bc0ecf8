"""The compiled implicit backward (op gpa_implicit_backward, csrc/core/gpa_implicit.h) against
the torch code it replaces (procrustes.gpa_implicit.torch_backward): parity over weights, masks,
centring, cotangent subsets and frame counts, the three compiled solves and their fallback, extreme
scales, non-finite and degenerate sequences, and the SIMD builds (docs/gpa.md, "implicit")."""
import os
import subprocess
import sys

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck

import procrustes
from helpers import gpa_sequences, random_rotations
from procrustes import _library
from procrustes import gpa_implicit as gi

pytestmark = pytest.mark.skipif(not _library.serves_compiled(gi.COMPILED_OP, torch.device("cpu")),
                                reason="needs the compiled CPU kernel")

F64 = torch.float64
TIGHT = dict(tol=1e-24, max_iter=3000)
OP = torch.ops.procrustes.gpa_implicit_backward
SOLVES = {"auto": 0, "dense": 1, "structured": 2, "iterative": 3}
CODES = {"dense": 1, "structured": 2, "iterative": 3}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def problem(B, F, P, seed, *, weights="none", center=True, dtype=F64, deformation=0.3):
    """(w, fixed point, cotangents) of a tightly converged GPA problem, with random cotangents of
    all four differentiable outputs."""
    seqs = gpa_sequences(B, F, P, seed=seed, deformation=deformation, weights=weights == "positive",
                         missing=0.25 if weights == "zeros" else 0.0, dtype=dtype)
    r = procrustes.gpa(seqs.S, seqs.weights, center=center, **TIGHT)
    g = torch.Generator().manual_seed(seed)
    grads = [torch.randn(x.shape, generator=g, dtype=dtype) for x in (r.aligned, r.rotations, r.translations, r.mean)]
    return seqs.weights, (r.aligned, r.rotations, r.translations, r.mean), grads


def compiled(w, fixed, grads, center, solve="auto"):
    aligned, R, t, mean = fixed
    return OP(aligned, w, R, t, mean, *grads, center, SOLVES[solve])


def reference(w, fixed, grads, center, method="dense"):
    aligned, R, t, mean = fixed
    return gi.torch_backward(w, aligned, R, t, mean, *grads, center, method)


def relative(x, y):
    return ((x - y).norm() / y.norm().clamp_min(1e-300)).item()


class TestParity:
    @pytest.mark.parametrize("F", [1, 2, 3, 32])
    @pytest.mark.parametrize("weights", ["none", "positive", "zeros"])
    @pytest.mark.parametrize("center", [True, False])
    @pytest.mark.parametrize("solve", ["dense", "structured", "iterative"])
    def test_float64_matches_the_torch_code(self, F, weights, center, solve):
        w, fixed, grads = problem(3, F, 7, seed=F, weights=weights, center=center)
        grad_S, solved = compiled(w, fixed, grads, center, solve)
        assert solved.tolist() == [1 if F == 1 else CODES[solve]] * 3
        assert relative(grad_S, reference(w, fixed, grads, center)) < 1e-11

    @settings(max_examples=25, deadline=None)
    @given(present=st.lists(st.booleans(), min_size=4, max_size=4), weights=st.sampled_from(["none", "zeros"]),
           center=st.booleans(), F=st.integers(2, 9), solve=st.sampled_from(list(SOLVES)),
           seed=st.integers(0, 2**16))
    def test_any_subset_of_cotangents(self, present, weights, center, F, solve, seed):
        w, fixed, grads = problem(2, F, 6, seed=seed, weights=weights, center=center)
        grads = [g if keep else None for g, keep in zip(grads, present)]
        grad_S, solved = compiled(w, fixed, grads, center, solve)
        assert bool(solved.all())
        expected = reference(w, fixed, grads, center)
        if not any(present):
            assert torch.equal(grad_S, torch.zeros_like(grad_S))
        else:
            assert relative(grad_S, expected) < 1e-10

    @pytest.mark.parametrize("weights", ["none", "zeros"])
    def test_float32_is_close_to_the_float64_answer(self, weights):
        w, fixed, grads = problem(4, 20, 9, seed=11, weights=weights)
        expected = reference(w, fixed, grads, True)
        narrow = [x.float() for x in fixed]
        grad_S, solved = compiled(None if w is None else w.float(), narrow, [g.float() for g in grads], True)
        assert grad_S.dtype == torch.float32 and bool(solved.all())
        assert relative(grad_S.double(), expected) < 1e-4

    def test_the_auto_solve_follows_the_measured_rule(self):
        """The iterative solve, the cheapest measured at every shape (docs/gpa.md), wherever
        there is a system; F = 1 has none (reported as dense)."""
        for F, P, code in ((1, 17, 1), (2, 3, 3), (8, 17, 3), (32, 17, 3), (64, 100, 3)):
            w, fixed, grads = problem(1, F, P, seed=F, deformation=0.1)
            assert compiled(w, fixed, grads, True)[1].tolist() == [code]

    @pytest.mark.parametrize("case", ["unrelated shapes", "heavy deformation, missing points", "weights 1e-12..1"])
    def test_iterative_solve_on_hard_problems(self, case):
        """Far from the benchmark's mild deformation the iterative solve takes more steps (some
        60 for unrelated shapes) but still answers, within its step budget, with the dense
        answer."""
        if case == "unrelated shapes":
            seqs = gpa_sequences(2, 200, 17, seed=3, deformation=1.0, shared_shape=False)
            w = None
        elif case == "heavy deformation, missing points":
            seqs = gpa_sequences(2, 60, 12, seed=4, deformation=3.0, missing=0.4)
            w = seqs.weights
        else:
            seqs = gpa_sequences(2, 60, 12, seed=5, deformation=1.0)
            w = 10 ** (-12 * torch.rand(2, 60, 12, dtype=F64, generator=torch.Generator().manual_seed(1)))
        r = procrustes.gpa(seqs.S, w, **TIGHT)
        fixed = (r.aligned, r.rotations, r.translations, r.mean)
        g = torch.Generator().manual_seed(9)
        grads = [torch.randn(x.shape, generator=g, dtype=F64) for x in fixed]
        grad_S, solved = compiled(w, fixed, grads, True, "iterative")
        assert solved.tolist() == [3, 3]
        assert relative(grad_S, reference(w, fixed, grads, True)) < 1e-9

    def test_through_gpa_matches_the_torch_path(self, monkeypatch):
        seqs = gpa_sequences(3, 30, 8, seed=4, missing=0.2)
        grads = {}
        for method in ("auto", "torch"):
            monkeypatch.setattr(gi, "SOLVE_METHOD", method)
            x = seqs.S.clone().requires_grad_()
            r = procrustes.gpa(x, seqs.weights, backward="implicit", **TIGHT)
            loss = r.aligned.square().sum() + r.rotations.sum() + r.translations.pow(3).sum() + r.mean.sin().sum()
            (grads[method],) = torch.autograd.grad(loss, x)
        assert relative(grads["auto"], grads["torch"]) < 1e-10


class TestMasksAndIsolation:
    def test_nan_at_masked_points_changes_nothing(self):
        """Masked points hold NaN (the forward's aligned is NaN there too) and get no cotangent:
        the gradient is finite and the torch code's."""
        seqs = gpa_sequences(3, 12, 7, seed=5, missing=0.3)
        S = seqs.S.clone()
        S[seqs.weights == 0] = float("nan")
        r = procrustes.gpa(S, seqs.weights, **TIGHT)
        assert torch.isnan(r.aligned).any()
        g = torch.Generator().manual_seed(0)
        ga = torch.randn(r.aligned.shape, generator=g, dtype=F64).masked_fill((seqs.weights == 0)[..., None], 0.0)
        grads = [ga, torch.randn(r.rotations.shape, generator=g, dtype=F64), None, torch.randn(r.mean.shape, dtype=F64)]
        fixed = (r.aligned, r.rotations, r.translations, r.mean)
        for solve in CODES:
            grad_S, solved = compiled(seqs.weights, fixed, grads, True, solve)
            assert bool(solved.all()) and torch.isfinite(grad_S).all()
            assert relative(grad_S, reference(seqs.weights, fixed, grads, True)) < 1e-11

    def test_a_used_masked_output_enters_through_its_cotangent(self):
        """A masked point whose own output is used: its gradient is R^T v there, and its
        (finite) coordinates reach u, exactly as in the torch code."""
        seqs = gpa_sequences(2, 10, 6, seed=6, missing=0.3)
        r = procrustes.gpa(seqs.S, seqs.weights, **TIGHT)
        ga = torch.randn(r.aligned.shape, dtype=F64, generator=torch.Generator().manual_seed(1))
        fixed = (r.aligned, r.rotations, r.translations, r.mean)
        grad_S, _ = compiled(seqs.weights, fixed, [ga, None, None, None], True)
        assert relative(grad_S, reference(seqs.weights, fixed, [ga, None, None, None], True)) < 1e-11

    def test_a_nan_sequence_reaches_no_other(self):
        w, fixed, grads = problem(4, 24, 7, seed=7)
        clean = compiled(w, fixed, grads, True)[0]
        aligned = fixed[0].clone()
        aligned[1, 3, 2, 0] = float("nan")
        grad_S, solved = compiled(w, (aligned,) + fixed[1:], grads, True)
        assert solved.tolist() == [3, 0, 3, 3]  # unsolved: the Python code redoes it
        assert torch.isnan(grad_S[1]).all()
        assert torch.equal(grad_S[[0, 2, 3]], clean[[0, 2, 3]])
        alone = compiled(w, [x[2:3] for x in fixed], [g[2:3] for g in grads], True)[0]
        assert torch.equal(alone[0], clean[2])  # and a sequence's result does not depend on its batch

    def test_an_all_zero_padding_sequence(self):
        seqs = gpa_sequences(3, 30, 6, seed=8)
        S = seqs.S.clone()
        S[2] = 0.0
        x = S.clone().requires_grad_()
        r = procrustes.gpa(x, backward="implicit", **TIGHT)
        (grad,) = torch.autograd.grad(r.aligned.square().sum() + r.mean.sum(), x)
        assert torch.isfinite(grad).all()
        fixed = tuple(v.detach() for v in (r.aligned, r.rotations, r.translations, r.mean))
        grads = [2 * fixed[0], None, None, torch.ones_like(fixed[3])]
        for solve in ("structured", "iterative"):
            torch.testing.assert_close(compiled(None, fixed, grads, True, solve)[0],
                                       reference(None, fixed, grads, True), rtol=1e-11, atol=1e-12)

    def test_collinear_frames_are_damped_and_finite(self):
        """A collinear frame's rotation about its line is undetermined: only the shift bounds it,
        and the compiled solves give the torch code's damped answer."""
        S = gpa_sequences(2, 26, 6, seed=9).S.clone()
        t = torch.linspace(-1, 1, 6, dtype=F64)[:, None]
        S[0, 3] = t * torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
        S[1] = (t * torch.tensor([[1.0, 2.0, -0.5]], dtype=F64)) @ random_rotations(26, seed=4).mT
        r = procrustes.gpa(S, **TIGHT)
        fixed = (r.aligned, r.rotations, r.translations, r.mean)
        g = torch.Generator().manual_seed(2)
        grads = [torch.randn(x.shape, generator=g, dtype=F64) for x in fixed]
        expected = reference(None, fixed, grads, True)
        for solve in CODES:
            grad_S, solved = compiled(None, fixed, grads, True, solve)
            assert bool(solved.all()) and torch.isfinite(grad_S).all()
            assert relative(grad_S, expected) < 1e-6  # the conditioning of the damped direction


class TestScales:
    @pytest.mark.parametrize("scale", [2.0**-500, 2.0**500])
    def test_a_power_of_two_changes_no_bit(self, scale):
        """The kernel solves on the points times a power of two; scaling them by another one
        (and G_R with them, docs/gpa.md) leaves every rounding as it was."""
        w, (a, R, t, m), (ga, gR, gt, gm) = problem(2, 20, 7, seed=10, weights="zeros")
        base = OP(a, w, R, t, m, ga, gR, gt, gm, True, 0)[0]
        scaled = OP(a * scale, w, R, t * scale, m * scale, ga, gR * scale, gt, gm, True, 0)[0]
        assert torch.equal(base, scaled)

    @pytest.mark.parametrize("scale", [1e-150, 1e150])
    def test_extreme_scales(self, scale):
        seqs = gpa_sequences(2, 28, 7, seed=12, missing=0.2)
        S = seqs.S * scale
        r = procrustes.gpa(S, seqs.weights, **TIGHT)
        fixed = (r.aligned, r.rotations, r.translations, r.mean)
        g = torch.Generator().manual_seed(3)
        grads = [torch.randn(x.shape, generator=g, dtype=F64) for x in (r.aligned, r.rotations, r.translations, r.mean)]
        grads[1] = grads[1] * scale  # an O(1) gradient in the points
        grad_S, solved = compiled(seqs.weights, fixed, grads, True)
        assert bool(solved.all()) and torch.isfinite(grad_S).all()
        assert relative(grad_S, reference(seqs.weights, fixed, grads, True)) < 1e-10


class TestFallback:
    def test_indefinite_items_fall_back_as_in_the_torch_code(self):
        """Not fixed points (one GPA iteration of a strongly deforming sequence; random points):
        the systems are indefinite, so no compiled solve can vouch for them (the capacitance
        is positive definite exactly when the system is, docs/gpa.md; the iterative solve meets
        negative curvature or does not converge, and falls back to those). The op leaves them
        unsolved (NaN, status 0) and the backward redoes those, and only those, with the torch
        code, whose LU fallback answers; the converged item keeps the compiled answer."""
        _, good, _ = problem(1, 30, 5, seed=13)
        early = procrustes.gpa(gpa_sequences(1, 30, 5, seed=7, deformation=2.0).S, tol=0.0, max_iter=1)
        g = torch.Generator().manual_seed(4)
        rand = (torch.randn(1, 30, 5, 3, dtype=F64, generator=g), random_rotations(30, seed=1)[None],
                torch.randn(1, 30, 3, dtype=F64, generator=g), torch.randn(1, 5, 3, dtype=F64, generator=g))
        fixed = [torch.cat(parts) for parts in zip(good, (early.aligned, early.rotations, early.translations,
                                                          early.mean), rand)]
        grads = [torch.randn(x.shape, generator=g, dtype=F64) for x in fixed]
        for solve in SOLVES:
            grad_S, solved = compiled(None, fixed, grads, True, solve)
            assert solved.tolist()[1:] == [0, 0] and torch.isnan(grad_S[1:]).all()
        full = gi.backward_vjp(None, *fixed, *grads, True)
        torch.testing.assert_close(full[1:], reference(None, [x[1:] for x in fixed], [x[1:] for x in grads], True),
                                   rtol=0, atol=0)
        torch.testing.assert_close(full[:1], grad_S[:1], rtol=0, atol=0)
        assert relative(full[:1], reference(None, [x[:1] for x in fixed], [x[:1] for x in grads], True)) < 1e-10

    def test_direct_calls_get_the_contract_errors(self):
        w, (a, R, t, m), grads = problem(1, 3, 4, seed=0)
        with pytest.raises(ValueError, match="solve must be 0"):
            OP(a, w, R, t, m, *grads, True, 4)
        with pytest.raises(ValueError, match=r"mean must have shape \(1, 4, 3\)"):
            OP(a, w, R, t, m[:, :3], *grads, True, 0)


class TestAutograd:
    @pytest.mark.parametrize("weights", ["none", "zeros"])
    @pytest.mark.parametrize("center", [True, False])
    def test_gradcheck_through_gpa(self, weights, center):
        seqs = gpa_sequences(1, 5, 5, seed=22, missing=0.2 if weights == "zeros" else 0.0)
        x = seqs.S.clone().requires_grad_()

        def outputs(s):
            r = procrustes.gpa(s, seqs.weights, center=center, backward="implicit", **TIGHT)
            return r.aligned, r.rotations, r.translations, r.mean

        assert gradcheck(outputs, (x,), fast_mode=True, atol=1e-6, rtol=1e-4)

    def test_double_backward_is_refused(self):
        x = gpa_sequences(2, 30, 5, seed=3).S.clone().requires_grad_()
        (grad,) = torch.autograd.grad(procrustes.gpa(x, backward="implicit").aligned.pow(3).sum(), x,
                                      create_graph=True)
        with pytest.raises(RuntimeError, match="does not support double backward"):
            grad.sum().backward()

    def test_opcheck(self):
        for F, weights, center, present in ((1, "none", True, (1, 1, 1, 1)), (4, "zeros", False, (1, 0, 0, 1)),
                                            (30, "positive", True, (0, 1, 1, 0))):
            w, fixed, grads = problem(2, F, 5, seed=F, weights=weights, center=center)
            grads = [g if keep else None for g, keep in zip(grads, present)]
            torch.library.opcheck(OP.default, (*fixed[:1], w, *fixed[1:], *grads, center, 0))


def _gradients():
    """The op's gradients for a spread of problems (run in a child process per SIMD build)."""
    out = {}
    for dtype in (F64, torch.float32):
        for F in (2, 9, 33):
            w, fixed, grads = problem(3, F, 11, seed=F, weights="zeros", dtype=dtype)
            for solve in ("dense", "structured", "iterative"):
                out[f"{dtype} {F} {solve}"] = compiled(w, fixed, grads, True, solve)[0]
    return out


def test_sse2_and_default_builds_agree_bitwise(tmp_path):
    path = tmp_path / "sse2.pt"
    code = ("import sys, torch; sys.path.insert(0, sys.argv[2]); import test_gpa_implicit_op as t; "
            "torch.save(t._gradients(), sys.argv[1])")
    env = {**os.environ, "PROCRUSTES_CPU_SIMD": "sse2", "PYTHONPATH": ROOT}
    subprocess.run([sys.executable, "-c", code, str(path), os.path.join(ROOT, "tests")], env=env, check=True,
                   timeout=300)
    baseline, default = torch.load(path), _gradients()
    for key, value in default.items():
        assert torch.equal(value, baseline[key]), key
