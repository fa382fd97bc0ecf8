"""GPA: the fused kernel against the torch loop and an independent NumPy GPA, properties,
weights, NaN isolation, edge cases, and every backward mode's gradient."""
import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.autograd import gradcheck

import procrustes
from helpers import random_rotations
from procrustes import gpa_modes, reference, reference_gpa
from procrustes.ops import gpa_step as gpa_step_op

TIGHT = dict(tol=1e-26, max_iter=3000)


def sequences(seed, B=2, F=6, P=8, deformation=0.3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(B, 1, P, 3, dtype=torch.float64, generator=g)
    S = base + deformation * torch.randn(B, F, P, 3, dtype=torch.float64, generator=g)
    R = random_rotations(B * F, seed=seed + 1).reshape(B, F, 3, 3)
    return (S @ R.mT + torch.randn(B, F, 1, 3, dtype=torch.float64, generator=g)).to(dtype)


def objective(result, S, weights=None):
    """sum_i sum_p w_ip |aligned_ip - mean_p|^2 (what GPA minimises)."""
    w = torch.ones_like(S[..., 0]) if weights is None else weights
    return (w * (result[0] - result[4][..., None, :, :]).square().sum(-1)).sum((-2, -1))


def numpy_gpa(S, iters=500):
    """Independent float64 GPA: NumPy loops, SVD via numpy.linalg, no weights."""
    X = S - S.mean(axis=1, keepdims=True)
    M = X[0].copy()
    for _ in range(iters):
        Rs = []
        for Xi in X:
            U, _, Vt = np.linalg.svd(M.T @ Xi)
            d = np.sign(np.linalg.det(U @ Vt))
            Rs.append(U @ np.diag([1.0, 1.0, d]) @ Vt)
        M = np.mean([Xi @ R.T for Xi, R in zip(X, Rs)], axis=0)
    Q = Rs[0].T
    return np.stack([Xi @ (Q @ R).T for Xi, R in zip(X, Rs)])


class TestForward:
    def test_matches_torch_loop(self):
        S = sequences(0, B=4, F=7, P=9)
        w = torch.rand(4, 7, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) + 0.2
        for kwargs in (dict(), dict(scale=True), dict(reference="mean"), dict(center=False)):
            ours = procrustes.gpa(S, w, **kwargs)
            loop = reference_gpa.gpa_loop(S, w, scale=kwargs.get("scale", False), center=kwargs.get("center", True),
                                          init_mean=kwargs.get("reference") == "mean")
            for a, b in zip(ours[:5], loop[:5]):
                torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
            assert torch.equal(ours.n_iter, loop[5]) and torch.equal(ours.converged, loop[6])

    def test_matches_independent_numpy_gpa(self):
        S = sequences(2, B=1, F=5, P=10)
        ours = procrustes.gpa(S, **TIGHT).aligned[0]
        expected = numpy_gpa((S[0] - 0).numpy())
        np.testing.assert_allclose(ours.numpy(), expected, atol=1e-9)

    def test_exact_recovery_of_rigid_sequences(self):
        shape = torch.randn(1, 1, 12, 3, dtype=torch.float64)
        R = random_rotations(10, seed=3).reshape(1, 10, 3, 3)
        S = shape @ R.mT + torch.randn(1, 10, 1, 3, dtype=torch.float64)
        result = procrustes.gpa(S)
        assert result.converged.all()
        torch.testing.assert_close(result.aligned, result.aligned[:, :1].expand_as(result.aligned), atol=1e-10, rtol=0)
        assert objective(result, S).max() < 1e-18
        # the gauge: frame 1 is not rotated, and the outputs reproduce the inputs' motion
        torch.testing.assert_close(result.rotations[:, 0], torch.eye(3, dtype=torch.float64)[None])
        recon = result.scales[..., None, None] * (S @ result.rotations.mT) + result.translations[..., None, :]
        torch.testing.assert_close(recon, result.aligned)

    @given(st.integers(0, 2**31 - 1))
    def test_invariant_to_per_frame_rotations(self, seed):
        S = sequences(seed % 10_000, B=1, F=5, P=7)
        Q = random_rotations(5, seed=seed % 997).reshape(1, 5, 3, 3)
        a = procrustes.gpa(S, **TIGHT).aligned
        b = procrustes.gpa(S @ Q.mT, **TIGHT).aligned
        gram = lambda x: x @ x.mT  # noqa: E731  (invariant to one global rotation)
        torch.testing.assert_close(gram(a - a.mean(-2, keepdim=True)), gram(b - b.mean(-2, keepdim=True)),
                                   atol=1e-8, rtol=1e-8)

    def test_objective_never_increases(self):
        S = sequences(4, B=3, F=8, P=10, deformation=0.8)
        values = []
        for k in range(1, 15):
            out = reference_gpa.gpa_loop(S, n_iter=torch.full((3,), k))
            values.append(objective(out, S))
        values = torch.stack(values)
        assert (values[1:] <= values[:-1] * (1 + 1e-12) + 1e-12).all()

    @given(st.integers(1, 4), st.integers(1, 9), st.integers(3, 15), st.booleans(), st.integers(0, 1000))
    def test_shapes_and_validity(self, B, F, P, scale, seed):
        S = sequences(seed, B=B, F=F, P=P).float()
        result = procrustes.gpa(S, scale=scale)
        assert result.aligned.shape == (B, F, P, 3) and result.rotations.shape == (B, F, 3, 3)
        assert result.mean.shape == (B, P, 3) and result.n_iter.shape == (B,)
        RtR = result.rotations.double().mT @ result.rotations.double()
        torch.testing.assert_close(RtR, torch.eye(3, dtype=torch.float64).expand_as(RtR), atol=1e-6, rtol=0)
        assert torch.isfinite(result.aligned).all()
        assert (result.n_iter >= 1).all()

    def test_leading_batch_dims_and_layer(self):
        S = sequences(5, B=6, F=4, P=7).reshape(2, 3, 4, 7, 3)
        layer = procrustes.GPALayer()
        aligned = layer(S)
        assert aligned.shape == S.shape
        torch.testing.assert_close(aligned[1, 2], procrustes.gpa(S[1, 2]).aligned)
        assert layer.result(S).n_iter.shape == (2, 3)

    def test_max_iter_is_reported(self):
        S = sequences(6, B=2, F=6, P=8, deformation=1.0)
        result = procrustes.gpa(S, tol=0.0, max_iter=3)
        assert (result.n_iter == 3).all() and not result.converged.any()


class TestWeightsAndBadValues:
    def test_zero_weight_point_is_ignored(self):
        S = sequences(7, B=1, F=5, P=9)
        w = torch.ones(1, 5, 9, dtype=torch.float64)
        w[0, 2, 4] = 0.0
        garbage = S.clone()
        garbage[0, 2, 4] = torch.tensor([1e3, -2e3, 5e2], dtype=torch.float64)
        a, b = procrustes.gpa(S, w), procrustes.gpa(garbage, w)
        for x, y in ((a.rotations, b.rotations), (a.mean, b.mean)):
            torch.testing.assert_close(x, y, atol=1e-12, rtol=0)

    def test_point_absent_everywhere_equals_deletion(self):
        S = sequences(8, B=1, F=5, P=9)
        w = torch.ones(1, 5, 9, dtype=torch.float64)
        w[..., 3] = 0.0
        keep = [p for p in range(9) if p != 3]
        a, b = procrustes.gpa(S, w, **TIGHT), procrustes.gpa(S[:, :, keep], **TIGHT)
        torch.testing.assert_close(a.rotations, b.rotations, atol=1e-10, rtol=0)
        torch.testing.assert_close(a.aligned[:, :, keep], b.aligned, atol=1e-10, rtol=0)

    @pytest.mark.parametrize("backward", list(gpa_modes.MODES))
    def test_nan_sequence_is_isolated(self, backward):
        S = sequences(9, B=3, F=5, P=7)
        S[1, 2, 3, 0] = float("nan")
        x = S.clone().requires_grad_()
        result = procrustes.gpa(x, backward=backward)
        assert not result.converged[1] and result.converged[[0, 2]].all()
        assert torch.isnan(result.aligned[1]).all()
        clean = procrustes.gpa(S[[0, 2]])
        torch.testing.assert_close(result.aligned[[0, 2]], clean.aligned, atol=1e-12, rtol=0)
        (grad,) = torch.autograd.grad(result.aligned[[0, 2]].square().sum(), x)
        assert torch.isfinite(grad[[0, 2]]).all()
        xc = S[[0, 2]].clone().requires_grad_()
        (grad_clean,) = torch.autograd.grad(procrustes.gpa(xc, backward=backward).aligned.square().sum(), xc)
        torch.testing.assert_close(grad[[0, 2]], grad_clean, atol=1e-10, rtol=1e-10)

    def test_bad_arguments(self):
        S = sequences(0)
        with pytest.raises(ValueError, match=r"S must have shape \(\.\.\., F, P, D\) with D >= 2"):
            procrustes.gpa(S[..., :1])
        with pytest.raises(ValueError, match=r"P >= D points \(D=4\)"):
            procrustes.gpa(torch.randn(2, 5, 3, 4, dtype=torch.float64))
        with pytest.raises(NotImplementedError,
                           match="derived for 3-D points only; for D=2 use one of one_step, unroll, implicit"):
            procrustes.gpa(S[..., :2], backward="prn")
        with pytest.raises(TypeError, match="weights must be a floating-point tensor or a boolean mask"):
            procrustes.gpa(S, torch.ones(2, 6, 8, dtype=torch.int64))
        with pytest.raises(ValueError, match="backward must be one of"):
            procrustes.gpa(S, backward="prn-typo")
        with pytest.raises(ValueError, match="reference must be one of"):
            procrustes.gpa(S, reference="last")
        with pytest.raises(ValueError, match="max_iter must be an int >= 1"):
            procrustes.gpa(S, max_iter=0)
        with pytest.raises(ValueError, match=r"weights must have shape \(\.\.\., F, P\)"):
            procrustes.gpa(S, torch.ones(2, 6, 7, dtype=torch.float64))
        with pytest.raises(TypeError, match="S must be a floating-point tensor"):
            procrustes.gpa(S.long())
        with pytest.raises(ValueError, match="weights must be non-negative"):
            procrustes.gpa(S, -torch.ones(2, 6, 8, dtype=torch.float64))
        with pytest.raises(ValueError, match="implicit.*scale=False"):
            procrustes.GPALayer(backward="implicit", scale=True)


class TestEdgeCases:
    def test_single_frame(self):
        S = sequences(10, B=2, F=1, P=6)
        for backward in gpa_modes.MODES:
            x = S.clone().requires_grad_()
            result = procrustes.gpa(x, backward=backward)
            torch.testing.assert_close(result.rotations, torch.eye(3, dtype=torch.float64).expand(2, 1, 3, 3))
            torch.testing.assert_close(result.aligned, S - S.mean(-2, keepdim=True))
            (grad,) = torch.autograd.grad(result.aligned.sum(), x)
            assert torch.isfinite(grad).all()

    def test_identical_frames(self):
        S = sequences(11, B=1, F=1, P=6).expand(1, 5, 6, 3).contiguous()
        result = procrustes.gpa(S)
        assert result.converged.all()
        torch.testing.assert_close(result.rotations, torch.eye(3, dtype=torch.float64).expand(1, 5, 3, 3))

    @pytest.mark.parametrize("backward", list(gpa_modes.MODES))
    def test_all_zero_and_collinear_frames_have_finite_gradients(self, backward):
        S = sequences(12, B=2, F=5, P=6)
        S[0, 1] = 0.0  # an all-zero frame
        t = torch.linspace(-1, 1, 6, dtype=torch.float64)[:, None]
        line = t * torch.tensor([[1.0, 2.0, -0.5]], dtype=torch.float64)
        S[1] = line @ random_rotations(5, seed=4).mT  # every frame collinear
        x = S.clone().requires_grad_()
        result = procrustes.gpa(x, backward=backward)
        assert torch.isfinite(result.aligned).all()
        (grad,) = torch.autograd.grad((result.aligned * torch.randn_like(S)).sum(), x)
        assert torch.isfinite(grad).all()


def _nuclear(aligned):
    B, F, P, _ = aligned.shape
    return torch.linalg.matrix_norm(aligned.reshape(B, F, 3 * P), ord="nuc").sum()


def _central_differences(fn, S, eps=1e-6, every=5):
    flat = S.reshape(-1)
    idx = torch.arange(0, flat.numel(), every)
    out = torch.empty(len(idx), dtype=S.dtype)
    for n, k in enumerate(idx):
        e = torch.zeros_like(flat)
        e[k] = eps
        out[n] = (fn((flat + e).reshape(S.shape)) - fn((flat - e).reshape(S.shape))) / (2 * eps)
    return idx, out


class TestGradients:
    @pytest.mark.parametrize("loss", ["nuclear", "linear"])
    def test_implicit_matches_finite_differences(self, loss):
        """Exact for any loss, since the implicit system uses the output gauge (omega_1 = 0)."""
        S = sequences(13, B=2, F=5, P=6)
        G = torch.randn_like(S)
        lf = _nuclear if loss == "nuclear" else (lambda a: (a * G).sum())
        x = S.clone().requires_grad_()
        (grad,) = torch.autograd.grad(lf(procrustes.gpa(x, backward="implicit", **TIGHT).aligned), x)
        idx, fd = _central_differences(lambda s: lf(procrustes.gpa(s, **TIGHT).aligned), S)
        ours = grad.reshape(-1)[idx]
        assert (ours - fd).norm() <= 1e-6 * fd.norm()

    def test_implicit_gradients_of_rotations_translations_and_mean(self):
        S = sequences(14, B=1, F=4, P=6)
        g = torch.Generator().manual_seed(0)
        GR, Gt, Gm = (torch.randn(*shape, dtype=torch.float64, generator=g) for shape in ((1, 4, 3, 3), (1, 4, 3), (1, 6, 3)))

        def lf(r):
            return (r.rotations * GR).sum() + (r.translations * Gt).sum() + (r.mean * Gm).sum()

        x = S.clone().requires_grad_()
        (grad,) = torch.autograd.grad(lf(procrustes.gpa(x, backward="implicit", **TIGHT)), x)
        idx, fd = _central_differences(lambda s: lf(procrustes.gpa(s, **TIGHT)), S, every=3)
        assert (grad.reshape(-1)[idx] - fd).norm() <= 1e-6 * fd.norm()

    def test_unroll_equals_autograd_through_the_reference_loop(self):
        """Same iteration count, an independent polar (autograd through torch.linalg.svd)."""
        S = sequences(15, B=2, F=5, P=7)
        x = S.clone().requires_grad_()
        result = procrustes.gpa(x, backward="unroll")
        (ours,) = torch.autograd.grad(_nuclear(result.aligned), x)

        def svd_polar(C):
            return reference.special_procrustes_svd(C.reshape(-1, 3, 3))[0].reshape(C.shape)

        y = S.clone().requires_grad_()
        loop = reference_gpa.gpa_loop(y, n_iter=result.n_iter, polar=svd_polar)
        (expected,) = torch.autograd.grad(_nuclear(loop[0]), y)
        torch.testing.assert_close(ours, expected, atol=1e-8, rtol=1e-8)

    def test_gradcheck_unroll_and_implicit(self):
        S = sequences(16, B=1, F=3, P=5).requires_grad_()
        assert gradcheck(lambda s: procrustes.gpa(s, tol=0.0, max_iter=4, backward="unroll").aligned, (S,),
                         fast_mode=True)
        assert gradcheck(lambda s: procrustes.gpa(s, backward="implicit", **TIGHT).aligned, (S,), fast_mode=True,
                         atol=1e-6, rtol=1e-4)

    def test_gradcheck_unroll_slow_mode_with_weights_and_scale(self):
        S = sequences(17, B=1, F=3, P=4).requires_grad_()
        w = (torch.rand(1, 3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) + 0.5).requires_grad_()
        assert gradcheck(lambda s, ws: procrustes.gpa(s, ws, tol=0.0, max_iter=3, scale=True, backward="unroll").aligned,
                         (S, w))

    def test_one_step_is_one_procrustes_step_against_the_detached_mean(self):
        S = sequences(18, B=1, F=4, P=6)
        mean = procrustes.gpa(S).mean.detach()

        def step(s):
            X = s - s.mean(-2, keepdim=True)
            R = procrustes.special_procrustes(torch.einsum("bpi,bfpj->bfij", mean, X))
            return X @ R.mT

        x = S.clone().requires_grad_()
        G = torch.randn_like(S)
        (ours,) = torch.autograd.grad((procrustes.gpa(x).aligned * G).sum(), x)
        y = S.clone().requires_grad_()
        (expected,) = torch.autograd.grad((step(y) * G).sum(), y)
        torch.testing.assert_close(ours, expected, atol=1e-10, rtol=1e-10)
        assert gradcheck(step, (S.clone().requires_grad_(),), fast_mode=True)

    def test_one_step_close_to_exact_for_near_rigid_sequences(self):
        S = sequences(19, B=1, F=8, P=10, deformation=0.05)
        grads = []
        for mode in ("one_step", "implicit"):
            x = S.clone().requires_grad_()
            (g,) = torch.autograd.grad(_nuclear(procrustes.gpa(x, backward=mode, **TIGHT).aligned), x)
            grads.append(g.reshape(-1))
        cosine = grads[0] @ grads[1] / (grads[0].norm() * grads[1].norm())
        assert cosine > 0.99


class TestRegistration:
    def test_opcheck(self):
        S = sequences(20, B=2, F=4, P=6)
        w = torch.rand(2, 4, 6, dtype=torch.float64) + 0.1
        for args in ((S, None, 1e-8, 50, False, True, False), (S.float(), w.float(), 1e-6, 20, True, True, True)):
            torch.library.opcheck(torch.ops.procrustes.gpa, args)

    def test_compile_fullgraph_one_step(self):
        torch._dynamo.reset()
        layer = procrustes.GPALayer()
        compiled = torch.compile(layer, fullgraph=True, backend="aot_eager")
        S = sequences(21, B=3, F=5, P=6).float()
        x = S.clone().requires_grad_()
        y = S.clone().requires_grad_()
        a, b = compiled(x), layer(y)
        torch.testing.assert_close(a, b)
        (ga,) = torch.autograd.grad(a.square().sum(), x)
        (gb,) = torch.autograd.grad(b.square().sum(), y)
        torch.testing.assert_close(ga, gb, atol=1e-5, rtol=1e-5)


class TestGpaStepOp:
    """The fused one-step op against its torch twin and the composite formulation."""

    def _inputs(self, seed=40, weighted=True):
        S = sequences(seed, B=2, F=5, P=7)
        mean = procrustes.gpa(S).mean
        w = torch.rand(2, 5, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) + 0.2
        return S, (w if weighted else None), mean

    @pytest.mark.parametrize("weighted", [False, True])
    def test_forward_and_backward_match_torch_twin(self, weighted):
        S, w, mean = self._inputs(weighted=weighted)
        aligned, R, t, factors = torch.ops.procrustes.gpa_step(S, w, mean)
        ref = gpa_step_op.reference_kernel(S, w, mean)
        for a, b in zip((aligned, R, t), ref[:3]):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
        g = torch.Generator().manual_seed(1)
        grads = (torch.randn(2, 5, 7, 3, dtype=torch.float64, generator=g),
                 torch.randn(2, 5, 3, 3, dtype=torch.float64, generator=g), torch.randn(2, 5, 3, dtype=torch.float64, generator=g))
        kernel = torch.ops.procrustes.gpa_step_backward(*grads, S, w, mean, R, factors)
        twin = gpa_step_op.reference_backward_kernel(*grads, S, w, mean, R, factors)
        Sg = S.clone().requires_grad_()
        wg = None if w is None else w.clone().requires_grad_()
        outs = gpa_step_op.gpa_step_composite(Sg, wg, mean)
        composite = torch.autograd.grad(outs, (Sg,) + ((wg,) if w is not None else ()), grads)
        for k, (a, b) in enumerate(zip(kernel, twin)):
            if w is None and k == 1:
                continue
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
            torch.testing.assert_close(a, composite[k], atol=1e-8, rtol=1e-8)

    def test_gradcheck_and_gradgradcheck(self):
        S, w, mean = self._inputs(seed=41)
        S, w = S[:1, :3].requires_grad_(), w[:1, :3].requires_grad_()
        mean = mean[:1]

        def fn(s, ws):
            return torch.ops.procrustes.gpa_step(s, ws, mean)[:3]

        assert gradcheck(fn, (S, w), fast_mode=True)
        assert torch.autograd.gradgradcheck(fn, (S, w), fast_mode=True)

    def test_opcheck(self):
        S, w, mean = self._inputs(seed=42)
        torch.library.opcheck(torch.ops.procrustes.gpa_step, (S, w, mean))
        torch.library.opcheck(torch.ops.procrustes.gpa_step, (S.float().requires_grad_(), None, mean.float()))
