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
from nrsfm_models.data.occlusion import occluded
from nrsfm_models.evaluation import (frame_signs_summary, reconstruct_sequence, reprojection_in_units, score,
                                    with_frame_signs)
from nrsfm_models.frame_signs import MIRROR
from nrsfm_models.reference_signs import chained_unsure_signs, factorisation_signs, signs_from_reference
from test_nrsfm_frame_signs import FrameMirroringOracle, _body, _flip_pattern, _mirror
from helpers import with_points_hidden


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
    result = factorisation_signs(given_shapes, mask, tracks, missing="common")
    assert result.missing == "common" and result.filled == 0
    assert torch.equal(result.points, mask.bool().all(0)) and int(result.points.sum()) == S.shape[1] - 2
    assert torch.equal(result.signs < 0, torch.as_tensor(flip))


def test_where_every_point_is_missing_somewhere_the_filled_tracks_decide():
    # moving occlusion leaves no point seen in every frame: BMM gets each missing point at the
    # model's reprojection (here the true one) and each frame is compared over its visible points
    S = _body()
    flip = _flip_pattern(len(S), [(12, 10), (40, 5)])
    mask = torch.ones(S.shape[:2])
    mask[torch.arange(60), torch.arange(60) % 12] = 0
    tracks = _tracks(S)
    tracks[mask == 0] = 0.0
    given_shapes = _mirror(S, flip)
    for missing in ("fill", "common, else fill"):
        result = factorisation_signs(given_shapes, mask, tracks, reprojection=_tracks(S), missing=missing)
        assert result.missing == "fill" and result.filled == 60 and bool(result.points.all())
        assert torch.equal(result.signs < 0, torch.as_tensor(flip))
    assert factorisation_signs(given_shapes, mask, tracks, reprojection=_tracks(S), missing="common") is None
    assert factorisation_signs(given_shapes, mask, tracks) is None  # no reprojection: nothing to fill with


def test_common_else_fill_puts_points_seen_in_every_frame_before_filled_ones():
    S = _body()
    mask = torch.ones(S.shape[:2])
    mask[10:40, :3] = 0  # a group hidden for long: the other nine points are seen throughout
    misleading = _tracks(S) + 5.0  # a model's wild guesses at the hidden points
    common_first = factorisation_signs(S, mask, _tracks(S), reprojection=misleading, missing="common, else fill")
    assert common_first.missing == "common" and int(common_first.points.sum()) == 9 and common_first.filled == 0
    by_default = factorisation_signs(S, mask, _tracks(S), reprojection=misleading)  # MISSING, chosen on development
    assert by_default.missing == importlib.import_module("nrsfm_models.reference_signs").MISSING == "fill"
    assert by_default.filled == 90
    filled = factorisation_signs(S, mask, _tracks(S), reprojection=misleading, missing="fill")
    assert filled.missing == "fill" and filled.filled == 90
    complete = factorisation_signs(S, torch.ones(S.shape[:2]), _tracks(S), reprojection=misleading, missing="fill")
    assert complete.missing == "none" and complete.filled == 0


def test_what_a_hidden_point_holds_never_reaches_its_frame():
    # NaN at hidden points (what a caller may pass) must not spoil the visible ones' comparison
    S = _body()
    flip = _flip_pattern(len(S), [(12, 10)])
    mask = torch.ones(S.shape[:2])
    mask[torch.arange(60), torch.arange(60) % 12] = 0
    given_shapes = _mirror(S, flip).clone()
    given_shapes[mask == 0] = float("nan")
    result = factorisation_signs(given_shapes, mask, _tracks(S), reprojection=_tracks(S), missing="fill")
    assert result.correlation.isfinite().all()
    assert torch.equal(result.signs < 0, torch.as_tensor(flip))


def test_the_reprojection_is_put_onto_the_observed_points_before_it_fills_a_gap():
    # the network has no translation output: its reprojection is centred on the observed points
    # only approximately, and a per-frame offset must not carry over to the filled points
    S = _body()
    seq = occluded(_sequence(S), "random10")
    after = reconstruct_sequence(SeeingOracle(seq, 16, 8, ()), seq, 16, frame_signs="none")
    shifted = dict(after, camera_shape=after["camera_shape"].clone())
    shifted["camera_shape"][..., :2] += torch.linspace(-0.3, 0.3, 60)[:, None, None]
    np.testing.assert_allclose(reprojection_in_units(shifted, seq), _tracks(S), atol=1e-5)


