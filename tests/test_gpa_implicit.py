"""The implicit backward's structured (Woodbury) and iterative (conjugate gradients) solves against
the dense reference solve, finite differences, degenerate inputs, the dense fallback and NaN
isolation (docs/gpa.md, "implicit")."""
import pytest
import torch
from torch.autograd import gradcheck

import procrustes
from helpers import gpa_sequences, random_rotations
from procrustes import gpa_implicit as gi
from procrustes.reference import _safe_reciprocal

TIGHT = dict(tol=1e-26, max_iter=3000)
F64 = torch.float64


@pytest.fixture
def method(request, monkeypatch):
    """Runs the test with gpa()'s implicit backward forced to one solve."""
    monkeypatch.setattr(gi, "SOLVE_METHOD", request.param)
    return request.param


both_methods = pytest.mark.parametrize("method", ["dense", "structured", "iterative"], indirect=True)
# The solves that vouch for each item (or leave it to the dense solve).
FAST_SOLVES = {"structured": gi.structured_solve, "iterative": gi.iterative_solve}
fast_solves = pytest.mark.parametrize("solve", list(FAST_SOLVES))


def converged(B, F, P, seed, *, weights="none", center=True, deformation=0.3, tol=1e-26):
    """A GPA problem at its (tightly) converged fixed point: (S, w, result)."""
    seqs = gpa_sequences(B, F, P, seed=seed, deformation=deformation, weights=weights == "positive",
                         missing=0.25 if weights == "zeros" else 0.0)
    result = procrustes.gpa(seqs.S, seqs.weights, tol=tol, max_iter=3000, center=center)
    return seqs.S, seqs.weights, result


def system_inputs(result, w, seed=0):
    """(a, m, w, W_point, u) for solve_gauge_reduced from a GPA result, with a random right-hand side."""
    return fixed_point_inputs(result.aligned, result.mean, w, seed)


def fixed_point_inputs(a, m, w, seed=0):
    B, F, P, _ = a.shape
    W_point = (torch.ones(B, F, P, dtype=F64) if w is None else w).sum(-2)
    u = torch.randn(B, F - 1, 3, dtype=F64, generator=torch.Generator().manual_seed(seed))
    return a, m, w, W_point, u


def dense_reference(a, m, w, W_point, u):
    """The assembled (3F-3)^2 system and its Cholesky solve, item by item."""
    B, F, P, _ = a.shape
    weights = torch.ones(B, F, P, dtype=a.dtype) if w is None else w
    H = gi.negated_gauge_reduced_system(a, m, weights, _safe_reciprocal(W_point))
    return gi._dense_solve(H, u.reshape(B, -1)).view(B, F - 1, 3)


def relative(x, y):
    return ((x - y).flatten(1).norm(dim=-1) / y.flatten(1).norm(dim=-1)).max().item()


def degenerate_batch():
    """Sequence 0 has an all-zero frame, 1 is entirely collinear, 2 has one collinear frame, 3 two
    nearly collinear frames (1e-6 off the line)."""
    g = torch.Generator().manual_seed(12)
    S = gpa_sequences(4, 9, 6, seed=12).S.clone()
    t = torch.linspace(-1, 1, 6, dtype=F64)[:, None]
    S[0, 1] = 0.0
    S[1] = (t * torch.tensor([[1.0, 2.0, -0.5]], dtype=F64)) @ random_rotations(9, seed=4).mT
    S[2, 3] = t * torch.tensor([[0.0, 1.0, 0.0]], dtype=F64)
    S[3, 2:4] = t * torch.tensor([[0.0, 1.0, 0.0]], dtype=F64) + 1e-6 * torch.randn(6, 3, dtype=F64, generator=g)
    return S


