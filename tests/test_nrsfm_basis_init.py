"""basis_init="bmm" (nrsfm_models/models/basis_init.py): the shape model BMM gives on the
training tracks, in the windows' units, written into the predictor's last layer."""
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nrsfm_models import config
from nrsfm_models.config import TrainConfig
from nrsfm_models.data import Sequence
from nrsfm_models.data.sequence import DataError
from nrsfm_models.errors import ConfigError
from nrsfm_models.models.basis_init import MIN_COMPLETE_FRAMES, classical_shape_model, set_shape_model
from nrsfm_models.models.predictor import C3DPOPredictor
from nrsfm_models.checkpoint import load_weights
from nrsfm_models.training import train


def turning_sequence(F=60, P=12, K=1, seed=0, step_deg=30.0):
    """Noise-free orthographic tracks of a K-basis shape under a camera turning ~step_deg per
    frame; returns the Sequence and the world-frame shapes (F, P, 3), centred per frame."""
    rng = np.random.default_rng(seed)
    basis = rng.standard_normal((K, P, 3))
    coef = 0.3 * rng.standard_normal((F, K))
    coef[:, 0] = 1.0  # the first basis shape is the mean
    world = np.einsum("fk,kpj->fpj", coef, basis)
    world -= world.mean(1, keepdims=True)
    steps = Rotation.from_rotvec(np.radians(step_deg) * rng.standard_normal((F, 3)) / np.sqrt(3))
    R = [Rotation.random(random_state=seed)]
    for i in range(1, F):
        R.append(steps[i] * R[-1])
    S = np.einsum("fij,fpj->fpi", np.stack([r.as_matrix() for r in R]), world)
    return Sequence("turning", S[..., :2], np.ones((F, P), bool), S), world


def orthogonal_residual(A, B):
    """|A - B O| / |B| for the best orthogonal O (a reflection allowed: BMM's depth sign)."""
    U, _, Vt = np.linalg.svd(B.T @ A)
    return np.linalg.norm(A - B @ (U @ Vt)) / np.linalg.norm(B)


def window_units(W):
    centred = W - W.mean(1, keepdims=True)
    return np.sqrt((centred ** 2).sum() / (W.shape[0] * W.shape[1]))


def test_a_rigid_sequence_gives_its_shape_as_the_mean_and_no_deformation():
    sequence, world = turning_sequence(K=1)
    mean, basis = classical_shape_model([sequence], n_basis=3)
    assert mean.shape == (12, 3) and basis.shape == (3, 12, 3)
    assert orthogonal_residual(mean, world[0] / window_units(sequence.W)) < 1e-5  # in the windows' units
    assert np.abs(basis).max() < 1e-5 * np.abs(mean).max()


def test_a_deforming_sequence_is_spanned_by_the_mean_and_the_basis():
    sequence, world = turning_sequence(F=80, P=15, K=2, seed=1)
    mean, basis = classical_shape_model([sequence], n_basis=2)
    truth = world / window_units(sequence.W)
    # every true frame lies (up to one orthogonal matrix, found from the first) in mean + span(basis)
    B = basis.reshape(2, -1).T
    worst = 0.0
    for shape in truth:
        U, _, Vt = np.linalg.svd(shape.T @ mean)  # the frame's pose against the mean
        posed = (shape @ (U @ Vt)).reshape(-1)
        coefficients = np.linalg.lstsq(B, posed - mean.reshape(-1), rcond=None)[0]
        worst = max(worst, np.linalg.norm(mean.reshape(-1) + B @ coefficients - posed) / np.linalg.norm(posed))
    assert worst < 1e-2
    # each column is one standard deviation of the deformation along its direction
    total = ((truth - truth.mean(0)) ** 2).sum() / len(truth)
    assert (basis ** 2).sum() <= total * 1.5


def test_frames_with_missing_points_are_left_out_and_too_few_complete_frames_are_refused():
    sequence, _ = turning_sequence(F=60)
    mask = sequence.mask.copy()
    mask[::3, 4] = False  # every third frame misses a point
    gappy = Sequence("gappy", sequence.W, mask)
    kept = Sequence("kept", sequence.W[mask.all(1)], mask[mask.all(1)])
    for got, expected in zip(classical_shape_model([gappy], 2), classical_shape_model([kept], 2)):
        np.testing.assert_array_equal(got, expected)
    few = np.ones_like(mask)
    few[MIN_COMPLETE_FRAMES:, 0] = False
    classical_shape_model([Sequence("enough", sequence.W, few)], 2)
    few[MIN_COMPLETE_FRAMES - 1, 0] = False
    with pytest.raises(DataError, match=f"basis_init='bmm': few has {MIN_COMPLETE_FRAMES - 1} frames with every point"):
        classical_shape_model([Sequence("few", sequence.W, few)], 2)


