"""special_procrustes, kabsch and gpa for points of any dimension D >= 2 (D = 3 runs the compiled
ops, every other D the torch path of procrustes.polar_nd / kabsch_nd / reference_gpa): against
LAPACK and scipy, the same derivative guarantees as 3-D (gradcheck, gradgradcheck, forward
mode, torch.func, finite on degenerate input), masks and NaN isolation (docs/derivations.md,
section 6)."""
import numpy as np
import pytest
import scipy.linalg
import torch
import torch.func as tf
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck, gradgradcheck

import procrustes
from procrustes.polar_nd import special_procrustes_nd

F64 = torch.float64
DIMS = [2, 4, 6, 10]


def lapack_polar(M, allow_reflection=False):
    """R = U diag(1, ..., d) V^T by numpy's LAPACK SVD, item by item."""
    out = []
    for m in M.reshape(-1, *M.shape[-2:]).numpy():
        U, _, Vh = np.linalg.svd(m)
        if not allow_reflection and np.linalg.det(U @ Vh) < 0:
            U[:, -1] *= -1
        out.append(U @ Vh)
    return torch.from_numpy(np.stack(out)).reshape(M.shape)


def identity(D, *batch):
    return torch.eye(D, dtype=F64).expand(*batch, D, D)


class TestSpecialProcrustes:
    @pytest.mark.parametrize("D", DIMS)
    @pytest.mark.parametrize("allow_reflection", [False, True])
    def test_matches_lapack(self, D, allow_reflection):
        M = torch.randn(50, D, D, dtype=F64, generator=torch.Generator().manual_seed(D))
        R = procrustes.special_procrustes(M, allow_reflection=allow_reflection)
        torch.testing.assert_close(R, lapack_polar(M, allow_reflection), rtol=0, atol=1e-12)
        torch.testing.assert_close(R.mT @ R, identity(D, 50), rtol=0, atol=1e-14)
        if not allow_reflection:
            torch.testing.assert_close(torch.linalg.det(R), torch.ones(50, dtype=F64), rtol=0, atol=1e-13)

    @settings(max_examples=40, deadline=None)
    @given(st.floats(-np.pi, np.pi), st.floats(1e-3, 1e3), st.floats(0, 1e3), st.booleans())
    def test_2d_closed_form_is_exact(self, theta, s1, s2, flip):
        """M = rot(theta) diag(sigma1, +-s2): the nearest rotation is rot(theta) whenever
        sigma1 > s2 (for det M < 0 too); the closed form gives it to rounding relative to the
        conditioning kappa = |M| / (sigma'_1 + sigma'_2) (the hypotenuse cancels), with no SVD."""
        c, s = np.cos(theta), np.sin(theta)
        Rt = torch.tensor([[c, -s], [s, c]], dtype=F64)
        sigma1, sigma2 = s1 + s2 + 1e-3, -s2 if flip else s2
        M = Rt @ torch.diag(torch.tensor([sigma1, sigma2], dtype=F64))
        kappa = (sigma1 + s2) / (sigma1 + sigma2)
        torch.testing.assert_close(procrustes.special_procrustes(M), Rt, rtol=0, atol=2e-16 * (1 + kappa) * 4)

    @pytest.mark.parametrize("D", [2, 5])
    @pytest.mark.parametrize("scale", [1e-300, 1e-150, 1e150, 1e300])
    def test_any_float64_magnitude(self, D, scale):
        M = torch.randn(8, D, D, dtype=F64, generator=torch.Generator().manual_seed(1))
        x = (M * scale).requires_grad_()
        G = torch.randn(8, D, D, dtype=F64, generator=torch.Generator().manual_seed(2))
        (g,) = torch.autograd.grad((procrustes.special_procrustes(x) * G).sum(), x)
        Mg = M.clone().requires_grad_()
        (g1,) = torch.autograd.grad((procrustes.special_procrustes(Mg) * G).sum(), Mg)
        torch.testing.assert_close(procrustes.special_procrustes(x.detach()), procrustes.special_procrustes(M),
                                   rtol=0, atol=1e-14)
        torch.testing.assert_close(g * scale, g1, rtol=1e-12, atol=1e-12)

    @pytest.mark.parametrize("D", [2, 4])
    def test_gradcheck_gradgradcheck_forward_ad(self, D):
        M = torch.randn(3, D, D, dtype=F64, generator=torch.Generator().manual_seed(3)).requires_grad_()
        f = procrustes.special_procrustes
        assert gradcheck(f, (M,))
        assert gradgradcheck(f, (M,))
        assert gradcheck(f, (M,), check_forward_ad=True, check_backward_ad=False, check_undefined_grad=False,
                         check_batched_grad=False)

    @pytest.mark.parametrize("D", [2, 4])
    def test_torch_func_transforms(self, D):
        M = torch.randn(D, D, dtype=F64, generator=torch.Generator().manual_seed(4))
        f = procrustes.special_procrustes
        J = tf.jacrev(f)(M)
        torch.testing.assert_close(tf.jacfwd(f)(M), J, rtol=1e-10, atol=1e-12)
        eps = 1e-6
        E = torch.zeros(D, D, dtype=F64)
        E[0, 1] = eps
        torch.testing.assert_close((f(M + E) - f(M - E)) / (2 * eps), J[..., 0, 1], rtol=1e-6, atol=1e-8)
        H = tf.hessian(lambda m: f(m)[0].sum())(M)
        assert H.shape == (D, D, D, D) and torch.isfinite(H).all()
        torch.testing.assert_close(tf.jacrev(tf.jacrev(lambda m: f(m)[0].sum()))(M), H, rtol=1e-9, atol=1e-10)
        batch = torch.randn(5, D, D, dtype=F64, generator=torch.Generator().manual_seed(5))
        torch.testing.assert_close(tf.vmap(f)(batch), f(batch))
        with pytest.raises(NotImplementedError, match="forward-mode over forward-mode"):
            tf.jacfwd(tf.jacfwd(lambda m: f(m)[0, 0]))(M)

    def test_the_torch_path_at_d3_matches_the_compiled_op(self):
        """polar_nd is the plain-PyTorch reference for any D: at D = 3 it matches the compiled
        op's value and gradient."""
        M = torch.randn(20, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(6)).requires_grad_()
        G = torch.randn(20, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(7))
        R1, R2 = procrustes.special_procrustes(M), special_procrustes_nd(M)
        torch.testing.assert_close(R2, R1, rtol=0, atol=1e-13)
        (g1,) = torch.autograd.grad((R1 * G).sum(), M)
        (g2,) = torch.autograd.grad((R2 * G).sum(), M)
        torch.testing.assert_close(g2, g1, rtol=1e-10, atol=1e-10)

    @pytest.mark.parametrize("D", [2, 4])
    def test_degenerate_input_has_finite_gradients(self, D):
        rank1 = torch.outer(torch.arange(1.0, D + 1, dtype=F64), torch.ones(D, dtype=F64))
        for M in (torch.zeros(D, D, dtype=F64), identity(D).clone(), rank1):
            x = M.clone().requires_grad_()
            R = procrustes.special_procrustes(x)
            (g,) = torch.autograd.grad(R.sum(), x)
            assert torch.isfinite(R).all() and torch.isfinite(g).all()
            torch.testing.assert_close(R.mT @ R, identity(D), rtol=0, atol=1e-14)
        torch.testing.assert_close(procrustes.special_procrustes(torch.zeros(D, D, dtype=F64)), identity(D))

    @pytest.mark.parametrize("D", [2, 4])
    def test_nan_item_is_isolated(self, D):
        M = torch.randn(4, D, D, dtype=F64, generator=torch.Generator().manual_seed(8))
        M[2, 0, 0] = float("nan")
        x = M.clone().requires_grad_()
        R = procrustes.special_procrustes(x)
        (g,) = torch.autograd.grad(R.nansum(), x)
        assert torch.isnan(R[2]).all() and torch.isfinite(R[[0, 1, 3]]).all()
        assert torch.isfinite(g[[0, 1, 3]]).all()

    def test_float32_in_float32_out(self):
        M = torch.randn(6, 2, 2)
        R = procrustes.special_procrustes(M)
        assert R.dtype == torch.float32
        torch.testing.assert_close(R.double(), procrustes.special_procrustes(M.double()), rtol=0, atol=1e-6)


