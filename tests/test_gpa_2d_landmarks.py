"""2-D GPA on real landmark data, against R's shapes::procGPA.

The fixtures in tests/data/shapes_2d/ (provenance, licence and how to regenerate them: the
README there) hold three 2-D landmark data sets bundled with the R package `shapes` (female
and male gorilla skulls, handwritten digit 3) and procGPA's output for them with
``scale=FALSE`` and ``scale=TRUE``, ``reflect=FALSE``.

What procGPA computes (shapes 1.2.7, read from its source):

- ``scale=FALSE``: every configuration is centred, then rotated (proper rotations only)
  in Gauss-Seidel sweeps, each onto the mean of the *other* configurations, until its
  normalised objective stops decreasing. Rotating X_i onto the mean of the others minimises
  sum_j |X_i R_i - X_j R_j|^2 over R_i, and that sum over pairs is n times
  sum_i |X_i R_i - mean|^2, so procGPA and ``procrustes.gpa(scale=False)`` minimise the same
  objective (mean = average of the aligned, translations = centring); they differ only in the
  sweep order and in the gauge (the global rotation), which the comparisons below remove.
- ``scale=TRUE`` (the iterative path, ``eigen2d=FALSE``): the rotation sweeps alternate with
  the scaling step of Ten Berge (1977), the leading eigenvector of the configurations'
  correlation matrix, scaled so that sum_i s_i^2 |X_i|^2 = sum_i |X_i|^2. That is Gower's
  constraint, the one ``procrustes.gpa(scale=True)`` uses (docs/gpa.md); with
  ``tangentcoords="residual"`` procGPA returns the configurations on that scale, not
  normalised to unit size. The fixed points of the two scale steps are the same (the scales'
  stationarity condition is that eigenvector equation), so scale=TRUE is compared too.
- ``mshape`` is the plain average of ``rotated``; ``GSS`` is sum_i |rotated_i - mshape|^2;
  ``rho`` is Kendall's Riemannian shape distance of each input to ``mshape``, ``rmsrho`` and
  ``rmsd1`` the r.m.s. of rho and of sin(rho). procGPA returns no ``rmsd`` (procOPA does).

Only gauge-invariant quantities are compared: the Procrustes residual norms
|aligned_i - mean|, the mean and the aligned configurations each after one best 2-D rotation
onto procGPA's, GSS, rho (hence rmsrho and rmsd1), and the PCA standard deviations ``pcasd``.

``test_gpa_2d_*`` runs ``procrustes.gpa`` on the (F, P, 2) data: it fails until 2-D GPA is
supported. ``test_3d_embedding_*`` runs today's 3-D GPA on the data embedded at z = 0: while
every frame's rotation stays a rotation about z (asserted) it is 2-D GPA without reflections.
``test_fixture_*`` checks the fixtures against procGPA's definitions, which also checks the
comparison helpers on procGPA's own output.
"""
import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import procrustes

DATA = Path(__file__).resolve().parent / "data" / "shapes_2d"
DATASETS = ("gorf", "gorm", "digit3")
RUNS = {"scale_false": False, "scale_true": True}

# Our stopping tolerance: tight enough that our own convergence error (about sqrt(tol) of the
# data's size, times the contraction per iteration) is far below procGPA's.
GPA_TOL = {torch.float64: 1e-26, torch.float32: 1e-12}
MAX_ITER = 1000
# Rounding floor of the agreement, relative to the data's largest coordinate: float64 results
# agree to about 1e-15 where procGPA converged fully; float32 ones to about 1e-7 (measured with
# the 3-D embedding, 8.4e-8 at most), so 1e-5 (about 80 float32 epsilons) leaves room for
# another float32 algorithm.
FLOOR = {torch.float64: 1e-12, torch.float32: 1e-5}


@functools.lru_cache(maxsize=None)
def load(name):
    with open(DATA / f"{name}.json") as f:
        fx = json.load(f)
    fx["landmarks"] = np.asarray(fx["landmarks"], dtype=np.float64)
    for run in fx["procGPA"].values():
        for key in ("rotated", "mshape", "size", "rho", "pcasd"):
            run[key] = np.asarray(run[key], dtype=np.float64)
    return fx


