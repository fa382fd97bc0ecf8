"""One depth sign per frame from a whole-sequence factorisation (nrsfm_models/reference_signs.py)."""
from __future__ import annotations

import importlib
import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nrsfm_models import metrics
from nrsfm_models.data import Sequence
from nrsfm_models.evaluation import frame_signs_summary, reconstruct_sequence, score
from nrsfm_models.frame_signs import MIRROR
from nrsfm_models.reference_signs import factorisation_signs, signs_from_reference
from test_nrsfm_frame_signs import FrameMirroringOracle, _body, _flip_pattern, _mirror


def _tracks(S):
    return S[..., :2].numpy().copy()


def _agrees_up_to_global_sign(signs, flip):
    wrong = signs < 0
    return torch.equal(wrong, torch.as_tensor(flip)) or torch.equal(wrong, ~torch.as_tensor(flip))


@settings(max_examples=10, deadline=None)
@given(blocks=st.lists(st.tuples(st.integers(0, 59), st.integers(1, 12)), max_size=3))
def test_mirrored_frames_are_found_for_any_pattern(blocks):
    S = _body()
    flip = _flip_pattern(len(S), blocks)
    result = factorisation_signs(_mirror(S, flip), torch.ones(S.shape[:2]), _tracks(S))
    assert result is not None and result.converged
    assert torch.equal(result.signs < 0, torch.as_tensor(flip)) or int(flip.sum()) * 2 == len(S)
    # BMM's nuclear norm is a surrogate: its depths are close to the truth, not equal
    assert (result.correlation.abs() > 0.8).all()


def test_the_models_majority_sign_is_kept():
    # BMM leaves one global reflection open; the one most frames agree with is taken, so
    # the minority (the first 20 of 60 frames) is flipped whichever sign the majority has
    S = _body()
    minority = _flip_pattern(len(S), [(0, 20)])
    for shapes in (_mirror(S, minority), _mirror(S, ~minority)):
        result = factorisation_signs(shapes, torch.ones(S.shape[:2]), _tracks(S))
        assert torch.equal(result.signs < 0, torch.as_tensor(minority))


def test_margin_keeps_frames_the_reference_barely_distinguishes():
    shape = torch.zeros(4, 4, 3)
    shape[..., 2] = torch.tensor([1.0, -1.0, 0.0, 0.0])
    reference = shape.clone()
    reference[1, :, 2] = torch.tensor([-0.1, 0.1, 3.0, -3.0])  # weakly anti-correlated
    reference[2, :, 2] *= -1  # clearly anti-correlated
    signs, correlation = signs_from_reference(shape, reference, margin=0.2)
    weak = -0.2 / (2 ** 0.5 * (0.02 + 18) ** 0.5)
    torch.testing.assert_close(correlation, torch.tensor([1.0, weak, -1.0, 1.0], dtype=torch.float64))
    assert signs.tolist() == [1.0, 1.0, -1.0, 1.0]
    assert signs_from_reference(shape, reference, margin=0.0)[0].tolist() == [1.0, -1.0, -1.0, 1.0]
    # the reference's global reflection does not matter
    assert torch.equal(signs_from_reference(shape, reference * MIRROR.float(), margin=0.2)[0], signs)


def test_a_frame_without_depth_or_with_nan_keeps_its_sign():
    S = _body(F=30)
    flip = _flip_pattern(30, [(5, 3)])
    given_shapes = _mirror(S, flip).clone()
    given_shapes[20, :, 2] = 0.0
    given_shapes[22, 3] = float("nan")
    result = factorisation_signs(given_shapes, torch.ones(S.shape[:2]), _tracks(S))
    assert torch.equal(result.signs < 0, torch.as_tensor(flip))
    assert result.correlation[[20, 22]].isnan().all()


def test_with_points_missing_the_points_seen_in_every_frame_decide():
    S = _body()
    flip = _flip_pattern(len(S), [(12, 10), (40, 5)])
    mask = torch.ones(S.shape[:2])
    mask[::4, 2] = 0
    mask[30:33, 7] = 0
    tracks = _tracks(S)
    tracks[mask == 0] = 0.0  # what a Sequence holds where a point is missing
    given_shapes = _mirror(S, flip).clone()
    given_shapes[mask == 0] = float("nan")
    result = factorisation_signs(given_shapes, mask, tracks)
    assert torch.equal(result.points, mask.bool().all(0)) and int(result.points.sum()) == S.shape[1] - 2
    assert torch.equal(result.signs < 0, torch.as_tensor(flip))


