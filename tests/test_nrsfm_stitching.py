"""Overlapping windows with one depth sign (nrsfm_models/stitching.py)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nrsfm_models import metrics, stitching
from nrsfm_models.data import Sequence, windows_at
from nrsfm_models.evaluation import reconstruct_sequence, reprojection_in_units, score
from helpers import with_points_hidden


def _sequence(F=50, P=9, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(P, 3))
    t = np.linspace(0, 3, F)[:, None, None]
    S = base[None] * (1 + 0.2 * np.sin(t + np.arange(3)))  # a slowly deforming body
    R = np.stack([np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
                  for a in 0.02 * np.arange(F)])
    S_cam = np.einsum("fij,fpj->fpi", R, S)
    S_cam -= S_cam.mean(1, keepdims=True)
    return Sequence("toy", S_cam[..., :2].copy(), np.ones((F, P), bool), S_cam)


class MirroringOracle(torch.nn.Module):
    """Returns each window's ground truth, mirrored in the windows whose index is in `flipped`:
    a model that is right up to NRSfM's sign ambiguity, chosen per window."""

    def __init__(self, sequence, window, stride, flipped):
        super().__init__()
        starts = stitching.window_starts(sequence.n_frames, window, stride)
        self.truth = windows_at(sequence, window, starts).S
        self.flipped = set(flipped)

    def forward(self, W, mask, with_gpa=False):
        assert W.shape[0] == len(self.truth)
        out = self.truth.clone()
        for i in self.flipped:
            out[i, ..., 2] *= -1
        return {"camera_shape": out, "rotation": torch.eye(3).expand(*out.shape[:2], 3, 3).clone()}


