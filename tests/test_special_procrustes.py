"""special_procrustes: properties, parity with the SVD reference, gradients, input checks."""
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import procrustes
from procrustes import reference
from procrustes.ops import special_procrustes as polar_op
from procrustes.testing import check_gradients, orthonormality_error, random_rotations, rotation_angle, well_conditioned

matrices = st.integers(min_value=0, max_value=2**31 - 1).map(
    lambda seed: torch.randn(7, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    * torch.rand(7, 1, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(seed + 1)).mul(1e3)
)


@given(matrices, st.booleans())
def test_orthonormal_with_det_one(M, allow_reflection):
    for dtype in (torch.float32, torch.float64):
        R = procrustes.special_procrustes(M.to(dtype), allow_reflection=allow_reflection)
        assert orthonormality_error(R).max() < 1e-6
        det = torch.linalg.det(R.double())
        if allow_reflection:
            assert torch.allclose(det.abs(), torch.ones_like(det), atol=1e-6)
        else:
            assert torch.allclose(det, torch.ones_like(det), atol=1e-6)


@pytest.mark.parametrize("rank", [1, 2])
def test_rank_deficient_input_gives_an_orthonormal_rotation_to_rounding(rank):
    """Rank-one and rank-two M with zero entries and widely spread magnitudes (outer products of
    sparse vectors): R is undetermined about the null space, but it must still be a rotation to
    rounding (a fallback direction nearly parallel to the first left singular vector once left
    it orthonormal only to ~1e-11)."""
    g = torch.Generator().manual_seed(rank)
    worst = 0.0
    for k in range(12):
        a = torch.randn(500, 3, rank, dtype=torch.float64, generator=g)
        b = torch.randn(500, 3, rank, dtype=torch.float64, generator=g)
        a[:, k % 3] = 0.0
        b[:, (k + 1) % 3] *= 10.0 ** (-k)
        R = procrustes.special_procrustes(a @ b.mT)
        worst = max(worst, (R.mT @ R - torch.eye(3, dtype=torch.float64)).abs().max().item())
        assert torch.allclose(torch.linalg.det(R), torch.ones(500, dtype=torch.float64), atol=1e-14)
    assert worst < 1e-14


@given(matrices)
def test_maximises_trace_over_rotations(M):
    """R = argmax tr(R^T M) over SO(3): no random rotation does better."""
    R = procrustes.special_procrustes(M)
    best = (R * M).sum((-2, -1))
    Q = random_rotations(256, seed=int(M.abs().sum().item() * 1e3) % 10_000)
    others = torch.einsum("qij,bij->bq", Q, M)
    assert (others <= best[:, None] + 1e-9 * M.flatten(-2).norm(dim=-1)[:, None]).all()


@given(matrices, st.booleans())
def test_parity_with_svd_reference(M, allow_reflection):
    R64 = procrustes.special_procrustes(M, allow_reflection=allow_reflection)
    R_ref, _ = reference.special_procrustes_svd(M, allow_reflection)
    torch.testing.assert_close(R64, R_ref, atol=1e-10, rtol=0)
    M32 = M.float()
    R32 = procrustes.special_procrustes(M32, allow_reflection=allow_reflection)
    R32_ref, _ = reference.special_procrustes_svd(M32.double(), allow_reflection)
    torch.testing.assert_close(R32.double(), R32_ref, atol=1e-5, rtol=0)


def test_float32_accuracy_against_float64():
    """Rotation error <= 2e-6 rad on random input (the float32 input, solved in float64)."""
    M = torch.randn(20_000, 3, 3, generator=torch.Generator().manual_seed(3))
    R32 = procrustes.special_procrustes(M)
    R64, _ = reference.special_procrustes_svd(M.double())
    assert rotation_angle(R32, R64).max() <= 2e-6


def test_reflection_mode_returns_nearest_orthogonal():
    M = well_conditioned(16, det_sign=-1.0)
    Q = procrustes.special_procrustes(M, allow_reflection=True)
    torch.testing.assert_close(torch.linalg.det(Q), -torch.ones(16, dtype=torch.float64))
    U, _, Vh = torch.linalg.svd(M)
    torch.testing.assert_close(Q, U @ Vh, atol=1e-12, rtol=0)
    R = procrustes.special_procrustes(M)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(16, dtype=torch.float64))


@pytest.mark.parametrize("batch", [(), (0,), (5,), (2, 3), (2, 0, 4)])
def test_any_leading_batch_shape(batch):
    M = torch.randn(*batch, 3, 3, dtype=torch.float64)
    R = procrustes.special_procrustes(M)
    assert R.shape == M.shape
    if M.numel():
        torch.testing.assert_close(R.reshape(-1, 3, 3), procrustes.special_procrustes(M.reshape(-1, 3, 3)))


