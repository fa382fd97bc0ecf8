"""Metrics against hand-computed cases and against the e3D of Akhter's own reconstructions."""
import math

import pytest
import torch

from nrsfm_models import metrics
from nrsfm_models.data import load_akhter_mat
from nrsfm_models.resources import bundled_path

from procrustes.testing import random_rotations


def test_mpjpe_hand_case_and_flip():
    gt = torch.tensor([[[0.0, 0, 1], [0, 0, -1]]])  # one frame, two points
    assert metrics.mpjpe_best_flip(gt, gt) == 0.0
    assert metrics.mpjpe_best_flip(gt * torch.tensor([1.0, 1, -1]), gt) == 0.0  # depth flip forgiven
    shifted = gt + torch.tensor([5.0, 0, 0])  # translation removed by centring
    assert metrics.mpjpe_best_flip(shifted, gt) == 0.0
    pred = torch.tensor([[[1.0, 0, 1], [-1, 0, -1]]])
    assert metrics.mpjpe_best_flip(pred, gt) == pytest.approx(1.0)


def test_stress_hand_case():
    gt = torch.tensor([[[0.0, 0, 0], [3, 0, 0], [0, 4, 0]]])  # distances 3, 4, 5
    pred = torch.tensor([[[0.0, 0, 0], [2, 0, 0], [0, 4, 0]]])  # distances 2, 4, sqrt(20)
    expected = (1 + 0 + (5 - math.sqrt(20))) / 3
    assert metrics.stress(pred, gt) == pytest.approx(expected)
    assert metrics.stress(gt @ random_rotations(1)[0].float().mT, gt) == pytest.approx(0.0, abs=1e-6)


def test_e3d_variants():
    gt = torch.randn(5, 7, 3, dtype=torch.float64)
    assert metrics.e3d(gt, gt) == 0.0
    assert metrics.e3d(2 * gt, gt) == pytest.approx(1.0)
    assert metrics.e3d(gt * metrics.FLIP_Z, gt, align="flip") == pytest.approx(0.0)
    rotated = gt @ random_rotations(5, seed=1).mT
    assert metrics.e3d(rotated, gt, align="rotation") == pytest.approx(0.0, abs=1e-12)
    assert metrics.e3d(rotated, gt) > 0.1
    mirrored = rotated * metrics.FLIP_Z  # a reflection no rotation undoes
    assert metrics.e3d(mirrored, gt, align="rotation") > 0.1
    assert metrics.e3d(mirrored, gt, align="orthogonal") == pytest.approx(0.0, abs=1e-12)
    assert metrics.e3d(rotated, gt, align="orthogonal") == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="align must be"):
        metrics.e3d(gt, gt, align="similarity")


def test_akhter_error_is_invariant_to_one_global_rotation_and_reflection():
    gt = torch.randn(6, 9, 3, dtype=torch.float64)
    gt = gt - gt.mean(-2, keepdim=True)
    Q = random_rotations(1, seed=2)[0] * torch.tensor([1.0, 1.0, -1.0])
    assert metrics.akhter_error(gt @ Q.mT, gt) == pytest.approx(0.0, abs=1e-12)
    assert metrics.akhter_error(gt @ random_rotations(6, seed=3).mT, gt) > 0.1  # per-frame rotations are not forgiven


# Akhter et al.'s own reconstructions (Shat) against S, recorded in the project's reference
# notes (e3D raw, e3D after a per-frame rotation, Akhter/Dai metric).
SHAT = {"drink": (0.0160, 0.0141, 0.0250), "pickup": (0.1419, 0.0362, 0.2369), "stretch": (0.0669, 0.0505, 0.1088),
        "yoga": (0.0964, 0.0319, 0.1625), "dance": (0.2214, 0.1872, 0.2956)}


@pytest.mark.parametrize("name", sorted(SHAT))
def test_akhter_shat_reference_values(name):
    seq = load_akhter_mat(bundled_path(f"akhter2008/{name}.mat"))
    S, Shat = torch.tensor(seq.extras["S_world"]), torch.tensor(seq.extras["S_akhter_recon"])
    raw, rot, akhter = SHAT[name]
    assert metrics.e3d(Shat, S) == pytest.approx(raw, abs=5e-5)
    assert metrics.e3d(Shat, S, align="rotation") == pytest.approx(rot, abs=5e-5)
    assert metrics.akhter_error(Shat, S) == pytest.approx(akhter, abs=5e-5)


def test_mirrored_frames_finds_a_mirrored_segment():
    gt = torch.randn(10, 7, 3, dtype=torch.float64)
    pred = gt.clone()
    pred[3:6] = pred[3:6] * metrics.FLIP_Z
    assert metrics.mirrored_frames(pred, gt).nonzero().flatten().tolist() == [3, 4, 5]
    assert not metrics.mirrored_frames(gt * metrics.FLIP_Z, gt).any()  # a mirrored sequence is one alignment away


def test_akhter_error_of_a_flat_reconstruction_is_one_number():
    # A flat prediction (depth 0) makes the 3 x 3 least-squares fit rank-deficient; the metric
    # must still give the same answer every call (torch.linalg.lstsq did not: 0.546 or 2.78).
    gen = torch.Generator().manual_seed(0)
    gt = torch.randn(60, 20, 3, generator=gen, dtype=torch.float64)
    flat = gt.clone()
    flat[..., 2] = 0
    values = {metrics.akhter_error(flat, gt) for _ in range(20)}
    assert len(values) == 1
    # and it equals the fit restricted to the two observed axes, done by hand
    rows = gt.permute(0, 2, 1)
    s = rows.std(dim=-1, unbiased=False).mean()
    g = ((rows - rows.mean(-1, keepdim=True)) / s).permute(1, 0, 2).reshape(3, -1)
    p = (flat.permute(0, 2, 1) / s).permute(1, 0, 2).reshape(3, -1)
    Y2 = torch.linalg.lstsq(p[:2].T, g.T).solution.T  # (3, 2): the full-rank part
    U, _, Vh = torch.linalg.svd(torch.cat([Y2, torch.zeros(3, 1, dtype=torch.float64)], 1))
    aligned = ((U @ Vh) @ p).reshape(3, 60, 20).permute(1, 0, 2)
    expected = (aligned - g.reshape(3, 60, 20).permute(1, 0, 2)).norm(dim=1).mean().item()
    assert values.pop() == pytest.approx(expected, rel=1e-10)
