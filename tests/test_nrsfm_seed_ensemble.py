"""seed_ensemble.py: runs of the same tracks combined into one reconstruction, and the protocol
step that chooses how (protocol.seed_ensembles)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from nrsfm_models import cli, protocol
from nrsfm_models.seed_ensemble import (DEFAULT_RULE, EnsembleError, combine, combined_evaluation,
                                        combined_export)


def _depths(frames=6, points=5, seed=0):
    z = np.random.default_rng(seed).normal(size=(frames, points))
    return z - z.mean(1, keepdims=True)


def test_identical_runs_combine_to_themselves_with_no_disagreement():
    z = _depths()
    out = combine(np.stack([z, z, z]), np.ones(z.shape, bool))
    np.testing.assert_allclose(out.depth, z)
    assert (out.signs == 1).all() and (out.members == 3).all()
    np.testing.assert_allclose(out.disagreement, 0.0, atol=1e-12)


def test_a_frame_at_zero_depth_in_every_run_agrees_and_a_spread_about_zero_is_unbounded():
    z = _depths()
    z[2] = 0.0
    out = combine(np.stack([z, z, z]), np.ones(z.shape, bool))
    assert out.disagreement[2] == 0.0 and np.isfinite(out.disagreement).all()
    opposite = z.copy()
    opposite[4] = [1.0, -1.0, 0.0, 0.0, 0.0]
    other = opposite.copy()
    other[4] = [-1.0, 1.0, 0.0, 0.0, 0.0]
    # the two tie on frame 4 (their consensus there is zero), so neither is turned and their mean is zero
    out = combine(np.stack([opposite, other]), np.ones(z.shape, bool), rule="mean")
    assert (out.depth[4] == 0.0).all() and out.disagreement[4] == np.inf


def test_a_mirrored_run_is_turned_before_averaging_not_cancelled():
    z = _depths()
    noisy = [z + 0.01 * _depths(seed=i) for i in (1, 2)]
    out = combine(np.stack([z, -noisy[0], noisy[1]]), np.ones(z.shape, bool))
    assert (out.signs[1] == -1).all() and (out.signs[[0, 2]] == 1).all()
    assert np.abs(out.depth - z).max() < 0.02  # the unturned mean would be about z / 3


def test_a_frame_one_run_has_mirrored_takes_the_other_runs_sign():
    z = _depths()
    wrong = z.copy()
    wrong[3] *= -1
    out = combine(np.stack([z, wrong, z]), np.ones(z.shape, bool))
    assert out.signs[1, 3] == -1 and (np.delete(out.signs[1], 3) == 1).all()
    np.testing.assert_allclose(out.depth, z)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.lists(st.sampled_from([-1.0, 1.0]), min_size=3, max_size=3),
       st.lists(st.integers(0, 2), min_size=6, max_size=6))
def test_global_and_minority_frame_signs_never_change_the_combination(seed, global_signs, flipped):
    # member 0 keeps its frames; at each frame at most one of members 1, 2 is mirrored, and
    # each of them in fewer than half of its frames (else its mirror image is the majority)
    assume(flipped.count(1) < 3 and flipped.count(2) < 3)
    z = _depths(seed=seed)
    runs = []
    for i, g in enumerate(global_signs):
        frame_signs = np.array([-1.0 if (f == i and i > 0) else 1.0 for f in flipped])
        runs.append(z * g * frame_signs[:, None])
    out = combine(np.stack(runs), np.ones(z.shape, bool))
    np.testing.assert_allclose(out.depth, z * global_signs[0], atol=1e-12)


def test_a_non_finite_frame_is_left_out_of_that_frame_only():
    z = _depths()
    bad = z + 0.1
    bad[2, 1] = np.nan
    out = combine(np.stack([z, bad, z + 0.2]), np.ones(z.shape, bool))
    assert out.members[2] == 2 and (np.delete(out.members, 2) == 3).all()
    np.testing.assert_allclose(out.depth[2], z[2] + 0.1)  # the mean of z and z + 0.2
    np.testing.assert_allclose(np.delete(out.depth, 2, 0), np.delete(z + 0.1, 2, 0))
    nowhere = np.stack([z, z])
    nowhere[:, 4] = np.inf
    out = combine(nowhere, np.ones(z.shape, bool))
    assert out.members[4] == 0 and np.isnan(out.depth[4]).all() and np.isnan(out.disagreement[4])
    assert np.isfinite(out.depth[:4]).all()


def test_the_xy_of_unobserved_points_are_averaged_and_observed_ones_kept():
    z, W = _depths(), np.random.default_rng(5).normal(size=(6, 5, 2))
    mask = np.ones(z.shape, bool)
    mask[2, 3] = False
    runs = [_export(z, W), _export(z, W.copy())]
    runs[1]["W"] = W
    runs[1]["S"][2, 3, :2] += 1.0  # the second model predicts the hidden point elsewhere
    for r in runs:
        r["mask"] = mask
    S = combined_export(runs)["S"]
    np.testing.assert_allclose(S[2, 3, :2], W[2, 3] + 0.5)
    np.testing.assert_array_equal(S[mask][:, :2], W[mask])


def test_an_unobserved_point_decides_nothing_and_a_nan_there_drops_no_frame():
    z = _depths()
    mask = np.ones(z.shape, bool)
    mask[1, 0] = False
    other = z.copy()
    other[1, 0] = np.nan  # a depth where nothing was seen
    out = combine(np.stack([z, other]), mask)
    assert out.members[1] == 2
    np.testing.assert_allclose(out.depth[1, 1:], z[1, 1:])


def test_the_median_ignores_one_run_far_off():
    z = _depths()
    out = combine(np.stack([z, z + 0.01, z + 5.0]), np.ones(z.shape, bool), rule="median")
    np.testing.assert_allclose(out.depth, z + 0.01)
    mean = combine(np.stack([z, z + 0.01, z + 5.0]), np.ones(z.shape, bool), rule="mean")
    assert np.abs(mean.depth - z).min() > 1.0 and (out.disagreement > 1.0).all()


def test_bad_input_is_named():
    z = _depths()
    with pytest.raises(EnsembleError, match="rule must be one of"):
        combine(np.stack([z, z]), np.ones(z.shape, bool), rule="max")
    with pytest.raises(EnsembleError, match=r"depths must have shape \(runs, frames, points\)"):
        combine(z, np.ones(z.shape, bool))
    with pytest.raises(EnsembleError, match=r"mask must have shape \(frames, points\)"):
        combine(np.stack([z, z]), np.ones((2, 2), bool))


def _export(z, W):
    S = np.concatenate([W, z[..., None]], -1)
    return {"S": S, "W": W, "mask": np.ones(z.shape, bool), "scale": np.ones(len(z)), "centroid": np.zeros((len(z), 2))}


def test_exports_of_other_tracks_are_refused_and_the_cli_writes_the_combination(tmp_path, capsys):
    z, W = _depths(), np.random.default_rng(3).normal(size=(6, 5, 2))
    with pytest.raises(EnsembleError, match="not of the same tracks"):
        combined_export([_export(z, W), _export(z, W + 1)])
    paths = []
    for i, depth in enumerate((z, -z * 1.1, z * 0.9)):
        paths.append(tmp_path / f"r{i}.npz")
        np.savez(paths[-1], **_export(depth, W))
    out = tmp_path / "combined.npz"
    cli.main(["combine", *map(str, paths), "--out", str(out)])
    with np.load(out) as data:
        np.testing.assert_allclose(data["S"][..., 2], z)
        np.testing.assert_array_equal(data["S"][..., :2], W)
        assert data["member_signs"].tolist()[1] == [-1.0] * 6 and str(data["ensemble_rule"]) == DEFAULT_RULE
    assert "100.0%" in capsys.readouterr().out  # the second input was turned on every frame
    with pytest.raises(SystemExit) as exit_:
        cli.main(["combine", str(paths[0]), "--out", str(out)])
    assert exit_.value.code == 2 and "at least two" in capsys.readouterr().err


def test_an_evaluation_result_keeps_its_observed_xy_and_other_tracks_are_refused():
    z, W = _depths(), torch.randn(6, 5, 2)
    results = [{"pred": torch.cat([W, torch.tensor(s * z, dtype=torch.float32)[..., None]], -1), "W": W,
                "mask": torch.ones(6, 5)} for s in (1.0, -1.0)]
    out = combined_evaluation(results)
    assert torch.equal(out["pred"][..., :2], W)
    np.testing.assert_allclose(out["pred"][..., 2].numpy(), z, atol=1e-6)
    with pytest.raises(EnsembleError, match="different tracks"):
        combined_evaluation([results[0], {**results[1], "W": W + 1}])


def test_the_protocol_chooses_the_rule_on_the_development_takes_only(monkeypatch):
    from nrsfm_models import evaluation, training

    truth = _depths(frames=8, points=6, seed=7)
    # seed i's depth is the truth plus its own error: the mean of three cancels much of it
    errors = {name: [0.3 * _depths(8, 6, seed=100 * k + i) for i in range(3)]
              for k, name in enumerate(("take_a", "take_b", "drink"))}

    class Cfg:
        window, dilation = 8, 1

        def __init__(self, sequence):
            self.sequence = sequence

    monkeypatch.setattr(training, "load_run", lambda folder: (Cfg(folder.split(":")[0]), folder))
    monkeypatch.setattr(training, "load_sequence", lambda name: name)
    W = torch.zeros(8, 6, 2)

    def reconstruct(model, sequence, window, dilation=1):
        name, seed = model.split(":")
        depth = torch.tensor(truth + errors[name][int(seed)], dtype=torch.float32)
        return {"pred": torch.cat([W, depth[..., None]], -1), "W": W, "mask": torch.ones(8, 6)}

    def score(result, sequence):
        return {"akhter_error": float((result["pred"][..., 2].double().numpy() - truth).__abs__().mean()),
                "mirrored_fraction": 0.0}

    monkeypatch.setattr(evaluation, "reconstruct_sequence", reconstruct)
    monkeypatch.setattr(evaluation, "score", score)
    one = {name: [score(reconstruct(f"{name}:{i}", None, 8), None)["akhter_error"] for i in range(3)] for name in errors}
    rows = {name: {"folders": [f"{name}:{i}" for i in range(3)], "errors": one[name],
                   "development": name != "drink", **({"bmm": 0.01} if name == "drink" else {})} for name in errors}
    from nrsfm_models import experiments

    monkeypatch.setitem(experiments.BMM, "drink", 1.0)
    result = protocol.seed_ensembles(rows)
    assert result["rows"]["take_a"]["mean of the seeds' depths"] < result["rows"]["take_a"]["one seed"]
    assert result["chosen"] == "mean of the seeds' depths" and result["default_matches"]
    lines = [line for line in result["table"].splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in lines}) == 1
    drink = next(line for line in lines if line.startswith("| drink |"))
    assert drink.endswith("| 1.0000 | 0.0100 | yes | no |")
    # the report's row never decides: a report that favours one seed changes nothing
    rows["drink"]["errors"] = [0.0, 0.0, 0.0]
    assert protocol.seed_ensembles(rows)["chosen"] == "mean of the seeds' depths"


def test_the_chosen_rule_is_the_default_of_nrsfm_combine():
    assert protocol.ENSEMBLE_RULES[protocol.CHOSEN_ENSEMBLE_RULE] == DEFAULT_RULE


def test_the_trials_script_combines_real_runs_and_reports_every_size(tmp_path, capsys):
    # scripts/seed_ensemble_trials.py, the record behind docs/results.md "Combining the seeds"
    from helpers import load_script
    from nrsfm_models import experiments

    trials = load_script("seed_ensemble_trials")
    runs = []
    for seed in range(3):
        runs.append(tmp_path / f"seed{seed}")
        experiments.run(dict(batch=4, width=32, log_every=100, plots=False, seed=seed), "akhter_pickup", 5, runs[-1],
                        progress=False)
    trials.main([*map(str, runs), "--sizes", "2", "3", "9"])
    out = capsys.readouterr().out
    assert "3 seeds, their own errors" in out
    rows = [line for line in out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [row.split("|")[1].strip() for row in rows] == ["2", "3"]  # 9 > the runs given: skipped
    assert rows[0].split("|")[2].strip() == "3" and rows[1].split("|")[2].strip() == "1"