def test_filling_never_touches_a_visible_point():
    S = _body()
    mask = torch.ones(S.shape[:2])
    mask[5:9, 3] = 0
    wrong_everywhere_visible = _tracks(S) + 100.0 * (mask[..., None] > 0).numpy()
    a = factorisation_signs(S, mask, _tracks(S), reprojection=wrong_everywhere_visible, missing="fill")
    b = factorisation_signs(S, mask, _tracks(S), reprojection=_tracks(S), missing="fill")
    assert torch.equal(a.signs, b.signs) and torch.allclose(a.correlation, b.correlation, equal_nan=True)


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
    with pytest.raises(ValueError, match="missing must be one of"):
        factorisation_signs(torch.zeros(5, 4, 3), torch.ones(5, 4), np.zeros((5, 4, 2)), missing="drop")
    with pytest.raises(ValueError, match="reprojection must have"):
        factorisation_signs(torch.zeros(5, 4, 3), torch.zeros(5, 4), np.zeros((5, 4, 2)), reprojection=np.zeros((5, 4)))
    with pytest.raises(ValueError, match="mask must have shape"):
        signs_from_reference(torch.zeros(5, 4, 3), torch.zeros(5, 4, 3), mask=torch.ones(5, 3))


def _sequence(S):
    S = S.numpy()
    return Sequence("body", S[..., :2].copy(), np.ones(S.shape[:2], bool), S)


def test_reconstruction_takes_each_frames_sign_from_the_factorisation():
    S = _body()
    seq = _sequence(S)
    after = reconstruct_sequence(FrameMirroringOracle(seq, 16, 8, set(range(20, 29))), seq, 16)
    assert after["frame_sign_rule"] == "factorisation"
    assert re.fullmatch(r"depth signs: from BMM on 12 points \(K = 2, converged; median "
                        r"\|depth correlation\| with the model 0\.9\d\); 9 of 60 frames flipped; BMM's depth is "
                        r"0\.6\d+ times the model's \(--depth-spread sequence would scale to it\)", frame_signs_summary(after))
    assert score(after, seq)["mirrored_fraction"] == 0.0
    assert metrics.akhter_error(after["pred"], after["gt"]) < 1e-5
    assert torch.equal(after["frame_signs"] < 0, torch.arange(60).ge(20) & torch.arange(60).lt(29))
    # the mirrored frames' cameras stay proper rotations
    assert torch.allclose(torch.linalg.det(after["rotation"]), torch.ones(60))


def test_reconstruction_falls_back_to_the_mean_shape_without_points_seen_throughout(monkeypatch):
    # with BMM restricted to the points seen in every frame, moving occlusion leaves it nothing
    monkeypatch.setattr(importlib.import_module("nrsfm_models.reference_signs"), "MISSING", "common")
    S = _body()
    seq = _sequence(S)
    seq = with_points_hidden(seq, (np.arange(60), np.arange(60) % 12))
    after = reconstruct_sequence(FrameMirroringOracle(seq, 16, 8, set(range(20, 29))), seq, 16)
    assert after["frame_sign_rule"] == "mean_shape"
    assert frame_signs_summary(after).startswith("depth signs: from the sequence's GPA mean shape (BMM gave no")
    assert frame_signs_summary(after, "mean_shape").endswith("mean shape; 9 of 60 frames flipped")
    assert torch.equal(after["frame_signs"] < 0, torch.arange(60).ge(20) & torch.arange(60).lt(29))
    with pytest.raises(ValueError, match="frame_signs must be one of"):
        reconstruct_sequence(FrameMirroringOracle(seq, 16, 8, ()), seq, 16, frame_signs=True)


class SeeingOracle(FrameMirroringOracle):
    """FrameMirroringOracle that also knows where the hidden points are: each window's ground
    truth, normalised as the windows are (visible centroid, window scale), for every point."""

    def __init__(self, sequence, window, stride, frames):
        super().__init__(sequence, window, stride, frames)
        from nrsfm_models import stitching
        from nrsfm_models.data import windows_at

        starts = stitching.window_starts(sequence.n_frames, window, stride)
        scale = windows_at(sequence, window, starts).scale
        for i, start in enumerate(starts):
            S, seen = sequence.S[start:start + window], sequence.mask[start:start + window, :, None]
            centroid = (S * seen).sum(1, keepdims=True) / seen.sum(1, keepdims=True)
            truth = torch.as_tensor((S - centroid) / float(scale[i]), dtype=self.truth.dtype)
            mirrored = [f - start for f in frames if start <= f < start + window]
            truth[mirrored, :, 2] *= -1
            self.truth[i] = truth