def rigid_problem(B, P, D, seed, noise=0.0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(B, P, D, dtype=F64, generator=g)
    R = procrustes.special_procrustes(torch.randn(B, D, D, dtype=F64, generator=g))
    t = torch.randn(B, D, dtype=F64, generator=g)
    Y = X @ R.mT + t[:, None] + noise * torch.randn(B, P, D, dtype=F64, generator=g)
    return X, Y, R, t


class TestKabsch:
    @pytest.mark.parametrize("D", DIMS)
    def test_recovers_a_rigid_motion(self, D):
        X, Y, R, t = rigid_problem(10, D + 5, D, seed=D)
        fit = procrustes.kabsch(X, Y)
        torch.testing.assert_close(fit.rotation, R, rtol=0, atol=1e-12)
        torch.testing.assert_close(fit.translation, t, rtol=0, atol=1e-12)
        torch.testing.assert_close(fit.rmsd(X, Y), torch.zeros(10, dtype=F64), rtol=0, atol=1e-12)

    @pytest.mark.parametrize("D", DIMS)
    def test_matches_scipy_orthogonal_procrustes(self, D):
        """scipy.linalg.orthogonal_procrustes(A, B) minimises |A Q - B| over orthogonal Q (any D):
        on centred points it is kabsch with reflections allowed, Q = R^T."""
        X, Y, _, _ = rigid_problem(6, 3 * D, D, seed=10 + D, noise=0.3)
        fit = procrustes.kabsch(X, Y, allow_reflection=True)
        for b in range(6):
            Xc, Yc = X[b] - X[b].mean(0), Y[b] - Y[b].mean(0)
            Q, _ = scipy.linalg.orthogonal_procrustes(Xc.numpy(), Yc.numpy())
            torch.testing.assert_close(fit.rotation[b], torch.from_numpy(Q).mT, rtol=0, atol=1e-12)

    @pytest.mark.parametrize("D", [2, 4])
    def test_weights_masks_and_boolean_masks(self, D):
        X, Y, _, _ = rigid_problem(3, 9, D, seed=20, noise=0.2)
        w = torch.rand(3, 9, dtype=F64, generator=torch.Generator().manual_seed(1)) + 0.1
        w[:, 4] = 0.0
        Xn = X.clone()
        Xn[:, 4] = float("nan")
        dropped = procrustes.kabsch(X[:, [i for i in range(9) if i != 4]], Y[:, [i for i in range(9) if i != 4]],
                                    w[:, [i for i in range(9) if i != 4]], scale=True)
        x = Xn.clone().requires_grad_()
        fit = procrustes.kabsch(x, Y, w, scale=True)
        for a, b in zip(fit, dropped):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-13)
        (g,) = torch.autograd.grad(sum(v.sum() for v in fit), x)
        assert torch.equal(g[:, 4], torch.zeros_like(g[:, 4])) and torch.isfinite(g).all()
        mask = torch.ones(3, 9, dtype=torch.bool)
        mask[:, 4] = False
        for a, b in zip(procrustes.kabsch(Xn, Y, mask), procrustes.kabsch(Xn, Y, mask.to(F64))):
            torch.testing.assert_close(a, b, rtol=0, atol=0)

    @pytest.mark.parametrize("D", [2, 4])
    def test_gradcheck_and_gradgradcheck(self, D):
        X, Y, _, _ = rigid_problem(2, D + 3, D, seed=30, noise=0.3)
        w = torch.rand(2, D + 3, dtype=F64, generator=torch.Generator().manual_seed(2)) + 0.2
        args = (X.requires_grad_(), Y.requires_grad_(), w.requires_grad_())

        def f(x, y, weights):
            return tuple(procrustes.kabsch(x, y, weights, scale=True))

        assert gradcheck(f, args)
        assert gradgradcheck(f, args)

    @pytest.mark.parametrize("D", [2, 4])
    def test_nan_item_and_empty_item(self, D):
        X, Y, _, _ = rigid_problem(4, 7, D, seed=40, noise=0.1)
        X[1, 2, 0] = float("nan")
        w = torch.ones(4, 7, dtype=F64)
        w[3] = 0.0
        fit = procrustes.kabsch(X, Y, w)
        assert torch.isnan(fit.rotation[1]).all() and torch.isfinite(fit.rotation[[0, 2, 3]]).all()
        torch.testing.assert_close(fit.rotation[3], identity(D))
        torch.testing.assert_close(fit.translation[3], torch.zeros(D, dtype=F64))

    @pytest.mark.parametrize("D", [2, 3, 5])
    def test_singular_values(self, D):
        X, Y, _, _ = rigid_problem(4, 9, D, seed=60 + D, noise=0.4)
        w = torch.rand(4, 9, dtype=F64, generator=torch.Generator().manual_seed(3)) + 0.1
        w[:, 2] = 0.0
        Xn = X.clone()
        Xn[:, 2] = float("nan")
        fit = procrustes.kabsch(Xn, Y, w)
        sigma = fit.singular_values(Xn, Y, w)
        signed = fit.singular_values(Xn, Y, w, signed=True)
        for b in range(4):
            keep = w[b] > 0
            x, y, wb = X[b][keep].numpy(), Y[b][keep].numpy(), w[b][keep].numpy()
            xc = x - (wb[:, None] * x).sum(0) / wb.sum()
            yc = y - (wb[:, None] * y).sum(0) / wb.sum()
            M = (wb[:, None] * yc).T @ xc
            expected = np.linalg.svd(M, compute_uv=False)
            torch.testing.assert_close(sigma[b], torch.from_numpy(expected), rtol=1e-12, atol=1e-12)
        # tr(R^T M) = the sum of the det-corrected singular values
        M = (w[..., None] * (Y - (w[..., None] * Y).sum(-2, keepdim=True) / w.sum(-1)[..., None, None])).mT @ (
            X - (w[..., None] * X).sum(-2, keepdim=True) / w.sum(-1)[..., None, None])
        torch.testing.assert_close((fit.rotation * M).sum((-2, -1)), signed.sum(-1), rtol=1e-12, atol=1e-12)
        x = Xn.clone().requires_grad_()
        (g,) = torch.autograd.grad(procrustes.kabsch(x, Y, w).singular_values(x, Y, w).sum(), x)
        assert torch.isfinite(g).all() and torch.equal(g[:, 2], torch.zeros_like(g[:, 2]))

    @pytest.mark.parametrize("D", [2, 4])
    def test_bad_input_errors(self, D):
        X, Y = torch.randn(3, 6, D, dtype=F64), torch.randn(3, 6, D, dtype=F64)
        with pytest.raises(ValueError, match="weights must be non-negative"):
            procrustes.kabsch(X, Y, -torch.ones(3, 6, dtype=F64))
        with pytest.raises(ValueError, match="weights must be non-negative"):
            procrustes.gpa(X[None], -torch.ones(1, 3, 6, dtype=F64))
        fit = procrustes.kabsch(X, Y)
        with pytest.raises(ValueError, match="same number of points P"):
            fit.rmsd(X[:, :5], Y)
        with pytest.raises(ValueError, match=f"dimension D={D + 1} but the fit has D={D}"):
            fit.singular_values(torch.randn(3, 6, D + 1, dtype=F64), torch.randn(3, 6, D + 1, dtype=F64))

    def test_rmsd_matches_scipy_rssd(self):
        from scipy.spatial.transform import Rotation

        X, Y, _, _ = rigid_problem(3, 12, 3, seed=50, noise=0.1)
        fit = procrustes.kabsch(X, Y)
        for b in range(3):
            Xc, Yc = X[b] - X[b].mean(0), Y[b] - Y[b].mean(0)
            _, rssd = Rotation.align_vectors(Yc.numpy(), Xc.numpy())
            assert abs(fit.rmsd(X, Y)[b].item() - rssd / np.sqrt(12)) < 1e-12


