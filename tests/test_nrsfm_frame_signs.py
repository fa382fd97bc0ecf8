"""One depth sign per frame, chosen without ground truth (nrsfm_models/frame_signs.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nrsfm_models import metrics
from nrsfm_models.data import Sequence
from nrsfm_models.evaluation import reconstruct_sequence, score
from nrsfm_models.frame_signs import MIRROR, consistent_frame_signs
from test_nrsfm_stitching import MirroringOracle


def _body(F=60, P=12, deformation=0.15, seed=0):
    """(F, P, 3) camera-frame shapes of one asymmetric, slowly deforming body seen by a camera
    that turns about two axes."""
    rng = np.random.default_rng(seed)
    base, bend = rng.normal(size=(P, 3)), rng.normal(size=(P, 3))
    t = np.linspace(0, 2 * np.pi, F)
    shapes = base[None] + deformation * np.sin(t)[:, None, None] * bend[None]
    a, b = 0.03 * np.arange(F), 0.3 * np.sin(t)
    Ry = np.stack([[[np.cos(x), 0, np.sin(x)], [0, 1, 0], [-np.sin(x), 0, np.cos(x)]] for x in a])
    Rx = np.stack([[[1, 0, 0], [0, np.cos(x), -np.sin(x)], [0, np.sin(x), np.cos(x)]] for x in b])
    S = np.einsum("fij,fpj->fpi", Rx @ Ry, shapes)
    return torch.as_tensor(S - S.mean(1, keepdims=True))


def _mirror(S, flip):
    return torch.where(torch.as_tensor(flip)[:, None, None], S * MIRROR, S)


def _flip_pattern(F, blocks):
    flip = np.zeros(F, bool)
    for start, length in blocks:
        flip[start:start + length] = True
    return flip


@settings(max_examples=25, deadline=None)
@given(blocks=st.lists(st.tuples(st.integers(0, 59), st.integers(1, 12)), max_size=3))
def test_mirrored_frames_are_found_for_any_pattern(blocks):
    S = _body()
    flip = _flip_pattern(len(S), blocks)
    result = consistent_frame_signs(_mirror(S, flip))
    assert result.converged
    fixed = _mirror(_mirror(S, flip), (result.signs < 0).numpy())
    # one body again, up to the global sign nothing can tell
    assert min(float((fixed * torch.tensor([1.0, 1.0, s], dtype=S.dtype) - S).abs().max()) for s in (1, -1)) < 1e-12
    # the global sign stays the model's: the minority is flipped
    assert int((result.signs < 0).sum()) * 2 <= len(S)


def test_a_consistent_reconstruction_is_left_alone():
    S = _body(deformation=0.4, seed=3)
    result = consistent_frame_signs(S)
    assert (result.signs > 0).all() and result.iterations == 1
    assert (result.residual[:, 1] > result.residual[:, 0]).all()


def test_planar_frames_keep_the_models_sign():
    # A flat frame fits the mean equally well either way: no evidence, no flip.
    S = _body(F=30)
    S[10:14, :, 2] = 0.0
    flip = _flip_pattern(30, [(10, 2), (20, 3)])
    result = consistent_frame_signs(_mirror(S, flip))
    assert (result.signs[10:14] > 0).all()
    assert (result.signs[20:23] < 0).all() and (result.signs[23:] > 0).all()


def test_unseen_points_take_no_part_even_as_nan():
    S = _body()
    mask = torch.ones(S.shape[:2])
    mask[::3, 2] = 0
    mask[5, :4] = 0
    X = _mirror(S, _flip_pattern(len(S), [(30, 8)])).clone()
    X[mask == 0] = float("nan")
    result = consistent_frame_signs(X, mask)
    assert torch.equal(result.signs < 0, torch.as_tensor(_flip_pattern(len(S), [(30, 8)])))
    assert torch.isfinite(result.residual).all()
    # NaN where the mask says visible (a model's bad output) is not read as a point at 0:
    # the same answer as with those points masked
    Y = X.clone()
    Y[mask == 0] = 1.0
    Y[::3, 5] = float("nan")
    hidden = mask.clone()
    hidden[::3, 5] = 0
    torch.testing.assert_close(consistent_frame_signs(Y, torch.ones_like(mask) * (mask > 0)).residual,
                               consistent_frame_signs(Y, hidden).residual)


def test_float32_input_and_scale_do_not_matter():
    S = _body() * 1e3
    flip = _flip_pattern(len(S), [(7, 9)])
    a = consistent_frame_signs(_mirror(S, flip).float())
    b = consistent_frame_signs(_mirror(S, flip) * 1e-6)
    assert torch.equal(a.signs, b.signs) and torch.equal(a.signs < 0, torch.as_tensor(flip))


@pytest.mark.parametrize("args, message", [
    ((torch.zeros(5, 4, 2),), "camera_shape must have shape"),
    ((torch.zeros(5, 4, 3), torch.ones(5, 3)), "mask must have shape"),
])
def test_bad_input_names_the_argument(args, message):
    with pytest.raises(ValueError, match=message):
        consistent_frame_signs(*args)
    with pytest.raises(ValueError, match="margin"):
        consistent_frame_signs(torch.zeros(5, 4, 3), margin=1.0)


def _sequence(S):
    S = S.numpy()
    return Sequence("body", S[..., :2].copy(), np.ones(S.shape[:2], bool), S)


class FrameMirroringOracle(MirroringOracle):
    """The ground truth of each window with some frames of the sequence mirrored: what a model
    that drifts into the mirror solution inside a window returns."""

    def __init__(self, sequence, window, stride, frames):
        super().__init__(sequence, window, stride, ())
        from nrsfm_models import stitching

        starts = stitching.window_starts(sequence.n_frames, window, stride)
        for i, start in enumerate(starts):
            for f in frames:
                if start <= f < start + window:
                    self.truth[i, f - start, :, 2] *= -1


def test_reconstruction_repairs_frames_mirrored_inside_windows():
    seq = _sequence(_body())
    model = FrameMirroringOracle(seq, 16, 8, set(range(20, 29)))
    before = reconstruct_sequence(model, seq, 16, frame_signs="none")
    after = reconstruct_sequence(model, seq, 16, frame_signs="mean_shape")
    assert after["frame_sign_rule"] == "mean_shape"
    assert score(before, seq)["mirrored_fraction"] > 0.1
    assert score(after, seq)["mirrored_fraction"] == 0.0
    assert metrics.akhter_error(after["pred"], after["gt"]) < 1e-5
    assert torch.equal(after["frame_signs"] < 0, torch.arange(60).ge(20) & torch.arange(60).lt(29))
    # the mirrored frames' cameras stay proper rotations
    assert torch.allclose(torch.linalg.det(after["rotation"]), torch.ones(60))


def test_a_gradual_drift_into_the_mirror_solution_is_undone():
    # What a trained model did on yoga (seed 0 of the report): over a few frames its depth
    # passes through zero into the mirror image, stays there for longer than a window, and comes
    # back. Half of the frames end up mirrored, so the mean of all of them fits both signs.
    S = _body(F=120, deformation=0.1, seed=5)
    depth_sign = torch.ones(120, dtype=S.dtype)
    ramp = torch.cos(torch.linspace(0, torch.pi, 8, dtype=S.dtype))
    depth_sign[26:34], depth_sign[34:86], depth_sign[86:94] = ramp, -1.0, -ramp
    drifted = S.clone()
    drifted[..., 2] *= depth_sign[:, None]
    without_memory = consistent_frame_signs(drifted, memory=0)
    result = consistent_frame_signs(drifted)
    assert result.applied
    clearly = depth_sign.abs() > 0.5  # the frames that are not flat in the middle of the drift
    got = torch.where(result.signs[clearly] > 0, depth_sign[clearly], -depth_sign[clearly])
    assert (got > 0).all() or (got < 0).all()  # one chirality throughout, up to the global sign
    # the model's majority sign is kept
    assert int((result.signs < 0).sum()) * 2 <= 120
    # the descent alone, from the model's signs, does not find it
    wrong = torch.where(without_memory.signs[clearly] > 0, depth_sign[clearly], -depth_sign[clearly])
    assert not ((wrong > 0).all() or (wrong < 0).all())


@pytest.mark.parametrize("F, P", [(1, 5), (3, 2), (3, 3)])
def test_too_few_frames_or_points_give_no_evidence_and_no_error(F, P):
    # a single frame has nothing to agree with, and three points or fewer are always planar
    # (a mirror image is then a rotation): the model's signs stay
    result = consistent_frame_signs(torch.randn(F, P, 3, generator=torch.Generator().manual_seed(F + P)))
    assert (result.signs > 0).all() and not result.applied


def test_frames_with_nothing_visible_keep_the_sign_before_them():
    S = _body(F=40)
    mask = torch.ones(S.shape[:2])
    mask[10:13] = 0
    flip = _flip_pattern(40, [(20, 6)])
    result = consistent_frame_signs(_mirror(S, flip), mask)
    assert torch.equal(result.signs < 0, torch.as_tensor(flip))
