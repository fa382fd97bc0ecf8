"""float32 and bfloat16 gradients are right wherever the forward pass is: the kernels compute
in double and save their factors in float64 (csrc/ops/buffers.h), so a covariance of
coordinates near 1e19 no longer overflows float32 (NaN gradients) and var(X) of coordinates
near 1e-22 no longer underflows it (zero gradients)."""
import pytest
import torch

import procrustes
from procrustes.testing import gpa_sequences, point_pairs, random_rotations

SCALES = [1e-25, 1e-20, 1e-10, 1.0, 1e10, 1e19, 1e25]


def _relative_error(got, want):
    return ((got.double() - want).norm() / want.norm()).item()


def _kabsch_gradient(X, Y, scale_of_data):
    X = X.detach().requires_grad_()
    R, t, s = procrustes.kabsch(X, Y, scale=True)
    (R.square().sum() + (t / scale_of_data).sum() + s.sum()).backward()
    return X.grad * scale_of_data  # the gradient of a scale-free loss, in units where the data is O(1)


def _gpa_gradient(S, scale_of_data, backward):
    S = S.detach().requires_grad_()
    (procrustes.gpa(S, backward=backward).aligned / scale_of_data).square().sum().backward()
    return S.grad * scale_of_data


def _polar_gradient(M, scale_of_data):
    M = M.detach().requires_grad_()
    (procrustes.special_procrustes(M) * torch.arange(9.0, dtype=M.dtype).reshape(3, 3)).sum().backward()
    return M.grad * scale_of_data


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_kabsch_low_precision_gradient_matches_float64(scale, dtype):
    X, Y = point_pairs(4, 10, noise=0.1, seed=3)
    X, Y = (X * scale).to(dtype), (Y * scale).to(dtype)  # the low-precision inputs, exactly
    want = _kabsch_gradient(X.double(), Y.double(), scale)
    got = _kabsch_gradient(X, Y, scale)
    assert torch.isfinite(got.double()).all()
    assert _relative_error(got, want) < (1e-5 if dtype == torch.float32 else 1e-2)


GPA_CASES = [(scale, backward) for backward in ("one_step", "unroll") for scale in SCALES]


@pytest.mark.parametrize("scale, backward", GPA_CASES)
def test_gpa_float32_gradient_matches_float64(scale, backward):
    g = torch.Generator().manual_seed(4)
    base = torch.randn(2, 1, 9, 3, dtype=torch.float64, generator=g)
    S = base @ random_rotations((2, 5), seed=5).mT + 0.2 * torch.randn(2, 5, 9, 3, dtype=torch.float64, generator=g)
    S = (S * scale).float()
    want = _gpa_gradient(S.double(), scale, backward)
    got = _gpa_gradient(S, scale, backward)
    assert torch.isfinite(got).all()
    assert _relative_error(got, want) < 1e-4


@pytest.mark.parametrize("scale", SCALES)
def test_special_procrustes_float32_gradient_matches_float64(scale):
    g = torch.Generator().manual_seed(6)
    M = ((torch.randn(8, 3, 3, dtype=torch.float64, generator=g) + 2 * torch.eye(3, dtype=torch.float64)) * scale).float()
    want = _polar_gradient(M.double(), scale)
    got = _polar_gradient(M, scale)
    assert torch.isfinite(got).all()
    assert _relative_error(got, want) < 1e-4


# The 3x3 SVD runs on M divided by the power of two of its largest entry (csrc/core/exact_scale.h),
# so the answer does not depend on the units: before, 1e-100 * M and 1e80 * M were off by ~0.7.
POLAR_SCALES_64 = [1e-300, 1e-200, 1e-100, 1e-60, 1e60, 1e100, 1e200, 1e300]
POLAR_SCALES_32 = [1e-30, 1e-20, 1e20, 1e30]


@pytest.mark.parametrize("dtype, scale", [(torch.float64, s) for s in POLAR_SCALES_64] +
                         [(torch.float32, s) for s in POLAR_SCALES_32])
