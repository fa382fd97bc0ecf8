"""kabsch / align_points: optimality, weights, scale, invariances, parity, gradients, input checks."""
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import procrustes
from procrustes import reference
from procrustes.ops import kabsch as kabsch_op
from procrustes.testing import (check_gradients, kabsch_objective, orthonormality_error, point_pairs,
                                random_rotations, rotation_angle)


cases = st.tuples(
    st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(3, 40), st.floats(0.0, 3.0), st.booleans()
)


@given(cases)
def test_objective_no_worse_than_scipy_or_random_rotations(case):
    seed, B, P, noise, use_weights = case
    X, Y = point_pairs(B, P, noise=noise, seed=seed)
    w = torch.rand(B, P, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) if use_weights else None
    R, t, s = procrustes.kabsch(X, Y, w)
    assert orthonormality_error(R).max() < 1e-10
    ours = kabsch_objective(X, Y, R, t, s, w)
    wn = torch.ones(B, P, dtype=torch.float64) if w is None else w
    for b in range(B):
        xm = (wn[b, :, None] * X[b]).sum(0) / wn[b].sum()
        ym = (wn[b, :, None] * Y[b]).sum(0) / wn[b].sum()
        rot, _ = Rotation.align_vectors((Y[b] - ym).numpy(), (X[b] - xm).numpy(), weights=wn[b].numpy())
        Rs = torch.from_numpy(rot.as_matrix())
        ts = ym - Rs @ xm
        scipy_obj = kabsch_objective(X[b], Y[b], Rs, ts, torch.tensor(1.0, dtype=torch.float64), wn[b])
        assert ours[b] <= scipy_obj * (1 + 1e-9) + 1e-9
    Q = random_rotations(64, seed=seed % 1000 + 3)
    for b in range(B):
        # the best translation for a fixed rotation Q is ybar - Q xbar
        xm = (wn[b, :, None] * X[b]).sum(0) / wn[b].sum()
        ym = (wn[b, :, None] * Y[b]).sum(0) / wn[b].sum()
        tq = ym - (Q @ xm[:, None])[..., 0]
        rand_obj = kabsch_objective(X[b].expand(64, -1, -1), Y[b].expand(64, -1, -1), Q, tq,
                                    torch.ones(64, dtype=torch.float64), wn[b].expand(64, -1))
        assert (rand_obj >= ours[b] * (1 - 1e-9) - 1e-9).all()


