"""depth_spread.py: scaling each frame's depth to BMM's magnitude, and why it is not the default."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nrsfm_models.depth_spread import DEPTH_SPREAD_RULES, FRAME_LIMITS, depth_norms, rescaled_depth, spread_factors
from nrsfm_models.evaluation import frame_signs_summary, reconstruct_sequence, with_depth_spread
from nrsfm_models.stitching import centred_depth

from test_nrsfm_frame_signs import _body, _sequence
from test_nrsfm_stitching import MirroringOracle


def _reference_factors(ours, reference, rule):
    """A plain loop over frames of what spread_factors computes."""
    usable = [i for i in range(len(ours)) if math.isfinite(ours[i]) and math.isfinite(reference[i])
              and ours[i] > 0 and reference[i] > 0]
    if rule == "none" or not usable:
        return [1.0] * len(ours)
    if rule == "sequence":
        c = math.hypot(*(reference[i] for i in usable)) / math.hypot(*(ours[i] for i in usable))
        return [c if math.isfinite(c) else 1.0] * len(ours)
    return [min(max(reference[i] / ours[i], FRAME_LIMITS[0]), FRAME_LIMITS[1]) if i in usable else 1.0
            for i in range(len(ours))]


# subnormal spreads included: their squares underflow
spreads = st.lists(st.one_of(st.floats(0.0, 10.0), st.just(5e-324), st.just(float("nan")), st.just(float("inf"))),
                   min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(data=st.data(), rule=st.sampled_from(DEPTH_SPREAD_RULES))
def test_factors_match_a_plain_loop(data, rule):
    ours = data.draw(spreads)
    reference = data.draw(st.lists(st.floats(0.0, 10.0), min_size=len(ours), max_size=len(ours)))
    got = spread_factors(torch.tensor(ours, dtype=torch.float64), torch.tensor(reference, dtype=torch.float64), rule)
    np.testing.assert_allclose(got.numpy(), _reference_factors(ours, reference, rule), rtol=1e-12)
    assert torch.isfinite(got).all()


def test_rescaled_depth_scales_only_the_centred_depth_and_ignores_unseen_points():
    S = _body(F=6, P=7).double()
    mask = torch.ones(6, 7, dtype=torch.bool)
    mask[2, 3] = False
    S_hidden = S.clone()
    S_hidden[2, 3] = float("nan")  # an unseen point may hold anything
    factors = torch.tensor([1.0, 0.5, 2.0, 1.5, 0.8, 1.0], dtype=torch.float64)
    out = rescaled_depth(S_hidden, mask, factors)
    seen = mask[..., None].expand_as(S)
    assert torch.equal(out[..., :2][seen[..., :2]], S_hidden[..., :2][seen[..., :2]])
    before, after = centred_depth(S_hidden.nan_to_num(), mask), centred_depth(out.nan_to_num(), mask)
    torch.testing.assert_close(after, before * factors[:, None])
    assert torch.isfinite(out[mask]).all()
    torch.testing.assert_close(depth_norms(out, mask), depth_norms(S_hidden, mask) * factors)


def test_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="rule must be one of"):
        spread_factors(torch.ones(3), torch.ones(3), "median")
    with pytest.raises(ValueError, match="model_spread and reference_spread"):
        spread_factors(torch.ones(3), torch.ones(4), "sequence")
    with pytest.raises(ValueError, match="camera_shape must have shape"):
        rescaled_depth(torch.zeros(3, 4, 2), torch.ones(3, 4), torch.ones(3))
    with pytest.raises(ValueError, match="factors"):
        rescaled_depth(torch.zeros(3, 4, 3), torch.ones(3, 4), torch.ones(2))
    with pytest.raises(ValueError, match="depth_spread must be one of"):
        reconstruct_sequence(None, _sequence(_body(F=20)), 16, depth_spread="bmm")


def test_the_rules_take_bmms_depth_magnitude_and_the_default_keeps_the_models():
    seq = _sequence(_body())
    model = MirroringOracle(seq, 16, 8, ())  # returns the truth of every window
    kept = reconstruct_sequence(model, seq, 16)
    assert kept["depth_spread_rule"] == "none" and torch.equal(kept["depth_factors"], torch.ones(60, dtype=torch.float64))
    ref = kept["frame_sign_reference"]
    in_units = lambda r: r["pred"].double() * r["scale"].double()[:, None, None]  # noqa: E731
    ours = depth_norms(in_units(kept), ref.compared)
    per_frame = with_depth_spread(kept, seq, "frame")
    assert per_frame["depth_spread_rule"] == "frame"
    torch.testing.assert_close(depth_norms(in_units(per_frame), ref.compared),
                               (ref.spread / ours).clamp(*FRAME_LIMITS) * ours)
    whole = with_depth_spread(kept, seq, "sequence")
    torch.testing.assert_close(depth_norms(in_units(whole), ref.compared).norm(), ref.spread.norm())
    # The reason the default is "none": BMM's nuclear-norm step flattens what a narrow camera arc
    # leaves open, so an exact reconstruction would be made worse (protocol.depth_spread_rules)
    factor = float(whole["depth_factors"][0])
    assert 0.5 < factor < 0.8
    assert kept["bmm_depth_ratio"] == pytest.approx(factor, rel=1e-12)  # reported, though not applied
    assert f"BMM's depth is {factor:.3g} times the model's" in frame_signs_summary(kept)
    assert "depth scaled by" in frame_signs_summary(whole)