@fast_solves
class TestFastSolves:
    @pytest.mark.parametrize("F, P", [(2, 4), (3, 5), (8, 17), (33, 17), (64, 6), (12, 40)])
    @pytest.mark.parametrize("weights", ["none", "positive", "zeros"])
    @pytest.mark.parametrize("center", [True, False])
    def test_matches_the_dense_solve(self, solve, F, P, weights, center, monkeypatch):
        _, w, result = converged(3, F, P, seed=F * P, weights=weights, center=center)
        inputs = system_inputs(result, w)
        monkeypatch.setattr(gi, "BACKWARD_ERROR", 1e-14)  # 100x below the shipped bound
        lam, ok = FAST_SOLVES[solve](*inputs)
        assert ok.all()  # well-posed fixed points: no item needs the fallback
        assert relative(lam, dense_reference(*inputs)) < 1e-10

    def test_matches_the_dense_solve_at_a_loose_tolerance(self, solve):
        """The default tol=1e-8 leaves the fixed point slightly off stationarity (D_i not exactly
        symmetric): every solve refines against the same unsymmetrised system."""
        _, w, result = converged(4, 20, 9, seed=3, deformation=1.0, tol=1e-8)
        inputs = system_inputs(result, w)
        lam, ok = FAST_SOLVES[solve](*inputs)
        assert ok.all() and relative(lam, dense_reference(*inputs)) < 1e-10

    def test_degenerate_frames_stay_finite_and_agree(self, solve, monkeypatch):
        """Collinear or zero frames: a rotation about the line is undetermined and only the
        damping bounds it; the fast solves keep the dense solve's damping exactly (the
        undetermined components are ~1e6 here, so agreement is limited by their conditioning)."""
        result = procrustes.gpa(degenerate_batch(), **TIGHT)
        inputs = system_inputs(result, None)
        monkeypatch.setattr(gi, "BACKWARD_ERROR", 1e-14)
        lam, ok = FAST_SOLVES[solve](*inputs)
        assert ok.all() and torch.isfinite(lam).all()
        assert relative(lam, dense_reference(*inputs)) < 1e-6

    def test_strongly_deforming_and_unrelated_shapes(self, solve):
        """Far from the benchmark's mild deformation: frames of unrelated random shapes (the
        iterative solve's slowest case measured, some 60 steps) and heavy deformation with
        missing points still give the dense answer, with no item left to the fallback."""
        S = gpa_sequences(3, 96, 17, seed=21, deformation=1.0, shared_shape=False).S
        result = procrustes.gpa(S, **TIGHT)
        inputs = system_inputs(result, None)
        lam, ok = FAST_SOLVES[solve](*inputs)
        assert ok.all() and relative(lam, dense_reference(*inputs)) < 1e-9
        _, w, result = converged(3, 40, 12, seed=22, weights="zeros", deformation=3.0)
        inputs = system_inputs(result, w)
        lam, ok = FAST_SOLVES[solve](*inputs)
        assert ok.all() and relative(lam, dense_reference(*inputs)) < 1e-9

    def test_items_it_cannot_vouch_for_are_solved_densely(self, solve):
        """Points that are not a fixed point (random a, m; one GPA iteration of a strongly
        deforming sequence) make the system indefinite: the structured solve gives up on exactly
        those items (where the dense Cholesky fails too); the iterative one gives up on those
        where its steps meet negative curvature or do not converge, and any it vouches for is the
        dense answer. Items given up on get exactly the dense answer, the others are untouched."""
        g = torch.Generator().manual_seed(3)
        _, _, good = converged(3, 7, 5, seed=5)
        early = procrustes.gpa(gpa_sequences(2, 7, 5, seed=7, deformation=2.0).S, tol=0.0, max_iter=1)
        a = torch.cat((good.aligned, early.aligned, torch.randn(2, 7, 5, 3, dtype=F64, generator=g)))
        m = torch.cat((good.mean, early.mean, torch.randn(2, 5, 3, dtype=F64, generator=g)))
        inputs = fixed_point_inputs(a, m, None)
        fast, ok = FAST_SOLVES[solve](*inputs)
        H = gi.negated_gauge_reduced_system(a, m, torch.ones(7, 7, 5, dtype=F64), 1 / inputs[3])
        definite = torch.linalg.cholesky_ex(H)[1] == 0
        assert definite.tolist() == [True] * 3 + [False] * 4
        dense = dense_reference(*inputs)
        if solve == "structured":
            assert ok.tolist() == definite.tolist()
        else:
            assert ok[:3].all() and not ok.all()
            assert relative(fast[ok], dense[ok]) < 1e-8
        lam = gi.solve_gauge_reduced(*inputs, method=solve)
        assert torch.equal(lam[~ok], dense[~ok])
        alone = gi.solve_gauge_reduced(*(x[:3] if x is not None else x for x in inputs), method=solve)
        assert torch.equal(lam[:3], alone)

    def test_non_finite_item_is_isolated(self, solve):
        _, _, result = converged(4, 24, 7, seed=8)
        a, m, w, W_point, u = system_inputs(result, None)
        clean = gi.solve_gauge_reduced(a, m, w, W_point, u, method=solve)
        a = a.clone()
        a[1, 5, 2, 0] = float("nan")
        u = u.clone()
        u[2, 3, 1] = float("inf")
        lam = gi.solve_gauge_reduced(a, m, w, W_point, u, method=solve)
        assert not torch.isfinite(lam[1]).all() and not torch.isfinite(lam[2]).all()
        torch.testing.assert_close(lam[[0, 3]], clean[[0, 3]], rtol=0, atol=0)