@given(cases)
def test_parity_with_svd_reference(case):
    seed, B, P, noise, use_weights = case
    for scale in (False, True):
        X, Y = point_pairs(B, P, noise=noise, seed=seed)
        w = torch.rand(B, P, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) if use_weights else None
        ours = procrustes.kabsch(X, Y, w, scale=scale)
        ref = reference.kabsch_svd(X, Y, w, scale)[:3]
        for a, b in zip(ours, ref):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
        ours32 = procrustes.kabsch(X.float(), Y.float(), None if w is None else w.float(), scale=scale)
        ref32 = reference.kabsch_svd(X.float().double(), Y.float().double(), None if w is None else w.float().double(), scale)[:3]
        torch.testing.assert_close(ours32[0].double(), ref32[0], atol=1e-5, rtol=0)
        torch.testing.assert_close(ours32[2].double(), ref32[2], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(ours32[1].double(), ref32[1], atol=1e-4, rtol=1e-5)


def test_float32_rotation_accuracy():
    X, Y = point_pairs(5000, 17, noise=0.5, dtype=torch.float32, seed=5)
    R32 = procrustes.kabsch(X, Y).rotation
    R64 = reference.kabsch_svd(X.double(), Y.double())[0]
    assert rotation_angle(R32, R64).max() <= 2e-6


def test_exact_recovery_of_similarity():
    X, _ = point_pairs(8, 20, seed=1)
    R = random_rotations(8, seed=2)
    s = torch.rand(8, dtype=torch.float64) + 0.5
    t = torch.randn(8, 3, dtype=torch.float64)
    Y = s[:, None, None] * X @ R.mT + t[:, None, :]
    out = procrustes.kabsch(X, Y, scale=True)
    torch.testing.assert_close(out.rotation, R)
    torch.testing.assert_close(out.scale, s)
    torch.testing.assert_close(out.translation, t)
    torch.testing.assert_close(procrustes.align_points(X, Y, scale=True), Y)


@given(st.integers(0, 2**31 - 1), st.integers(3, 20))
def test_zero_weight_equals_deletion(seed, P):
    X, Y = point_pairs(1, P + 3, noise=1.0, seed=seed)
    w = torch.rand(1, P + 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) + 0.1
    w[:, :3] = 0.0
    for scale in (False, True):
        with_zeros = procrustes.kabsch(X, Y, w, scale=scale)
        deleted = procrustes.kabsch(X[:, 3:], Y[:, 3:], w[:, 3:], scale=scale)
        for a, b in zip(with_zeros, deleted):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_weights_enter_linearly_not_squared():
    """Integer weights are the same as repeating points (squared weights would not be)."""
    X, Y = point_pairs(1, 6, noise=1.0, seed=4)
    w = torch.tensor([[1.0, 2.0, 3.0, 1.0, 1.0, 2.0]], dtype=torch.float64)
    reps = w[0].long()
    repeated = procrustes.kabsch(X[:, torch.arange(6).repeat_interleave(reps)], Y[:, torch.arange(6).repeat_interleave(reps)])
    weighted = procrustes.kabsch(X, Y, w)
    for a, b in zip(weighted, repeated):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)


def test_all_zero_weights_give_identity():
    X, Y = point_pairs(2, 5, seed=6)
    w = torch.zeros(2, 5, dtype=torch.float64, requires_grad=True)
    Xg, Yg = X.clone().requires_grad_(), Y.clone().requires_grad_()
    R, t, s = procrustes.kabsch(Xg, Yg, w, scale=True)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    torch.testing.assert_close(t, torch.zeros(2, 3, dtype=torch.float64))
    torch.testing.assert_close(s, torch.ones(2, dtype=torch.float64))
    grads = torch.autograd.grad((R.sum() + t.sum() + s.sum()), (Xg, Yg, w))
    for g in grads:
        assert torch.isfinite(g).all() and (g == 0).all()


@given(st.integers(0, 2**31 - 1))
def test_batch_invariance(seed):
    X, Y = point_pairs(9, 11, seed=seed)
    full = procrustes.kabsch(X, Y, scale=True)
    perm = torch.randperm(9, generator=torch.Generator().manual_seed(seed))
    permuted = procrustes.kabsch(X[perm], Y[perm], scale=True)
    for a, b in zip(full, permuted):
        torch.testing.assert_close(a[perm], b, atol=0, rtol=0)
    single = procrustes.kabsch(X[4], Y[4], scale=True)
    for a, b in zip(full, single):
        torch.testing.assert_close(a[4], b, atol=0, rtol=0)


@given(st.integers(0, 2**31 - 1))
def test_equivariance(seed):
    """Rotating Y by Q gives Q R; rotating X by Q gives R Q^T."""
    X, Y = point_pairs(4, 13, noise=0.8, seed=seed)
    Q = random_rotations(4, seed=seed % 997)
    R = procrustes.kabsch(X, Y).rotation
    torch.testing.assert_close(procrustes.kabsch(X, Y @ Q.mT).rotation, Q @ R, atol=1e-9, rtol=0)
    torch.testing.assert_close(procrustes.kabsch(X @ Q.mT, Y).rotation, R @ Q.mT, atol=1e-9, rtol=0)