def test_non_contiguous_input():
    M = torch.randn(3, 3, 8, dtype=torch.float64).permute(2, 0, 1)
    assert not M.is_contiguous()
    torch.testing.assert_close(procrustes.special_procrustes(M), procrustes.special_procrustes(M.contiguous()))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_computes_in_float32(dtype):
    M = torch.randn(32, 3, 3).to(dtype)
    R = procrustes.special_procrustes(M)
    assert R.dtype == dtype
    expected = procrustes.special_procrustes(M.float()).to(dtype)
    torch.testing.assert_close(R, expected, atol=0, rtol=0)


def test_batch_items_are_independent():
    M = torch.randn(64, 3, 3, dtype=torch.float64)
    R = procrustes.special_procrustes(M)
    for i in (0, 17, 63):
        torch.testing.assert_close(R[i], procrustes.special_procrustes(M[i]), atol=0, rtol=0)


def test_nan_stays_in_its_item():
    M = well_conditioned(6).requires_grad_()
    poisoned = M.detach().clone()
    poisoned[2, 1, 1] = float("nan")
    poisoned[4, 0, 2] = float("inf")
    poisoned.requires_grad_()
    R = procrustes.special_procrustes(poisoned)
    assert torch.isnan(R[2]).all() and torch.isnan(R[4]).all()
    clean = [0, 1, 3, 5]
    torch.testing.assert_close(R[clean], procrustes.special_procrustes(M.detach()[clean]))
    (grad,) = torch.autograd.grad(R[clean].sum(), poisoned)
    assert torch.isfinite(grad[clean]).all()
    assert torch.isnan(grad[[2, 4]]).all()  # the poisoned items say so in their gradient too


class TestGradients:
    def test_gradcheck_fast(self):
        M = well_conditioned(4).requires_grad_()
        assert check_gradients(procrustes.special_procrustes, (M,))

    def test_gradcheck_slow_mode(self):
        M = well_conditioned(2, seed=5).requires_grad_()
        assert check_gradients(procrustes.special_procrustes, (M,), fast_mode=False, check_batched_grad=True)

    @pytest.mark.parametrize("allow_reflection", [False, True])
    def test_gradcheck_negative_determinant(self, allow_reflection):
        M = well_conditioned(3, seed=7, det_sign=-1.0).requires_grad_()

        def fn(m):
            return procrustes.special_procrustes(m, allow_reflection=allow_reflection)

        assert check_gradients(fn, (M,))

    @pytest.mark.parametrize("allow_reflection", [False, True])
    def test_backward_kernel_matches_both_torch_forms(self, allow_reflection):
        """C++ VJP == its torch twin (SVD factors) == the smooth eigen form (float64)."""
        M = torch.randn(200, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(11))
        G = torch.randn(200, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(12))
        R, factors = torch.ops.procrustes.special_procrustes(M, allow_reflection)
        kernel = torch.ops.procrustes.special_procrustes_backward(G, M, R, factors, allow_reflection)
        twin = polar_op.polar_vjp_from_factors(G, R, factors)
        smooth = polar_op.polar_vjp(G, M, allow_reflection)
        torch.testing.assert_close(kernel, twin, atol=1e-10, rtol=1e-10)
        torch.testing.assert_close(kernel, smooth, atol=1e-8, rtol=1e-8)

    def test_float32_gradient_matches_float64(self):
        M = well_conditioned(64, seed=9)
        G = torch.randn(64, 3, 3, dtype=torch.float64)
        grads = []
        for dtype in (torch.float32, torch.float64):
            m = M.to(dtype).requires_grad_()
            (g,) = torch.autograd.grad(procrustes.special_procrustes(m), m, G.to(dtype))
            grads.append(g.double())
        torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=1e-4)


class TestBadInput:
    def test_wrong_shape(self):
        with pytest.raises(ValueError, match=r"M must have shape \(\.\.\., D, D\) with D >= 2; got \(4, 3, 2\)"):
            procrustes.special_procrustes(torch.randn(4, 3, 2))
        with pytest.raises(ValueError, match=r"D >= 2; got \(1, 1\)"):
            procrustes.special_procrustes(torch.randn(1, 1))

    def test_integer_dtype(self):
        with pytest.raises(TypeError, match="M must be a floating-point tensor.*torch.int64"):
            procrustes.special_procrustes(torch.ones(3, 3, dtype=torch.int64))

    def test_not_a_tensor(self):
        with pytest.raises(TypeError, match="M must be a torch.Tensor; got list"):
            procrustes.special_procrustes([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