class TestStructuredSolve:
    def test_batch_chunks_change_nothing(self, monkeypatch):
        """The structured solve runs in batch chunks (cache); chunks of 8 give the unchunked answer,
        with a NaN item in one chunk and an indefinite one in another."""
        _, _, result = converged(20, 12, 6, seed=9)
        a, m, w, W_point, u = system_inputs(result, None)
        a = a.clone()
        a[3, 4, 1, 2] = float("nan")
        a[13] = torch.randn(12, 6, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
        whole = gi.solve_gauge_reduced(a, m, w, W_point, u, method="structured")
        monkeypatch.setattr(gi, "STRUCTURED_CHUNK_BYTES", 1)  # the minimum chunk, 8 sequences
        chunked = gi.solve_gauge_reduced(a, m, w, W_point, u, method="structured")
        torch.testing.assert_close(chunked, whole, rtol=1e-12, atol=0, equal_nan=True)
        assert torch.isfinite(whole[[i for i in range(20) if i != 3]]).all()

    def test_the_rule(self):
        """The iterative solve wherever there is a system (docs/gpa.md); a named solve as named."""
        assert gi.solve_method(2, 17, "auto", 256) == gi.solve_method(128, 100, "auto", 1) == "iterative"
        assert gi.solve_method(1, 17, "auto", 256) == "dense"  # no system: nothing to iterate on
        assert gi.solve_method(8, 17, "structured", 256) == "structured"
        assert gi.solve_method(128, 17, "dense", 256) == "dense"
        with pytest.raises(ValueError, match="method must be"):
            gi.solve_gauge_reduced(*system_inputs(converged(1, 3, 4, seed=0)[2], None), method="woodbury")


def _all_outputs_loss(seed, F, P):
    g = torch.Generator().manual_seed(seed)
    G = [torch.randn(*shape, dtype=F64, generator=g) for shape in ((F, P, 3), (F, 3, 3), (F, 3), (P, 3))]

    def loss(r):
        return sum((x * y).sum() for x, y in zip((r.aligned, r.rotations, r.translations, r.mean), G))

    return loss


class TestGradients:
    @pytest.mark.parametrize("weights", ["none", "zeros"])
    @pytest.mark.parametrize("center", [True, False])
    def test_every_solve_gives_the_same_gradient(self, weights, center, monkeypatch):
        S, w, _ = converged(3, 40, 9, seed=21, weights=weights, center=center)
        loss = _all_outputs_loss(0, 40, 9)
        grads = {}
        for name in ("dense", "structured", "iterative"):
            monkeypatch.setattr(gi, "SOLVE_METHOD", name)
            x = S.clone().requires_grad_()
            result = procrustes.gpa(x, w, center=center, backward="implicit", **TIGHT)
            (grads[name],) = torch.autograd.grad(loss(result), x)
        for name in ("structured", "iterative"):
            assert (grads[name] - grads["dense"]).norm() <= 1e-10 * grads["dense"].norm()

    @both_methods
    @pytest.mark.parametrize("weights", ["none", "zeros"])
    @pytest.mark.parametrize("center", [True, False])
    def test_gradcheck(self, method, weights, center):
        S, w, _ = converged(1, 4, 5, seed=22, weights=weights, center=center)
        S = S.clone().requires_grad_()

        def outputs(s):
            r = procrustes.gpa(s, w, center=center, backward="implicit", **TIGHT)
            return r.aligned, r.rotations, r.translations, r.mean

        assert gradcheck(outputs, (S,), fast_mode=True, atol=1e-6, rtol=1e-4)

    @both_methods
    def test_matches_finite_differences_of_the_converged_outputs(self, method):
        S, _, _ = converged(2, 6, 5, seed=23)
        loss = _all_outputs_loss(1, 6, 5)
        x = S.clone().requires_grad_()
        (grad,) = torch.autograd.grad(loss(procrustes.gpa(x, backward="implicit", **TIGHT)), x)
        flat, eps = S.reshape(-1), 1e-6
        for k in range(0, flat.numel(), 7):
            e = torch.zeros_like(flat)
            e[k] = eps
            fd = (loss(procrustes.gpa((flat + e).view_as(S), **TIGHT))
                  - loss(procrustes.gpa((flat - e).view_as(S), **TIGHT))) / (2 * eps)
            assert abs(grad.reshape(-1)[k] - fd) <= 1e-6 * grad.norm()

    @both_methods
    def test_degenerate_inputs_have_finite_gradients(self, method):
        x = degenerate_batch().requires_grad_()
        result = procrustes.gpa(x, backward="implicit")
        (grad,) = torch.autograd.grad(_all_outputs_loss(2, 9, 6)(result), x)
        assert torch.isfinite(grad).all()

    @both_methods
    def test_nan_sequence_leaves_the_others_untouched(self, method):
        S, _, _ = converged(3, 36, 6, seed=24)
        S[1, 2, 3, 0] = float("nan")
        x = S.clone().requires_grad_()
        (grad,) = torch.autograd.grad(procrustes.gpa(x, backward="implicit").aligned[[0, 2]].pow(3).sum(), x)
        xc = S[[0, 2]].clone().requires_grad_()
        (clean,) = torch.autograd.grad(procrustes.gpa(xc, backward="implicit").aligned.pow(3).sum(), xc)
        torch.testing.assert_close(grad[[0, 2]], clean, rtol=1e-12, atol=1e-12)

    def test_float32_inputs_are_solved_in_float64(self, monkeypatch):
        """The torch code's solve (the compiled op computes everything in float64 anyway)."""
        monkeypatch.setattr(gi, "SOLVE_METHOD", "torch")
        seen = []
        solve = gi.solve_gauge_reduced

        def recording(a, m, w, W_point, u, method):  # the solve computes in u's dtype
            seen.append({m.dtype, W_point.dtype, u.dtype})
            lam = solve(a, m, w, W_point, u, method)
            seen.append({lam.dtype})
            return lam

        monkeypatch.setattr(gi, "solve_gauge_reduced", recording)
        x = converged(2, 40, 8, seed=25)[0].float().requires_grad_()
        (grad,) = torch.autograd.grad(_all_outputs_loss(3, 40, 8)(procrustes.gpa(x, backward="implicit")), x)
        assert seen == [{F64}, {F64}] and grad.dtype == torch.float32 and torch.isfinite(grad).all()
