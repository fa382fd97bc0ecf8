"""The 3x3 polar factor against a 40-digit mpmath SVD of the same float64 matrix.

LAPACK is itself only backward stable, so the float64 comparisons in test_precision.py bound
our error by LAPACK's. Here the truth is exact to far below float64 rounding, so the
documented bound (docs/derivations.md section 1) is asserted on its own:

    |R - R_true|_F <= C * eps * sigma1 / (sigma2 + sigma3')   with C = 8, plus 8 eps,

where sigma3' is the det-corrected (signed) third singular value; sigma2 + sigma3' is the gap
that decides how well R is determined (its derivative divides by sigma'_i + sigma'_j).
"""
from __future__ import annotations

import mpmath
import pytest
import torch

import procrustes
from procrustes.testing import random_rotations

EPS = torch.finfo(torch.float64).eps
mpmath.mp.dps = 40


def _mp_polar(M: torch.Tensor):
    """(R, sigma') of one float64 3x3 matrix, in 40-digit arithmetic."""
    A = mpmath.matrix([[mpmath.mpf(float(v)) for v in row] for row in M.tolist()])
    U, S, V = mpmath.svd_r(A)  # A = U diag(S) V
    d = mpmath.sign(mpmath.det(U * V))
    D = mpmath.diag([1, 1, d])
    R = U * D * V
    sigma = [S[0], S[1], d * S[2]]
    return torch.tensor([[float(R[i, j]) for j in range(3)] for i in range(3)], dtype=torch.float64), sigma


def _family(name: str, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    U, V = random_rotations(2, generator=g)
    sigma = {
        "kappa_1e4": (1e4, 1.0, 0.5),
        "kappa_1e8": (1e8, 1.0, 0.5),
        "kappa_1e12": (1e12, 1.0, 0.5),
        "kappa_1e14": (1e14, 1.0, 0.5),
        "nearly_repeated_top": (1.0, 1.0 - 1e-12, 0.3),
        "nearly_repeated_bottom": (2.0, 1e-3, 1e-3 - 1e-14),
        "nearly_planar": (3.0, 1.0, 1e-13),
        "reflected": (3.0, 2.0, -1.0),
        "tiny_scale": (1e-200, 5e-201, 2e-201),
        "huge_scale": (3e200, 1e200, 4e199),
    }[name]
    return U @ torch.diag(torch.tensor(sigma, dtype=torch.float64)) @ V.mT


FAMILIES = ["kappa_1e4", "kappa_1e8", "kappa_1e12", "kappa_1e14", "nearly_repeated_top",
            "nearly_repeated_bottom", "nearly_planar", "reflected", "tiny_scale", "huge_scale"]


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_polar_factor_meets_the_documented_bound_against_mpmath(family, seed):
    M = _family(family, seed)
    R_true, sigma = _mp_polar(M)
    gap = float(sigma[1] + sigma[2])
    bound = 8 * EPS * float(sigma[0]) / gap + 8 * EPS
    R = procrustes.special_procrustes(M)
    err = (R - R_true).norm().item()
    assert err <= bound, f"{family}: error {err:.2e} > bound {bound:.2e}"
    # The reference backend (LAPACK) is held to the same truth, so the two cannot drift apart.
    R_lapack = procrustes.reference.special_procrustes_svd(M[None])[0][0]
    lapack_err = (R_lapack - R_true).norm().item()
    assert err <= max(2 * lapack_err, bound)


@pytest.mark.parametrize("family", ["kappa_1e8", "nearly_planar", "reflected"])
def test_kabsch_on_exact_data_matches_mpmath(family):
    # Points whose cross-covariance is exactly the family's M (up to float64 rounding of
    # the product), so kabsch must reproduce the polar factor of the covariance it forms.
    M = _family(family, 7)
    g = torch.Generator().manual_seed(8)
    X = torch.randn(12, 3, generator=g, dtype=torch.float64)
    X = X - X.mean(0)
    Y = X @ M.mT
    _, _, _, _, _, _, C, _ = procrustes.reference.weighted_moments(X, Y, None)
    R_true, sigma = _mp_polar(C)
    bound = 8 * EPS * float(sigma[0]) / float(sigma[1] + sigma[2]) + 8 * EPS
    R = procrustes.kabsch(X, Y).rotation
    # kabsch forms the covariance in its own summation order: allow its rounding too.
    cov_rounding = 8 * EPS * C.norm().item() / float(sigma[1] + sigma[2])
    assert (R - R_true).norm().item() <= bound + cov_rounding