def test_no_reference_where_bmm_cannot_run():
    S = _body(F=30)
    sparse = torch.ones(S.shape[:2])
    sparse[torch.arange(30), torch.arange(30) % 12] = 0  # every point missing somewhere
    assert factorisation_signs(S, sparse, _tracks(S)) is None
    tiny = S[:2, :3]  # two frames of three points: too few for any basis
    assert factorisation_signs(tiny, torch.ones(2, 3), _tracks(tiny)) is None
    noise = torch.randn(30, 6, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    result = factorisation_signs(noise, torch.ones(30, 6), _tracks(noise))  # may or may not fit: never an error
    assert result is None or result.signs.shape == (30,)


def test_the_factorisation_is_computed_once_per_set_of_tracks(monkeypatch):
    bmm_module = importlib.import_module("nrsfm_models.baselines.bmm")

    calls = []
    real = bmm_module.bmm
    monkeypatch.setattr(bmm_module, "bmm", lambda *a, **k: calls.append(1) or real(*a, **k))
    S = _body(F=40, seed=7)
    for _ in range(3):
        factorisation_signs(S, torch.ones(S.shape[:2]), _tracks(S))
    assert len(calls) == 1
    factorisation_signs(S, torch.ones(S.shape[:2]), _tracks(S) * 2.0)
    assert len(calls) == 2


@pytest.mark.parametrize("args, message", [
    ((torch.zeros(5, 4, 2), torch.zeros(5, 4, 3)), "camera_shape must have shape"),
    ((torch.zeros(5, 4, 3), torch.zeros(5, 3, 3)), "reference must have"),
])
def test_bad_input_names_the_argument(args, message):
    with pytest.raises(ValueError, match=message):
        signs_from_reference(*args)
    with pytest.raises(ValueError, match="margin"):
        signs_from_reference(torch.zeros(5, 4, 3), torch.zeros(5, 4, 3), margin=1.0)
    with pytest.raises(ValueError, match="tracks must have shape"):
        factorisation_signs(torch.zeros(5, 4, 3), torch.ones(5, 4), np.zeros((5, 4, 3)))
    with pytest.raises(ValueError, match="mask must have shape"):
        factorisation_signs(torch.zeros(5, 4, 3), torch.ones(5, 3), np.zeros((5, 4, 2)))


def _sequence(S):
    S = S.numpy()
    return Sequence("body", S[..., :2].copy(), np.ones(S.shape[:2], bool), S)


def test_reconstruction_takes_each_frames_sign_from_the_factorisation():
    S = _body()
    seq = _sequence(S)
    after = reconstruct_sequence(FrameMirroringOracle(seq, 16, 8, set(range(20, 29))), seq, 16)
    assert after["frame_sign_rule"] == "factorisation"
    assert re.fullmatch(r"depth signs: from BMM on 12 points seen in every frame \(K = 2, converged; median "
                        r"\|depth correlation\| with the model 0\.9\d\); 9 of 60 frames flipped", frame_signs_summary(after))
    assert score(after, seq)["mirrored_fraction"] == 0.0
    assert metrics.akhter_error(after["pred"], after["gt"]) < 1e-5
    assert torch.equal(after["frame_signs"] < 0, torch.arange(60).ge(20) & torch.arange(60).lt(29))
    # the mirrored frames' cameras stay proper rotations
    assert torch.allclose(torch.linalg.det(after["rotation"]), torch.ones(60))


def test_reconstruction_falls_back_to_the_mean_shape_without_points_seen_throughout():
    S = _body()
    seq = _sequence(S)
    seq.mask[np.arange(60), np.arange(60) % 12] = False
    after = reconstruct_sequence(FrameMirroringOracle(seq, 16, 8, set(range(20, 29))), seq, 16)
    assert after["frame_sign_rule"] == "mean_shape"
    assert frame_signs_summary(after).startswith("depth signs: from the sequence's GPA mean shape (BMM gave no")
    assert frame_signs_summary(after, "mean_shape").endswith("mean shape; 9 of 60 frames flipped")
    assert torch.equal(after["frame_signs"] < 0, torch.arange(60).ge(20) & torch.arange(60).lt(29))
    with pytest.raises(ValueError, match="frame_signs must be one of"):
        reconstruct_sequence(FrameMirroringOracle(seq, 16, 8, ()), seq, 16, frame_signs=True)