@pytest.mark.parametrize("pattern", ["random10", "block"])
def test_an_occluded_sequence_takes_its_signs_from_bmm_on_the_filled_tracks(pattern):
    S = _body()
    seq = occluded(_sequence(S), pattern)
    assert not seq.mask.all(0).all()
    model = SeeingOracle(seq, 16, 8, set(range(20, 29)))
    after = reconstruct_sequence(model, seq, 16)
    # undoing the windows' normalisation must give back the true tracks, hidden points included
    assert np.allclose(reprojection_in_units(after, seq), _tracks(S), atol=1e-6)
    hidden = int((~seq.mask).sum())
    assert after["frame_sign_rule"] == "factorisation"
    # by default (reference_signs.MISSING) the hidden points are filled in, whether or not some
    # points stay seen throughout (block: half of them)
    assert f"{hidden} missing positions at the model's reprojection" in frame_signs_summary(after)
    assert score(after, seq)["mirrored_fraction"] == 0.0
    if pattern == "block":  # with observed points first, BMM runs on the six seen in every frame
        common_first = with_frame_signs(reconstruct_sequence(model, seq, 16, frame_signs="none"), seq,
                                        "factorisation", missing="common, else fill")
        assert "from BMM on the 6 points seen in every frame" in frame_signs_summary(common_first)
        assert score(common_first, seq)["mirrored_fraction"] == 0.0


@pytest.mark.parametrize("missing", ["common", "fill", "common, else fill"])
def test_a_missing_point_policy_reaches_the_fallback_too(missing):
    # the policy belongs to the factorisation: the mean-shape rule, asked for directly or as the
    # fallback where BMM gives nothing, must not trip over it
    from nrsfm_models.evaluation import with_frame_signs

    S = _body()
    seq = _sequence(S)
    seq = with_points_hidden(seq, (np.arange(60), np.arange(60) % 12))
    unsigned = reconstruct_sequence(SeeingOracle(seq, 16, 8, set(range(20, 29))), seq, 16, frame_signs="none")
    direct = with_frame_signs(unsigned, seq, "mean_shape", missing=missing)
    assert direct["frame_sign_rule"] == "mean_shape"
    via = with_frame_signs(unsigned, seq, "factorisation", missing=missing)
    assert via["frame_sign_rule"] == ("mean_shape" if missing == "common" else "factorisation")
    assert torch.equal(via["frame_signs"] < 0, torch.arange(60).ge(20) & torch.arange(60).lt(29))


@settings(max_examples=30, deadline=None)
@given(unsure=st.lists(st.booleans(), min_size=40, max_size=40), wrong=st.lists(st.booleans(), min_size=40, max_size=40))
def test_unsure_frames_chained_to_their_neighbours_take_the_true_sign(unsure, wrong):
    """A slowly moving body: consecutive frames' depths agree, so every frame BMM was unsure
    about gets its sign from the sure frames through its neighbours, whatever it had."""
    S = _body(F=40)
    unsure = torch.tensor(unsure)
    if bool(unsure.all()):
        unsure[17] = False
    truth = torch.ones(40, dtype=torch.float64)
    given_signs = torch.where(unsure & torch.tensor(wrong), -1.0, 1.0).to(torch.float64)
    chained = chained_unsure_signs(S, torch.ones(40, 12, dtype=torch.bool), given_signs, unsure)
    assert torch.equal(chained, truth)
    assert torch.equal(chained[~unsure], given_signs[~unsure])  # sure frames are never touched


def test_chaining_leaves_frames_it_cannot_compare_and_needs_a_sure_frame():
    S = _body(F=10).clone()
    visible = torch.ones(10, 12, dtype=torch.bool)
    S[4, 2] = float("nan")  # a non-finite point: its frame keeps its sign, and so does the next
    signs = torch.tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    unsure = torch.zeros(10, dtype=torch.bool)
    unsure[[4, 5]] = True
    assert torch.equal(chained_unsure_signs(S, visible, signs, unsure), signs)
    S = _body(F=10)
    assert torch.equal(chained_unsure_signs(S, visible, -torch.ones(10, dtype=torch.float64), torch.ones(10, dtype=torch.bool)),
                       -torch.ones(10, dtype=torch.float64))  # no sure frame: nothing to chain from
    with pytest.raises(ValueError, match="unsure must be one of"):
        factorisation_signs(S, visible, _tracks(S), unsure="nearest")