def test_several_sequences_share_one_mean_whatever_reflection_bmm_gives_each(monkeypatch):
    import importlib

    a, world = turning_sequence(seed=2)
    b = Sequence("again", a.W[::-1] * 3.0, a.mask)  # the same body, three times the size, in reverse
    truth = world[0] / window_units(a.W)
    mean, _ = classical_shape_model([a, b], n_basis=2)
    assert orthogonal_residual(mean, truth) < 1e-5  # each in its own units
    # BMM fixes each sequence's depth reflection on its own; mirror the second one's answer
    bmm_module = importlib.import_module("nrsfm_models.baselines.bmm")
    real, calls = bmm_module.bmm, []

    def mirrored_second(W, *args, **kwargs):
        result = real(W, *args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            result.S[..., 2] *= -1
        return result

    monkeypatch.setattr(bmm_module, "bmm", mirrored_second)
    mean, _ = classical_shape_model([a, b], n_basis=2)
    assert orthogonal_residual(mean, truth) < 1e-5  # not the average of a body and its mirror image


def test_set_shape_model_writes_mean_and_basis_and_checks_sizes():
    predictor = C3DPOPredictor(12, n_basis=3, width=32)
    sequence, _ = turning_sequence(K=2, seed=3)
    mean, basis = classical_shape_model([sequence], n_basis=3)
    set_shape_model(predictor.shape_basis, mean, basis)
    coefficients = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, -2.0]], dtype=torch.float64)
    shapes = predictor.shape_basis.double()(coefficients).detach().view(2, 12, 3).numpy()
    np.testing.assert_allclose(shapes[0], mean, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(shapes[1], mean + basis[0] - 2 * basis[2], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="a basis of 2 shapes of 12 points"):
        set_shape_model(predictor.shape_basis, mean, basis[:2])


def test_the_option_is_checked_recorded_and_trains(tmp_path):
    with pytest.raises(ConfigError, match="basis_init must be one of"):
        TrainConfig(basis_init="pca")
    assert config.ADDED_LATER["basis_init"] == "random"  # every run before it started near zero
    cfg = TrainConfig(sequence="akhter_yoga", steps=2, batch=4, width=32, out_dir=str(tmp_path / "run"),
                      log_every=100, plots=False, basis_init="bmm")
    assert np.isfinite(train(cfg, progress=False)["akhter_error"])
    assert json.loads((tmp_path / "run" / "config.json").read_text())["basis_init"] == "bmm"
    from nrsfm_models.data.tracks import load_sequence

    mean, _ = classical_shape_model([load_sequence("akhter_yoga")], cfg.n_basis)
    bias = load_weights(tmp_path / "run" / "model.pt")["predictor.shape_basis.bias"].double().numpy()
    assert np.abs(mean).max() > 0.5  # a real shape, where the default start is zero
    assert np.abs(bias - mean.reshape(-1)).max() < 2 * 2.5e-3  # two Adam steps of lr 1e-3 from the mean


def test_a_non_finite_bmm_answer_is_refused_by_name(monkeypatch):
    import importlib

    bmm_module = importlib.import_module("nrsfm_models.baselines.bmm")  # the package exports the function
    sequence, _ = turning_sequence()
    real = bmm_module.bmm

    def broken(W, *args, **kwargs):
        result = real(W, *args, **kwargs)
        result.S[3, 2, 1] = np.nan
        return result

    monkeypatch.setattr(bmm_module, "bmm", broken)
    with pytest.raises(DataError, match="BMM's reconstruction of turning is not finite"):
        classical_shape_model([sequence], 2)


def test_an_unconverged_alignment_warns(monkeypatch):
    from nrsfm_models.models import basis_init

    real = basis_init.procrustes.gpa
    monkeypatch.setattr(basis_init.procrustes, "gpa",
                        lambda *a, **k: real(*a, **k)._replace(converged=torch.tensor(False)))
    with pytest.warns(RuntimeWarning, match="the GPA of BMM's shapes stopped after"):
        classical_shape_model([turning_sequence()[0]], 2)


def test_an_unconverged_bmm_warns_by_sequence(monkeypatch):
    import importlib

    bmm_module = importlib.import_module("nrsfm_models.baselines.bmm")
    real = bmm_module.bmm

    def unconverged(W, *args, **kwargs):
        result = real(W, *args, **kwargs)
        result.converged = False
        return result

    monkeypatch.setattr(bmm_module, "bmm", unconverged)
    with pytest.warns(RuntimeWarning, match="BMM did not converge on turning"):
        classical_shape_model([turning_sequence()[0]], 2)