class TestGPA:
    @pytest.mark.parametrize("D", [2, 4])
    @pytest.mark.parametrize("scale", [False, True])
    def test_fixed_point_and_gauge(self, D, scale):
        """Converged: every frame's best fit onto the mean is itself (each rotation optimal for
        the mean it produced), frame 1 is never rotated, and aligned = s R x + t."""
        S = torch.randn(3, 7, 9, D, dtype=F64, generator=torch.Generator().manual_seed(D))
        r = procrustes.gpa(S, tol=1e-20, max_iter=2000, scale=scale)
        assert r.converged.all()
        torch.testing.assert_close(r.rotations[:, 0], identity(D, 3), rtol=0, atol=1e-12)
        again = procrustes.kabsch(r.aligned, r.mean[:, None].expand_as(r.aligned))
        torch.testing.assert_close(again.rotation, identity(D, 3, 7), rtol=0, atol=1e-7)
        rebuilt = r.scales[..., None, None] * (S @ r.rotations.mT) + r.translations[..., None, :]
        torch.testing.assert_close(rebuilt, r.aligned, rtol=0, atol=1e-12)

    def test_the_torch_loop_at_d3_matches_the_compiled_kernel(self):
        """The torch loop that runs every D != 3, run at D = 3 with the any-D polar factor, gives
        the fused C++ kernel's answer (a 3-D embedding of lower-D data would not do as a check:
        a rotation through the extra axis can mirror a flat frame)."""
        from procrustes import reference_gpa

        S = torch.randn(2, 6, 8, 3, dtype=F64, generator=torch.Generator().manual_seed(5))
        compiled = procrustes.gpa(S, tol=1e-20, max_iter=2000)
        loop = reference_gpa.gpa_loop(S, None, 1e-20, 2000, polar=special_procrustes_nd)
        for a, b in zip(loop[:5], compiled[:5]):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-10)

    def test_unroll_gradient_matches_finite_differences(self):
        S = torch.randn(1, 4, 5, 2, dtype=F64, generator=torch.Generator().manual_seed(6)).requires_grad_()

        def f(x):
            r = procrustes.gpa(x, backward="unroll", tol=0.0, max_iter=6)
            return r.aligned, r.mean

        assert gradcheck(f, (S,), atol=1e-6, rtol=1e-4)

    @pytest.mark.parametrize("scale", [False, True])
    def test_one_step_is_a_fit_of_each_frame_onto_the_detached_mean(self, scale):
        """one_step differentiates one Procrustes step against the detached mean (not the whole
        GPA, so not finite differences of it): without scale that is kabsch of each frame onto
        the mean; with scale, Gower's rescaling makes it the paper's step, compared by value."""
        S = torch.randn(2, 5, 7, 2, dtype=F64, generator=torch.Generator().manual_seed(9))
        G = torch.randn(2, 5, 7, 2, dtype=F64, generator=torch.Generator().manual_seed(10))
        x = S.clone().requires_grad_()
        r = procrustes.gpa(x, backward="one_step", tol=1e-20, max_iter=2000, scale=scale)
        (g,) = torch.autograd.grad((r.aligned * G).sum(), x)
        assert torch.isfinite(g).all()
        if not scale:
            y = S.clone().requires_grad_()
            mean = r.mean.detach()[:, None].expand_as(y)
            aligned = procrustes.kabsch(y, mean).apply(y)
            torch.testing.assert_close(aligned, r.aligned.detach(), rtol=0, atol=1e-10)
            (expected,) = torch.autograd.grad((aligned * G).sum(), y)
            torch.testing.assert_close(g, expected, rtol=1e-9, atol=1e-10)

    def test_masks_with_nan_and_boolean_masks(self):
        S = torch.randn(2, 6, 8, 2, dtype=F64, generator=torch.Generator().manual_seed(7))
        mask = torch.ones(2, 6, 8, dtype=torch.bool)
        mask[:, 2, 3] = False
        Sn = S.clone()
        Sn[:, 2, 3] = float("nan")
        a = procrustes.gpa(Sn, mask, tol=1e-20, max_iter=2000)
        b = procrustes.gpa(S, mask.to(F64), tol=1e-20, max_iter=2000)
        torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=1e-12)
        assert torch.isfinite(a.rotations).all()

    @pytest.mark.parametrize("D", [2, 4])
    def test_torch_func_grad_and_vmap(self, D):
        """grad works in every D; vmap runs the fused op's batching rule for D = 2 and 3, and
        says clearly that the torch loop of any other D cannot run under it."""
        S = torch.randn(2, 4, 6, D, dtype=F64, generator=torch.Generator().manual_seed(11))

        def loss(s):
            return procrustes.gpa(s, backward="unroll", tol=0.0, max_iter=4).aligned.square().sum()

        x = S[0].clone().requires_grad_()
        (expected,) = torch.autograd.grad(loss(x), x)
        torch.testing.assert_close(tf.grad(loss)(S[0]), expected)
        if D == 2:
            torch.testing.assert_close(tf.vmap(loss)(S), torch.stack([loss(s) for s in S]))
            return
        with pytest.raises(NotImplementedError, match=f"D={D} do not run under torch.func.vmap"):
            tf.vmap(loss)(S)

    def test_gpa_layer_in_2d(self):
        S = torch.randn(3, 5, 7, 2, dtype=F64, generator=torch.Generator().manual_seed(12)).requires_grad_()
        aligned = procrustes.GPALayer()(S)
        (g,) = torch.autograd.grad(aligned.square().sum(), S)
        assert aligned.shape == S.shape and torch.isfinite(g).all()

    def test_3d_only_modes_say_so(self):
        S = torch.randn(1, 4, 5, 2, dtype=F64)
        for backward in ("prn", "prn_vjp"):  # PRN is a published 3-D method; implicit serves any D
            with pytest.raises(NotImplementedError, match="derived for 3-D points only"):
                procrustes.gpa(S, backward=backward)