def test_special_procrustes_is_scale_invariant_and_its_gradient_scales(dtype, scale):
    g = torch.Generator().manual_seed(7)
    A = torch.randn(64, 3, 3, dtype=torch.float64, generator=g)
    weights = torch.arange(9.0, dtype=torch.float64).reshape(3, 3)
    M0 = A.to(dtype).clone().requires_grad_()
    Ms = (A * scale).to(dtype).requires_grad_()
    R0, Rs = procrustes.special_procrustes(M0), procrustes.special_procrustes(Ms)
    (R0.double() * weights).sum().backward()
    (Rs.double() * weights).sum().backward()
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert (Rs.double() - R0.double()).abs().max() < tol
    assert _relative_error(Ms.grad.double() * scale, M0.grad.double()) < tol * 10


@pytest.mark.parametrize("scale", [1e-150, 1e-100, 1e-60, 1e60, 1e75, 1e77, 1e100, 1e150])
def test_kabsch_is_scale_equivariant_in_float64(scale):
    X, Y = point_pairs(8, 12, noise=0.05, seed=8)
    unit = procrustes.kabsch(X, Y, scale=True)
    scaled = procrustes.kabsch(X * scale, Y * scale, scale=True)
    assert (scaled.rotation - unit.rotation).abs().max() < 1e-12
    assert (scaled.translation / scale - unit.translation).abs().max() < 1e-12
    assert (scaled.scale - unit.scale).abs().max() < 1e-12


# Accuracy relative to the conditioning (csrc/core/svd3.h: one-sided Jacobi on M itself). On
# M^T M the rotation error grew with kappa^2: 0.48 at kappa = 2e8, where LAPACK gives 1.5e-8.
@pytest.mark.parametrize("kappa", [1e0, 1e2, 1e4, 1e6, 1e8, 1e10, 1e12, 1e14])
def test_rotation_error_is_at_most_lapacks_over_condition_numbers(kappa):
    from procrustes import reference

    U, V = random_rotations(300, seed=21), random_rotations(300, seed=22)
    sigma = torch.tensor([kappa, 1.0, 0.5], dtype=torch.float64)
    M = U @ torch.diag_embed(sigma.expand(300, 3)) @ V.mT
    R_true = U @ V.mT
    ours = (procrustes.special_procrustes(M) - R_true).abs().amax().item()
    lapack = (reference.special_procrustes_svd(M)[0] - R_true).abs().amax().item()
    bound = 4 * torch.finfo(torch.float64).eps * max(kappa, 1.0) * 2 / (1.0 - 0.5)  # c eps sigma1 / (sigma2 - sigma3)
    assert ours <= max(2 * lapack, bound), (ours, lapack, bound)


@pytest.mark.parametrize("length", [10.0, 1e2, 1e3, 1e4, 1e5])
def test_kabsch_on_elongated_exact_clouds(length):
    """Lengths L against widths 1 and 0.5: before, 1.5e-4 rad off at L = 1e3 and 0.61 rad at 1e4."""
    g = torch.Generator().manual_seed(23)
    X = torch.randn(100, 50, 3, dtype=torch.float64, generator=g) * torch.tensor([length, 1.0, 0.5], dtype=torch.float64)
    R = random_rotations(100, seed=24)
    K = procrustes.kabsch(X, X @ R.mT + 2.0)
    assert (K.rotation - R).abs().max() < 1e-15 * length * 20


# GPA's stopping test is relative to the data's size and its iteration runs on the data times an
# exact power of two per sequence (csrc/core/gpa.h, reference_gpa.exact_unit): before, tol was
# absolute, so at 1e-60 GPA stopped after one iteration with a wrong rotation (converged=True)
# and at 1e60 it never converged, and the squared sums over- or underflowed beyond about 1e154.
GPA_SCALES = [(torch.float64, c) for c in (1e-150, 1e-100, 1e-60, 1e-20, 1e20, 1e60, 1e100, 1e150)] + [
    (torch.float32, c) for c in (1e-15, 1e-8, 1e8, 1e15)]