@pytest.mark.parametrize("F, window", [(50, 16), (64, 16), (37, 10)])
def test_window_starts_cover_every_frame(F, window):
    starts = stitching.window_starts(F, window, window // 2)
    covered = np.zeros(F, bool)
    for s in starts:
        covered[s:s + window] = True
    assert covered.all() and starts[0] == 0 and starts[-1] + window == F


def test_owners_pick_each_frame_once_from_its_most_central_window():
    starts = stitching.window_starts(40, 10, 5)
    which, pos = stitching.owners(40, 10, starts)
    assert ((pos >= 0) & (pos < 10)).all()
    frames = torch.as_tensor(starts)[which] + pos
    assert torch.equal(frames, torch.arange(40))
    assert (torch.minimum(pos, 9 - pos)[5:-5] >= 2).all()  # interior frames stay off the edges


@settings(max_examples=20, deadline=None)
@given(flipped=st.sets(st.integers(0, 5)))
def test_chained_signs_undo_any_pattern_of_mirrored_windows(flipped):
    seq = _sequence()
    model = MirroringOracle(seq, 16, 8, flipped)
    recon = reconstruct_sequence(model, seq, 16)
    assert metrics.mirrored_frames(recon["pred"], recon["gt"], recon["mask"]).sum() == 0
    # Mirrored as a whole or not at all: the error is the oracle's (zero) up to the global sign.
    err = min((recon["pred"] * torch.tensor([1.0, 1.0, s]) - recon["gt"]).abs().max() for s in (1.0, -1.0))
    assert err < 1e-5


def test_without_overlap_mirrored_windows_stay_mirrored():
    # The failure the chaining fixes: tiled windows give no shared frames to compare (with the
    # per-frame signs off, which would repair this too: test_nrsfm_frame_signs.py).
    seq = _sequence()
    model = MirroringOracle(seq, 16, 16, {1})
    recon = reconstruct_sequence(model, seq, 16, overlap=False, frame_signs="none")
    assert score(recon, seq)["mirrored_fraction"] > 0.2
    fixed = reconstruct_sequence(MirroringOracle(seq, 16, 8, {1, 2}), seq, 16, frame_signs="none")
    assert score(fixed, seq)["mirrored_fraction"] == 0.0


def test_mirroring_keeps_rotations_proper_and_xy_unchanged():
    R = torch.linalg.qr(torch.randn(2, 4, 3, 3, dtype=torch.float64))[0]
    R = R * torch.linalg.det(R).sign()[..., None, None]
    shape = torch.randn(2, 4, 5, 3, dtype=torch.float64)
    cam = shape @ R.mT
    windowed = {"camera_shape": cam, "pred": cam.clone(), "rotation": R}
    out = stitching.mirror_windows(windowed, torch.tensor([1.0, -1.0]))
    torch.testing.assert_close(out["camera_shape"][..., :2], cam[..., :2])
    torch.testing.assert_close(out["camera_shape"][1, ..., 2], -cam[1, ..., 2])
    assert torch.allclose(torch.linalg.det(out["rotation"]), torch.ones(2, 4, dtype=torch.float64))
    # The mirrored camera shape is a mirrored canonical shape seen by the new camera.
    D = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(out["camera_shape"][1], (shape[1] @ D) @ out["rotation"][1].mT)


class FrameMatchingOracle(torch.nn.Module):
    """Finds each input frame in the sequence (the frame whose centred xy, up to one scale, it
    is) and returns that frame's ground truth: right for windows of any frames in any order.
    The depth of the windows whose index is in ``flipped[k]`` on the k-th call is mirrored: a
    model right up to the sign, chosen per window and per call."""

    def __init__(self, sequence, flipped):
        super().__init__()
        self.W = torch.as_tensor(sequence.W - sequence.W.mean(1, keepdims=True))
        self.S = torch.as_tensor(sequence.S - sequence.S.mean(1, keepdims=True))
        self.flipped, self.calls = flipped, 0

    def forward(self, W, mask, with_gpa=False):
        frames = W.double().flatten(-2)  # (N, F, 2P)
        library = self.W.flatten(-2)  # (T, 2P)
        scale = (frames @ library.T) / library.square().sum(-1)  # best scale of each library frame
        residual = (frames[..., None, :] - scale[..., None] * library).square().sum(-1)
        best = residual.argmin(-1)
        out = self.S[best] * torch.gather(scale, -1, best[..., None])[..., None]
        for i in self.flipped.get(self.calls, ()):
            if i < len(out):
                out[i, ..., 2] *= -1
        self.calls += 1
        out = out.to(W.dtype)
        return {"camera_shape": out, "rotation": torch.eye(3).expand(*out.shape[:2], 3, 3).clone()}


@pytest.mark.parametrize("dilation", [2, 3])
@pytest.mark.parametrize("flipped", [{}, {1: {0, 1, 2, 3, 4, 5}}, {0: {2}, 1: {0, 1, 2, 3, 4, 5}, 2: {1}}])
def test_dilated_reconstruction_gives_interleaved_subsequences_one_sign(dilation, flipped):
    seq = _sequence(F=60)
    model = FrameMatchingOracle(seq, flipped)
    recon = reconstruct_sequence(model, seq, 8, frame_signs="none", dilation=dilation)
    assert model.calls == dilation  # one pass over each subsequence of frames r, r + d, ...
    assert recon["pred"].shape == (60, 9, 3) and recon["residue_signs"].shape == (dilation,)
    assert score(recon, seq)["mirrored_fraction"] == 0.0
    err = min((recon["pred"] * torch.tensor([1.0, 1.0, s]) - recon["gt"]).abs().max() for s in (1.0, -1.0))
    assert err < 1e-4
    # every frame is its own: the observed xy come back in frame order
    windows = windows_at(seq, 60, [0])
    torch.testing.assert_close(recon["W"] * recon["scale"][:, None, None], windows.W[0] * windows.scale[0], atol=1e-4, rtol=0)
    # and the model's reprojection, undone into the tracks' units frame by frame, is the tracks
    np.testing.assert_allclose(reprojection_in_units(recon, seq), seq.W, atol=1e-5)
    # a sequence too short for windows of frames d apart is reconstructed with closer frames
    short = reconstruct_sequence(FrameMatchingOracle(seq, {}), seq, 32, frame_signs="none", dilation=dilation)
    assert short["residue_signs"].shape == (1,) and score(short, seq)["mirrored_fraction"] == 0.0


def test_a_dilated_subsequence_with_nothing_observed_falls_back_to_consecutive_frames():
    seq = _sequence(F=60)
    seq = with_points_hidden(seq, np.s_[1::2])  # every odd frame unobserved: the second subsequence at d = 2 is empty
    recon = reconstruct_sequence(FrameMatchingOracle(seq, {}), seq, 8, frame_signs="none", dilation=2)
    assert recon["residue_signs"].shape == (1,) and recon["pred"].shape == (60, 9, 3)