@pytest.mark.parametrize("D", [4])  # D = 2 kabsch is the compiled 2-D op: tests/test_kabsch2d_op.py
def test_torch_compile_fullgraph(D):
    """special_procrustes and kabsch for D != 3 trace into one graph (reverse mode, as the
    3-D ops under compilation); gpa's torch loop has data-dependent stopping, so it compiles
    with graph breaks."""
    M = torch.randn(5, D, D, dtype=F64, requires_grad=True)
    X = torch.randn(5, 8, D, dtype=F64, requires_grad=True)
    Y = torch.randn(5, 8, D, dtype=F64)
    for fn, args in ((lambda m: procrustes.special_procrustes(m), (M,)),
                     (lambda x, y: procrustes.kabsch(x, y).rotation, (X, Y))):
        compiled = torch.compile(fn, fullgraph=True)
        out, expected = compiled(*args), fn(*args)
        (g,) = torch.autograd.grad(out.sum(), args[0])
        (g0,) = torch.autograd.grad(expected.sum(), args[0])
        torch.testing.assert_close(out, expected)
        torch.testing.assert_close(g, g0)
    S = torch.randn(2, 4, 6, D, dtype=F64, requires_grad=True)
    aligned = torch.compile(lambda s: procrustes.gpa(s).aligned)(S)
    torch.testing.assert_close(aligned, procrustes.gpa(S).aligned)
