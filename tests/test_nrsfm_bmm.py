"""The BMM baseline (nrsfm_models.baselines.bmm): exact recovery of a noise-free K-basis sequence,
orthonormal rotations, the exact W = RS constraint, clear errors, no silent non-convergence,
the ``nrsfm baseline`` command, and a regression on a real Akhter sequence."""
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from nrsfm_models import metrics
from nrsfm_models.baselines import bmm, default_rank, shapes_from_rotations
from nrsfm_models.baselines.bmm import BMMNotConverged, max_rank
from nrsfm_models.cli import main
from nrsfm_models.data import Sequence
from nrsfm_models.data.sequence import DataError
from nrsfm_models.data.tracks import load_sequence
from nrsfm_models.errors import ConfigError

# tighter than the defaults, about 100 shape iterations; with cameras exact to ~1e-6 (below) a
# tighter shape tolerance buys nothing and takes thousands (1e-8: 5,000 on the K = 2 case)
TIGHT = dict(corrective_tol=1e-10, shape_tol=1e-7)


def k_basis_sequence(F, P, K, seed=0, step_deg=30.0, noise=0.0):
    """A noise-free orthographic K-basis sequence: random basis shapes and coefficients, a camera
    turning by a random rotation of about ``step_deg`` per frame (BMM fixes each camera's sign
    against the previous one, so consecutive cameras must be well under 90 degrees apart; with
    12 degrees the rotations still come out exact, but the nuclear-norm minimiser is often not
    the true shape: too little camera motion). Returns (W, S, R): tracks (F, P, 2), camera-frame
    shapes (F, P, 3), rotations (F, 3, 3)."""
    rng = np.random.default_rng(seed)
    basis = rng.standard_normal((K, P, 3))
    coef = rng.standard_normal((F, K))
    coef[:, 0] += 3.0  # a dominant mean shape, as real sequences have
    steps = Rotation.from_rotvec(np.radians(step_deg) * rng.standard_normal((F, 3)) / np.sqrt(3))
    R = [Rotation.random(random_state=seed)]
    for i in range(1, F):
        R.append(steps[i] * R[-1])
    R = np.stack([r.as_matrix() for r in R])
    world = np.einsum("fk,kpj->fpj", coef, basis)
    world -= world.mean(1, keepdims=True)
    S = np.einsum("fij,fpj->fpi", R, world)
    W = S[..., :2] + noise * rng.standard_normal((F, P, 2))
    return W, S, R


def camera_rows_error(R, R_true):
    """Max error of the recovered camera rows after the one global orthogonal matrix O (3 x 3,
    a reflection allowed: the depth-sign ambiguity) that maps the true rows onto them."""
    rows, true_rows = R[:, :2].reshape(-1, 3), R_true[:, :2].reshape(-1, 3)
    U, _, Vt = np.linalg.svd(true_rows.T @ rows)
    return np.abs(true_rows @ (U @ Vt) - rows).max()


@pytest.mark.parametrize("F, P, K", [(40, 12, 1), (60, 15, 2), (80, 20, 3)])
def test_a_noise_free_k_basis_sequence_is_recovered_exactly(F, P, K):
    """Rigid (K = 1) cameras to rounding; for K > 1 cameras to ~1e-6 and shapes to ~1e-7: the
    orthonormality residual is flat to first order along Xiao and Kanade's ambiguity directions
    (they turn each frame by its own small angle), so the refinement's final RMS residual of
    ~1e-14 pins the rotations only to about its square root."""
    W, S, R = k_basis_sequence(F, P, K, seed=K)
    result = bmm(W, K, **TIGHT)
    assert result.converged and result.K == K
    assert camera_rows_error(result.rotations, R) < (1e-13 if K == 1 else 1e-5)
    # one global alignment (a reflection allowed) for the whole sequence: no per-frame flips
    assert metrics.akhter_error(result.S, S) < 1e-6
    assert metrics.e3d(result.S, S, "orthogonal") < 1e-6
    assert result.reprojection_error.max() < 1e-6 * np.abs(W).max()
    np.testing.assert_allclose(result.S, np.einsum("fij,fpj->fpi", result.rotations, result.S_world), atol=1e-12)


