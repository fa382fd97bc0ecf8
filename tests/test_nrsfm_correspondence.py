"""Marker orders of one skeleton (nrsfm_models/data/correspondence.py): the layout test, the
permutation search, the stored order for stretch, and reordering a sequence."""
from __future__ import annotations

import numpy as np
import pytest

from nrsfm_models.data import Sequence
from nrsfm_models.data.correspondence import (MARKER_ORDERS, SAME_LAYOUT_CORRELATION, distance_profile,
                                              layout_correlation, marker_permutation, reordered)
from nrsfm_models.data.sequence import DataError
from nrsfm_models.training import load_sequence


def _S(name):
    return load_sequence(name).S


def test_the_layout_correlation_tells_one_order_from_another():
    pickup, yoga = _S("akhter_pickup"), _S("akhter_yoga")
    assert layout_correlation(pickup, yoga) > SAME_LAYOUT_CORRELATION  # two motions, one marker order
    shuffled = pickup[:, np.random.default_rng(0).permutation(41)]
    assert layout_correlation(pickup, shuffled) < 0.5
    assert layout_correlation(pickup, _S("akhter_dance")) == 0.0  # 41 against 75 points
    assert layout_correlation(_S("akhter_drink"), pickup) < 0.5
    assert layout_correlation(_S("akhter_stretch"), yoga) < 0.5


def test_a_shuffled_sequence_is_put_back_in_order():
    pickup = _S("akhter_pickup")
    shuffle = np.random.default_rng(1).permutation(41)
    order, correlation = marker_permutation(pickup, pickup[:, shuffle], starts=20)
    assert correlation == pytest.approx(1.0)
    np.testing.assert_array_equal(pickup[:, shuffle][:, list(order)], pickup)


def test_the_stored_order_puts_stretch_in_pickups_and_yogas_order():
    order = MARKER_ORDERS["akhter_stretch"]
    assert sorted(order) == list(range(41))
    stretch = _S("akhter_stretch")
    for name in ("akhter_pickup", "akhter_yoga"):
        assert layout_correlation(_S(name), stretch, order) > SAME_LAYOUT_CORRELATION
    # the search that found it finds it again, and nothing better
    reference = (distance_profile(_S("akhter_pickup")) + distance_profile(_S("akhter_yoga"))) / 2
    found, correlation = marker_permutation(reference, stretch, starts=30)
    assert found == order and correlation == pytest.approx(layout_correlation(reference, stretch, order))


def test_a_stretch_in_pickups_order_keeps_its_handedness():
    # a left-right swap of the markers would be a mirror image: the mean shapes must fit each
    # other better by a rotation than by a reflection
    def mean_shape(S):
        S = S - S.mean(1, keepdims=True)
        M = S[0]
        for _ in range(5):
            aligned = []
            for f in S:
                U, _, Vt = np.linalg.svd(f.T @ M)
                aligned.append(f @ (U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt))
            M = np.mean(aligned, 0)
        return M / np.linalg.norm(M)

    def residual(A, B, sign):
        U, _, Vt = np.linalg.svd(A.T @ B)
        return np.linalg.norm(A @ (U @ np.diag([1, 1, sign * np.sign(np.linalg.det(U @ Vt))]) @ Vt) - B)

    stretch = load_sequence("akhter_stretch")
    A = mean_shape(reordered(stretch, MARKER_ORDERS["akhter_stretch"]).extras["S_world"])
    B = mean_shape(load_sequence("akhter_pickup").extras["S_world"])
    assert residual(A, B, 1) < residual(A, B, -1)


def test_reordering_moves_every_per_point_array_and_the_bones():
    rng = np.random.default_rng(2)
    S = rng.normal(size=(6, 5, 3))
    mask = rng.random((6, 5)) > 0.2
    mask[:, 0] = True
    seq = Sequence("toy", S[..., :2], mask, S, extras={"S_world": S + 1, "edges": [(0, 1), (1, 4)], "fps": 30})
    order = [4, 0, 3, 1, 2]
    out = reordered(seq, order, name="toy_reordered")
    assert out.name == "toy_reordered" and out.extras["fps"] == 30
    np.testing.assert_array_equal(out.W, seq.W[:, order])
    np.testing.assert_array_equal(out.mask, seq.mask[:, order])
    np.testing.assert_array_equal(out.S, S[:, order])
    np.testing.assert_array_equal(out.extras["S_world"], S[:, order] + 1)
    assert out.extras["edges"] == [(1, 3), (3, 0)]  # old points 0, 1, 4 are now at 1, 3, 0
    with pytest.raises(DataError, match="permutation of the 5 points"):
        reordered(seq, [0, 1, 2, 3, 3])


def test_shapes_with_missing_points_or_too_few_points_are_refused_by_name():
    S = np.random.default_rng(3).normal(size=(5, 6, 3))
    holed = S.copy()
    holed[2, 3] = np.nan
    with pytest.raises(DataError, match="non-finite values"):
        layout_correlation(S, holed)
    with pytest.raises(DataError, match="non-finite values"):
        marker_permutation(S, holed, starts=1)
    with pytest.raises(DataError, match="at least one frame and two points"):
        distance_profile(S[:, :1])
    with pytest.raises(DataError, match=r"shape \(F, P, 3\)"):
        distance_profile(S[0])