def test_broadcast_batch_dims_and_shapes():
    X = torch.randn(10, 3, dtype=torch.float64)  # one template
    Y = torch.randn(2, 4, 10, 3, dtype=torch.float64)
    w = torch.rand(4, 10, dtype=torch.float64)
    R, t, s = procrustes.kabsch(X, Y, w)
    assert R.shape == (2, 4, 3, 3) and t.shape == (2, 4, 3) and s.shape == (2, 4)
    torch.testing.assert_close(R[1, 2], procrustes.kabsch(X, Y[1, 2], w[2]).rotation)
    assert procrustes.align_points(X, Y, w).shape == (2, 4, 10, 3)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_inputs(dtype):
    X, Y = point_pairs(16, 17, dtype=torch.float32, seed=8)
    out = procrustes.kabsch(X.to(dtype), Y.to(dtype))
    assert all(o.dtype == dtype for o in out)
    ref = procrustes.kabsch(X.to(dtype).float(), Y.to(dtype).float())
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b.to(dtype), atol=0, rtol=0)


def test_nan_isolation_forward_and_backward():
    X, Y = point_pairs(5, 12, seed=9)
    X[1, 3, 0] = float("nan")
    Y[3, 0, 2] = float("inf")
    w = torch.rand(5, 12, dtype=torch.float64)
    w[4, 2] = float("nan")
    Xg, Yg, wg = X.clone().requires_grad_(), Y.clone().requires_grad_(), w.clone().requires_grad_()
    R, t, s = procrustes.kabsch(Xg, Yg, wg, scale=True)
    bad, good = [1, 3, 4], [0, 2]
    for o in (R, t, s):
        assert torch.isnan(o[bad]).all()
        assert torch.isfinite(o[good]).all()
    clean = procrustes.kabsch(X[good], Y[good], w[good], scale=True)
    for a, b in zip((R, t, s), clean):
        torch.testing.assert_close(a[good], b, atol=0, rtol=0)
    grads = torch.autograd.grad(R[good].sum() + t[good].sum() + s[good].sum(), (Xg, Yg, wg))
    for g in grads:
        assert torch.isfinite(g[good]).all()


