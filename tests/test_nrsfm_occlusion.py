"""Visibility masks for measuring what missing points cost (nrsfm_models/data/occlusion.py)."""
from __future__ import annotations

import numpy as np
import pytest

from nrsfm_models.data import Sequence
from nrsfm_models.data.occlusion import occluded, occlusion_mask


def test_random_occlusion_hides_about_a_tenth_and_is_seeded():
    mask = occlusion_mask(400, 30, "random10", seed=3)
    assert abs((~mask).mean() - 0.1) < 0.01
    np.testing.assert_array_equal(mask, occlusion_mask(400, 30, "random10", seed=3))
    assert not np.array_equal(mask, occlusion_mask(400, 30, "random10", seed=4))


def test_block_occlusion_hides_two_quarters_of_the_points_for_half_the_frames_each():
    mask = occlusion_mask(100, 40, "block")
    assert (~mask[25:75, :10]).all() and mask[:25, :10].all() and mask[75:, :10].all()
    assert (~mask[:50, 10:20]).all() and mask[50:, 10:20].all()
    assert mask[:, 20:].all()
    assert mask.all(0).sum() == 20  # half the points stay seen in every frame


def test_occluded_keeps_earlier_gaps_and_the_truth():
    rng = np.random.default_rng(0)
    S = rng.normal(size=(20, 8, 3))
    mask = np.ones((20, 8), bool)
    mask[3, 7] = False
    seq = occluded(Sequence("toy", S[..., :2].copy(), mask, S), "random10")
    assert not seq.mask[3, 7] and (seq.W[~seq.mask] == 0).all()
    np.testing.assert_array_equal(seq.S, S)
    np.testing.assert_array_equal(seq.W[seq.mask], S[..., :2][seq.mask])


def test_unknown_pattern_names_the_choices():
    with pytest.raises(ValueError, match="random10, block"):
        occlusion_mask(10, 10, "stripes")