GPA_SCALE_OPTIONS = [(False, True, False), (True, True, False), (False, False, True)]  # scale, center, init_mean


def _gpa_kernel(kernel):
    from procrustes.ops import gpa as gpa_op

    return torch.ops.procrustes.gpa if kernel == "compiled" else gpa_op.reference_kernel


@pytest.mark.parametrize("kernel", ["compiled", "reference"])
@pytest.mark.parametrize("options", GPA_SCALE_OPTIONS, ids=["plain", "scale", "uncentred-mean"])
@pytest.mark.parametrize("dtype, c", GPA_SCALES, ids=[f"{str(d)[6:]}-{c:g}" for d, c in GPA_SCALES])
def test_gpa_is_scale_equivariant(kernel, options, dtype, c):
    data = gpa_sequences(3, 6, 9, deformation=0.2, weights=True, missing=0.2, seed=30)
    S, w = data.S, data.weights
    run = _gpa_kernel(kernel)
    unit = run(S.to(dtype), w.to(dtype), 1e-8, 100, *options)
    scaled = run((S * c).to(dtype), w.to(dtype), 1e-8, 100, *options)
    assert unit[6].all() and scaled[6].all()  # both converged ...
    assert torch.equal(unit[5], scaled[5]) and (unit[5] > 1).all()  # ... after the same iterations
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    for k in (1, 3):  # rotations, scales: unitless
        assert (scaled[k].double() - unit[k].double()).abs().max() < tol
    for k in (0, 2, 4):  # aligned, translations, mean: in the data's units
        assert (scaled[k].double() / c - unit[k].double()).abs().max() < tol * 10


@pytest.mark.parametrize("kernel", ["compiled", "reference"])
@pytest.mark.parametrize("c", [1e-150, 1e-60, 1.0, 1e60, 1e150])
def test_gpa_converged_means_converged_at_every_scale(kernel, c):
    """converged=True: the rotations are those of a tightly converged run (to about sqrt(tol))."""
    data = gpa_sequences(3, 6, 9, deformation=0.2, seed=31)
    run = _gpa_kernel(kernel)
    tight = run(data.S, None, 1e-26, 3000, False, True, False)
    loose = run(data.S * c, None, 1e-8, 100, False, True, False)
    assert tight[6].all() and loose[6].all()
    assert (loose[1] - tight[1]).abs().max() < 1e-4
    never = run(data.S * c, None, 0.0, 7, False, True, False)  # tol = 0 runs max_iter, not converged
    assert (never[5] == 7).all() and not never[6].any()


@pytest.mark.parametrize("backward", list(procrustes.gpa_modes.MODES))
@pytest.mark.parametrize("c", [1e-150, 1e-60, 1e60, 1e150])
def test_gpa_gradients_are_scale_equivariant(backward, c):
    """The gradient of a scale-free loss of c * S is that of S over c, in every backward mode:
    implicit and the PRN modes build systems quadratic in the points, which overflowed from
    about 1e100 (NaN) or lost accuracy below 1e-100 until they ran on the points times an
    exact power of two per sequence."""
    data = gpa_sequences(2, 5, 8, deformation=0.2, seed=3)
    G = torch.randn(data.S.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    tight = dict(tol=1e-20, max_iter=500) if procrustes.gpa_modes.MODES[backward].derivative != procrustes.gpa_modes.STEP else {}

    def grad(scale):
        x = (data.S * scale).requires_grad_()
        r = procrustes.gpa(x, backward=backward, **tight)
        loss = ((r.aligned / scale) * G).sum()
        if "rotations" in procrustes.gpa_modes.MODES[backward].outputs:
            loss = loss + r.rotations[..., 0, :].sum()
        return torch.autograd.grad(loss, x)[0] * scale

    unit, scaled = grad(1.0), grad(c)
    assert torch.isfinite(scaled).all()
    assert _relative_error(scaled, unit) < 1e-10