class TestGradients:
    def _inputs(self, seed=0, B=2, P=6):
        X, Y = point_pairs(B, P, noise=0.4, seed=seed)
        w = torch.rand(B, P, dtype=torch.float64, generator=torch.Generator().manual_seed(seed)) + 0.5
        return X.requires_grad_(), Y.requires_grad_(), w.requires_grad_()

    @pytest.mark.parametrize("scale", [False, True])
    @pytest.mark.parametrize("weighted", [False, True])
    def test_gradcheck_and_gradgradcheck(self, scale, weighted):
        X, Y, w = self._inputs()

        def fn(x, y, *ws):
            return tuple(procrustes.kabsch(x, y, ws[0] if ws else None, scale=scale))

        args = (X, Y, w) if weighted else (X, Y)
        assert check_gradients(fn, args)

    def test_gradcheck_slow_mode_with_reflection(self):
        X, Y, w = self._inputs(seed=3, B=1, P=5)
        Ym = (Y.detach() * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)).requires_grad_()

        def fn(x, y, ws):
            return tuple(procrustes.kabsch(x, y, ws, scale=True, allow_reflection=True))

        assert check_gradients(fn, (X, Ym, w), fast_mode=False)

    @pytest.mark.parametrize("scale", [False, True])
    def test_backward_kernel_matches_torch_twin_and_autograd(self, scale):
        X, Y = point_pairs(50, 9, noise=0.7, seed=13)
        w = torch.rand(50, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        R, t, s, factors = torch.ops.procrustes.kabsch(X, Y, w, scale, False)
        g = torch.Generator().manual_seed(2)
        gR, gt, gs = torch.randn(50, 3, 3, generator=g, dtype=torch.float64), torch.randn(50, 3, generator=g, dtype=torch.float64), torch.randn(50, generator=g, dtype=torch.float64)
        kernel = torch.ops.procrustes.kabsch_backward(gR, gt, gs, X, Y, w, R, s, factors, scale, False)
        twin = kabsch_op.kabsch_vjp_from_factors(gR, gt, gs, X, Y, w, R, s, factors, scale)
        Xg, Yg, wg = X.clone().requires_grad_(), Y.clone().requires_grad_(), w.clone().requires_grad_()
        outs = kabsch_op.kabsch_composite(Xg, Yg, wg, scale, False)
        pairs = [(o, go) for o, go in zip(outs, (gR, gt, gs)) if o.requires_grad]
        composite = torch.autograd.grad([p[0] for p in pairs], (Xg, Yg, wg), [p[1] for p in pairs])
        for a, b, c in zip(kernel, twin, composite):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
            torch.testing.assert_close(a, c, atol=1e-8, rtol=1e-8)

    def test_matches_naive_svd_autograd_on_generic_input(self):
        X, Y = point_pairs(20, 10, noise=0.5, seed=21)
        Xa, Ya = X.clone().requires_grad_(), Y.clone().requires_grad_()
        R, t, s = procrustes.kabsch(Xa, Ya, scale=True)
        ours = torch.autograd.grad((R.sin().sum() + t.square().sum() + s.sum()), (Xa, Ya))
        Xb, Yb = X.clone().requires_grad_(), Y.clone().requires_grad_()
        R2, t2, s2, _ = reference.kabsch_svd(Xb, Yb, None, True)
        naive = torch.autograd.grad((R2.sin().sum() + t2.square().sum() + s2.sum()), (Xb, Yb))
        for a, b in zip(ours, naive):
            torch.testing.assert_close(a, b, atol=1e-8, rtol=1e-7)


class TestBadInput:
    def test_last_dim(self):
        with pytest.raises(ValueError, match=r"X must have shape \(\.\.\., P, D\) with D >= 2.*got \(5, 1\)"):
            procrustes.kabsch(torch.randn(5, 1), torch.randn(5, 1))
        with pytest.raises(ValueError, match=r"same dimension D; got X \(5, 2\) and Y \(5, 3\)"):
            procrustes.kabsch(torch.randn(5, 2), torch.randn(5, 3))

    def test_mismatched_points(self):
        with pytest.raises(ValueError, match="same number of points P.*P=5.*P=4"):
            procrustes.kabsch(torch.randn(5, 3), torch.randn(4, 3))

    def test_mismatched_batch(self):
        with pytest.raises(ValueError, match=r"batch .* do not broadcast: X \(2,\), Y \(3,\)"):
            procrustes.kabsch(torch.randn(2, 5, 3), torch.randn(3, 5, 3))

    def test_integer_dtype(self):
        with pytest.raises(TypeError, match="Y must be a floating-point tensor.*torch.int32"):
            procrustes.kabsch(torch.randn(5, 3), torch.ones(5, 3, dtype=torch.int32))

    def test_device_mismatch(self):
        with pytest.raises(ValueError, match="X is on cpu but Y is on meta"):
            procrustes.kabsch(torch.randn(5, 3), torch.randn(5, 3, device="meta"))

    def test_negative_weights(self):
        w = torch.ones(2, 5)
        w[1, 2] = -0.5
        with pytest.raises(ValueError, match="weights must be non-negative"):
            procrustes.kabsch(torch.randn(2, 5, 3), torch.randn(2, 5, 3), w)

    def test_weights_shape(self):
        with pytest.raises(ValueError, match=r"weights must have shape \(\.\.\., P\) with P=5; got \(4,\)"):
            procrustes.kabsch(torch.randn(5, 3), torch.randn(5, 3), torch.ones(4))

    def test_too_few_points(self):
        with pytest.raises(ValueError, match="at least D=3 points.*P=2"):
            procrustes.kabsch(torch.randn(2, 3), torch.randn(2, 3))
        with pytest.raises(ValueError, match="at least D=2 points.*P=1"):
            procrustes.kabsch(torch.randn(1, 2), torch.randn(1, 2))