def test_the_shape_step_alone_takes_known_cameras():
    W, S, R = k_basis_sequence(60, 15, 2, seed=3)
    S_world, info = shapes_from_rotations(W, R, 2, tol=1e-7)
    assert info["converged"]
    np.testing.assert_allclose(np.einsum("fij,fpj->fpi", R, S_world), S, atol=1e-5)
    with pytest.raises(ConfigError, match=r"rotations must have shape \(F, 3, 3\) = \(60, 3, 3\); got \(60, 2, 3\)"):
        shapes_from_rotations(W, R[:, :2], 2)
    with pytest.raises(ConfigError, match="first two rows of every rotation must be orthonormal"):
        shapes_from_rotations(W, 2 * R, 2)


def test_the_input_centroid_is_returned_and_removed():
    W, S, _ = k_basis_sequence(40, 12, 2)
    shift = np.random.default_rng(1).standard_normal((40, 1, 2)) * 10
    result = bmm(W + shift, 2)
    np.testing.assert_allclose(result.centroid, (W + shift).mean(1))
    np.testing.assert_allclose(result.S.mean(1), 0, atol=1e-10)
    assert metrics.e3d(result.S, S, "orthogonal") < 1e-5  # the default tolerances


@settings(max_examples=8)
@given(seed=st.integers(0, 10 ** 6), K=st.integers(1, 3), noise=st.sampled_from([0.0, 0.02]),
       scale=st.sampled_from([1e-3, 1.0, 1e3]))
def test_rotations_are_rotations_and_w_equals_rs_without_truncation(seed, K, noise, scale):
    F, P = 30, 10
    W, _, _ = k_basis_sequence(F, P, K, seed=seed, noise=noise)
    with warnings.catch_warnings():
        warnings.simplefilter("error", BMMNotConverged)  # converged, or the test fails
        result = bmm(W * scale, K, project_rank=False)
    R = result.rotations
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # the shape step solves W = R S exactly (S_i = R_i^T W_i + r3_i z_i^T): x, y are the input
    np.testing.assert_allclose(result.S[..., :2], (W - W.mean(1, keepdims=True)) * scale, atol=1e-9 * scale)
    assert result.reprojection_error.max() < 1e-9 * scale


def test_runs_are_deterministic():
    """No randomness, and the same numbers from one call to the next (SciPy's MINPACK, used at
    first, was not: its ends moved by 1e-7 between calls with identical inputs)."""
    W, _, _ = k_basis_sequence(40, 12, 2, noise=0.01)
    a, b = bmm(W, 2), bmm(W, 2)
    assert np.array_equal(a.S, b.S) and np.array_equal(a.rotations, b.rotations)


def test_equal_tracks_in_another_memory_layout_give_the_same_answer():
    # what W[:, keep] returns: the same numbers, other strides. BLAS rounds differently there,
    # and on this slow-camera take the ADMM steps carried it to 1e-2 in S.
    from nrsfm_models.data.mocap import mocap_sequence
    from nrsfm_models.resources import sequence_path

    W = mocap_sequence(sequence_path("cmu_mocap_bvh/scaled_131_01.bvh"), every=4, seed=0, degrees_per_frame=1.0).W
    strided = W[:, np.ones(W.shape[1], bool)]
    assert np.array_equal(W, strided) and W.strides != strided.strides
    assert np.array_equal(bmm(W).S, bmm(strided).S)


def test_the_default_rank_needs_no_ground_truth_and_finds_the_true_one():
    for K in (1, 2, 3):
        W, _, _ = k_basis_sequence(60, 20, K, seed=K)
        assert default_rank(W) == K
        assert bmm(W).K == K
    # real tracks have no exact rank; the rule stays within what BMM can take
    yoga = load_sequence("akhter_yoga")
    assert 1 <= default_rank(yoga) <= max_rank(yoga.n_frames, yoga.n_points)