def kabsch_2d(A, B):
    """The proper 2-D rotation Q minimising |A Q - B|_F (points as rows)."""
    U, _, Vt = np.linalg.svd(A.T @ B)
    return U @ np.diag([1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def centred(X):
    return X - X.mean(axis=-2, keepdims=True)


def riemdist_2d(X, Y):
    """Kendall's Riemannian shape distance of two 2-D configurations (procGPA's ``rho``)."""
    z = centred(X) @ np.array([1.0, 1j])
    w = centred(Y) @ np.array([1.0, 1j])
    c = abs(np.vdot(z, w)) / (np.linalg.norm(z) * np.linalg.norm(w))
    return math.acos(min(1.0, c))


def stationarity(rotated, mshape):
    """procGPA's convergence error: the largest angle by which one of its rotated configurations
    could still be turned to fit its mean better (0 at an exact fixed point)."""
    return max(abs(math.atan2(Q[0, 1], Q[0, 0])) for Q in (kabsch_2d(X, mshape) for X in rotated))


def pca_sd(aligned, mean):
    """Standard deviations of the PCA of the Procrustes residuals, as procGPA's ``pcasd``."""
    r = (aligned - mean).reshape(len(aligned), -1)
    r = r - r.mean(axis=0)
    return np.linalg.svd(r, compute_uv=False) / math.sqrt(len(aligned) - 1)


def agreement_unit(run, dtype):
    """Per-coordinate tolerance (absolute, data units) for agreeing with procGPA.

    procGPA stops when its objective stops decreasing in float64, which leaves each of its
    configurations off the exact fixed point by a rotation of at most ``stationarity`` radians
    (1e-16 to 1.5e-9 on these data); a configuration off by angle a moves each coordinate by at
    most a times the data's size, and the mean by no more. Ten times that, plus the rounding
    floor of the dtype, relative to the largest coordinate (measured with the 3-D embedding in
    float64: the aligned configurations agree to 0.8 to 1.0 times the stationarity angle times
    the largest coordinate, or to 1.4e-15 of it where procGPA converged fully)."""
    size = np.abs(run["rotated"]).max()
    return (10 * stationarity(run["rotated"], run["mshape"]) + FLOOR[dtype]) * size


def compare_with_procgpa(aligned, mean, landmarks, run, unit):
    """Asserts the gauge-invariant agreement of (aligned (F, P, 2), mean (P, 2)), computed from
    ``landmarks``, with a procGPA run."""
    Ra, Rm = run["rotated"], run["mshape"]
    F, P, _ = Ra.shape
    assert aligned.shape == Ra.shape and mean.shape == Rm.shape
    assert np.isfinite(aligned).all() and np.isfinite(mean).all()

    # (a) Procrustes residual of every configuration: each residual is off by at most
    # |d aligned_i| + |d mean| <= 2 sqrt(2P) unit (Frobenius, triangle inequality).
    ours = np.linalg.norm(aligned - mean, axis=(1, 2))
    theirs = np.linalg.norm(Ra - Rm, axis=(1, 2))
    delta = 2 * math.sqrt(2 * P) * unit
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=delta, err_msg="Procrustes residuals")

    # (b) the mean shape, after turning ours onto procGPA's
    Q = kabsch_2d(mean, Rm)
    np.testing.assert_allclose(mean @ Q, Rm, rtol=0, atol=unit, err_msg="mean shape")

    # (d) every aligned configuration, after one global rotation of the whole set
    Q = kabsch_2d(aligned.reshape(-1, 2), Ra.reshape(-1, 2))
    np.testing.assert_allclose(aligned @ Q, Ra, rtol=0, atol=unit, err_msg="aligned configurations")

    # (c) GSS, procGPA's minimised sum of squares: sum_i |r_i^2 - r'_i^2| <= sum_i (r_i + r'_i) delta
    gss = float((ours**2).sum())
    assert abs(gss - run["GSS"]) <= float(((ours + theirs) * delta).sum()), (gss, run["GSS"])

    # (c) rho to the mean (rmsrho, rmsd1 follow): a change of the mean by |d m| relative to |m|
    # turns the direction of its preshape by at most that much.
    rho = np.array([riemdist_2d(X, mean) for X in landmarks])
    d_rho = 2 * math.sqrt(2 * P) * unit / np.linalg.norm(Rm)
    np.testing.assert_allclose(rho, run["rho"], rtol=0, atol=d_rho, err_msg="rho")
    assert abs(math.sqrt(np.mean(rho**2)) - run["rmsrho"]) <= d_rho
    assert abs(math.sqrt(np.mean(np.sin(rho) ** 2)) - run["rmsd1"]) <= d_rho

    # PCA standard deviations: a perturbation E of the (F, 2P) residual matrix moves its
    # singular values by at most |E|_2 <= |E|_F <= sqrt(F) delta (Weyl); pcasd divides by sqrt(F-1).
    np.testing.assert_allclose(
        pca_sd(aligned, mean), run["pcasd"], rtol=0, atol=math.sqrt(F / (F - 1)) * delta, err_msg="pcasd"
    )


CASES = [pytest.param(name, key, id=f"{name}-{key}") for name in DATASETS for key in RUNS]
DTYPES = [pytest.param(torch.float64, id="float64"), pytest.param(torch.float32, id="float32")]


@pytest.mark.parametrize("name,key", CASES)
def test_fixture_is_procgpa_output(name, key):
    """The fixture holds what procGPA is documented (and coded) to return, at a fixed point; this
    also checks the comparison helpers against procGPA's own numbers."""
    fx = load(name)
    run = fx["procGPA"][key]
    X = fx["landmarks"]
    F, P, D = X.shape
    assert (fx["n"], fx["k"], fx["m"]) == (F, P, D) and D == 2
    assert {"gorf": (30, 8), "gorm": (29, 8), "digit3": (30, 13)}[name] == (F, P)
    assert run["settings"]["scale"] is RUNS[key] and run["settings"]["reflect"] is False
    assert run["settings"]["eigen2d"] is False and run["settings"]["tangentcoords"] == "residual"
    Ra, Rm = run["rotated"], run["mshape"]
    size = np.abs(Ra).max()
    assert Ra.shape == X.shape and Rm.shape == (P, 2)

    np.testing.assert_allclose(Rm, Ra.mean(axis=0), rtol=0, atol=1e-13 * size)  # mean = average
    np.testing.assert_allclose(Ra.mean(axis=1), 0, rtol=0, atol=1e-13 * size)  # centred
    np.testing.assert_allclose(run["size"], np.linalg.norm(centred(X), axis=(1, 2)), rtol=1e-13)

    # every rotated configuration is s_i * centred(X_i) @ Q_i with Q_i a proper rotation
    Xc = centred(X)
    s = np.linalg.norm(Ra, axis=(1, 2)) / np.linalg.norm(Xc, axis=(1, 2))
    for i in range(F):
        Q = kabsch_2d(Xc[i], Ra[i])
        assert abs(np.linalg.det(Q) - 1) < 1e-13
        np.testing.assert_allclose(s[i] * Xc[i] @ Q, Ra[i], rtol=0, atol=1e-12 * size)
    if RUNS[key]:
        # Gower's constraint, as in procrustes.gpa(scale=True): the total sum of squares is kept
        np.testing.assert_allclose((Ra**2).sum(), (Xc**2).sum(), rtol=1e-13)
        # scale stationarity: s_i is proportional to <Y_i, m> / |Y_i|^2 (Y_i = rotated_i / s_i)
        ratio = np.einsum("ipd,pd->i", Ra, Rm) / (Ra**2).sum(axis=(1, 2))
        assert np.ptp(ratio) <= 1e-8 * ratio.mean(), ratio
        assert np.ptp(s) > 0.05  # the scales do vary
    else:
        np.testing.assert_allclose(s, 1, rtol=0, atol=1e-13)

    # procGPA converged well: this bounds every tolerance of the comparisons
    assert stationarity(Ra, Rm) < 2e-9

    # the summary statistics are what the helpers compute from procGPA's own configurations
    np.testing.assert_allclose(((Ra - Rm) ** 2).sum(), run["GSS"], rtol=1e-12)
    rho = np.array([riemdist_2d(x, Rm) for x in X])
    np.testing.assert_allclose(rho, run["rho"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(math.sqrt(np.mean(rho**2)), run["rmsrho"], rtol=1e-12)
    np.testing.assert_allclose(math.sqrt(np.mean(np.sin(rho) ** 2)), run["rmsd1"], rtol=1e-12)
    np.testing.assert_allclose(pca_sd(Ra, Rm), run["pcasd"], rtol=0, atol=1e-11 * run["pcasd"][0])
    # and the comparison is blind to the gauge: procGPA's output turned by any global rotation passes
    c, s_ = math.cos(0.7), math.sin(0.7)
    G = np.array([[c, s_], [-s_, c]])
    compare_with_procgpa(Ra @ G, Rm @ G, X, run, agreement_unit(run, torch.float64))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name,key", CASES)
def test_gpa_2d_matches_procgpa(name, key, dtype):
    """procrustes.gpa on the (F, P, 2) landmarks agrees with procGPA (fails until D = 2 lands)."""
    fx = load(name)
    run = fx["procGPA"][key]
    S = torch.tensor(fx["landmarks"], dtype=dtype)
    F, P, _ = S.shape
    res = procrustes.gpa(S, scale=RUNS[key], tol=GPA_TOL[dtype], max_iter=MAX_ITER)
    assert bool(res.converged)
    assert res.aligned.shape == (F, P, 2) and res.mean.shape == (P, 2) and res.aligned.dtype == dtype
    assert res.rotations.shape == (F, 2, 2) and res.translations.shape == (F, 2) and res.scales.shape == (F,)

    unit = agreement_unit(run, dtype)
    A, R = res.aligned.double().numpy(), res.rotations.double().numpy()
    t, s = res.translations.double().numpy(), res.scales.double().numpy()
    eps = FLOOR[dtype]
    # the documented contract, in 2-D: aligned = s R x + t with proper rotations, frame 1 unrotated
    np.testing.assert_allclose(np.linalg.det(R), 1, rtol=0, atol=eps)
    np.testing.assert_allclose(R[0], np.eye(2), rtol=0, atol=eps)
    rebuilt = s[:, None, None] * np.einsum("fde,fpe->fpd", R, fx["landmarks"]) + t[:, None, :]
    np.testing.assert_allclose(rebuilt, A, rtol=0, atol=eps * np.abs(fx["landmarks"]).max())
    if not RUNS[key]:
        np.testing.assert_array_equal(s, 1)

    compare_with_procgpa(A, res.mean.double().numpy(), fx["landmarks"], run, unit)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("name,key", CASES)
def test_3d_embedding_matches_procgpa(name, key, dtype):
    """Today's 3-D GPA on the landmarks at z = 0 reproduces procGPA (reflect=FALSE), as long as
    no frame is flipped over: with planar data, a rotation by pi about an in-plane axis fits as
    well as the best 2-D reflection, so each rotation must be one about z (asserted)."""
    fx = load(name)
    run = fx["procGPA"][key]
    X = fx["landmarks"]
    S = torch.tensor(np.concatenate([X, np.zeros_like(X[..., :1])], axis=-1), dtype=dtype)
    res = procrustes.gpa(S, scale=RUNS[key], tol=GPA_TOL[dtype], max_iter=MAX_ITER)
    assert bool(res.converged)
    A, m, R = (v.double().numpy() for v in (res.aligned, res.mean, res.rotations))
    eps = FLOOR[dtype]
    np.testing.assert_allclose(R[:, 2, 2], 1, rtol=0, atol=eps)  # about z, not flipped
    np.testing.assert_allclose(R[:, 2, :2], 0, rtol=0, atol=eps)
    np.testing.assert_allclose(R[:, :2, 2], 0, rtol=0, atol=eps)
    size = np.abs(X).max()
    np.testing.assert_allclose(A[..., 2], 0, rtol=0, atol=eps * size)
    np.testing.assert_allclose(m[:, 2], 0, rtol=0, atol=eps * size)
    compare_with_procgpa(A[..., :2], m[:, :2], X, run, agreement_unit(run, dtype))