@pytest.mark.parametrize("bad, K, error, message", [
    (np.zeros((10, 8)), 1, ConfigError, r"W_or_tracks must have shape \(F, P, 2\); got \(10, 8\) \(a paper-layout"),
    (np.zeros((10, 8, 3)), 1, ConfigError, r"W_or_tracks must have shape \(F, P, 2\); got \(10, 8, 3\)"),
    ("tracks.npz", 1, ConfigError, r"W_or_tracks must be a Sequence or a numeric \(F, P, 2\) array"),
    (np.full((10, 8, 2), np.nan), 1, DataError, "W_or_tracks has 160 non-finite value"),
    (np.ones((10, 8, 2)), 1, DataError, "single point per frame"),
    (np.zeros((2, 8, 2)), 1, ConfigError, "2 frames and 8 points, too few for BMM"),
    (np.random.default_rng(0).standard_normal((30, 10, 2)), 0, ConfigError,
     r"K must be in 1\.\.3 for 30 frames and 10 points"),
    (np.random.default_rng(0).standard_normal((30, 10, 2)), 4, ConfigError, r"K must be in 1\.\.3"),
    (np.random.default_rng(0).standard_normal((30, 10, 2)), 2.0, ConfigError, "K .* must be an integer; got 2.0"),
])
def test_bad_input_is_a_clear_error(bad, K, error, message):
    with pytest.raises(error, match=message):
        bmm(bad, K)


def test_missing_points_are_refused_by_name():
    W, S, _ = k_basis_sequence(30, 10, 1)
    mask = np.ones((30, 10), bool)
    mask[3, 4] = False
    with pytest.raises(DataError, match="'mine' has 1 missing point.* BMM needs every point in every frame"):
        bmm(Sequence("mine", W, mask, S), 1)


def test_an_unconverged_step_warns_and_says_so():
    W, _, _ = k_basis_sequence(40, 12, 2, noise=0.01)
    with pytest.warns(BMMNotConverged, match="nuclear-norm shape step did not converge"):
        result = bmm(W, 2, shape_max_iter=3)
    assert not result.converged and not result.diagnostics["shape"]["converged"]
    assert result.diagnostics["shape"]["iterations"] == 3


def test_the_cli_reconstructs_a_short_bundled_sequence(tmp_path, capsys):
    """``nrsfm baseline`` on the first 60 frames of a bundled Akhter copy (with its ground truth),
    written as the user's own .npz, and by its bundled name with a K it refuses."""
    seq = load_sequence("akhter_yoga")
    short = tmp_path / "yoga60.npz"
    np.savez(short, W=seq.W[:60], S=seq.S[:60])
    out = tmp_path / "out" / "bmm.npz"
    main(["baseline", "--method", "bmm", str(short), "--K", "3", "--out", str(out), "--csv", str(tmp_path / "s.csv")])
    printed = capsys.readouterr()
    assert "against the ground truth: Akhter/Dai" in printed.out and "e3D" in printed.out
    assert "K = 3 (--K)" in printed.err
    with np.load(out) as r:
        assert r["S"].shape == (60, 41, 3) and r["rotations"].shape == (60, 3, 3) and int(r["K"]) == 3
        assert bool(r["converged"])
        # the export is in the input's image coordinates, up to the rank-K truncation's error
        assert np.abs(r["S"][..., :2] - seq.W[:60]).mean() < 3 * r["reprojection_error"].mean() + 1e-12
    assert (tmp_path / "s.csv").read_text().startswith("frame,point,X,Y,Z,observed")
    with pytest.raises(SystemExit) as stop:
        main(["baseline", "akhter_yoga", "--K", "14", "--out", str(tmp_path / "x.npz")])
    assert stop.value.code == 2 and "K must be in 1..13" in capsys.readouterr().err


def test_yoga_at_dai_et_al_s_k_matches_our_measurement():
    """Regression: yoga at K = 10 (Dai et al.'s choice; they published 0.1150), measured at
    0.1385 by Dai et al.'s protocol (world frame) and 0.0359 in the camera frame
    (benchmarks/results/bmm_validation.md); a changed solver that moves either by more than
    0.005 fails here."""
    seq = load_sequence("akhter2008/yoga.mat")
    result = bmm(seq, 10)
    assert result.converged
    assert abs(metrics.akhter_error(result.S_world, seq.extras["S_world"]) - 0.1385) < 0.005
    assert abs(metrics.akhter_error(result.S, seq.S) - 0.0359) < 0.005
