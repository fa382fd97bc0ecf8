"""The accuracy protocol (nrsfm_models/protocol.py): the selection rule, the development data,
the tables, the reuse of finished runs, and the zero-depth floor."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nrsfm_models import experiments, protocol
from nrsfm_models.config import TrainConfig
from nrsfm_models.data import Sequence, save_npz_if_changed
from nrsfm_models.data.tracks import load_sequence
from nrsfm_models.evaluation import zero_depth_error
from nrsfm_models.metrics import akhter_error

TINY = dict(batch=4, width=32, log_every=100, plots=False)


def test_the_rule_takes_the_lowest_mean_and_ties_go_to_the_earlier_candidate():
    names = list(protocol.DEV_CANDIDATES)
    scores = {name: 0.5 for name in names}
    assert protocol.lowest(scores, names) == names[0]
    scores[names[2]] = 0.4
    assert protocol.lowest(scores, names) == names[2]
    scores[names[3]] = 0.4
    assert protocol.lowest(scores, names) == names[2]
    scores[names[0]] = float("nan")  # a diverged candidate first in line still loses to every measured one
    assert protocol.lowest(scores, names) == names[2]
    assert protocol.lowest({n: float("nan") for n in names}, names) == names[0]


def test_the_defaults_are_the_candidate_the_rule_chose():
    # protocol.CHOSEN records the last `nrsfm results` run's winner; the TrainConfig defaults must
    # be that candidate, or `nrsfm train` would not run the configuration that was reported.
    chosen = protocol.DEV_CANDIDATES[protocol.CHOSEN]
    defaults = TrainConfig()
    assert {k: getattr(defaults, k) for k in chosen} == chosen


def test_the_documented_block_reports_the_rules_the_code_holds():
    # protocol.CHOSEN* are copied by hand from the last `nrsfm results` run; docs/results.md's
    # generated block is that run. A block left from an earlier run (session 18 kept one for
    # a session) would report a configuration that `nrsfm train` no longer trains.
    text = (Path(__file__).resolve().parents[1] / "docs" / "results.md").read_text()
    block = text.split(experiments.START, 1)[1].split(experiments.END, 1)[0]
    for chosen in (protocol.CHOSEN, protocol.CHOSEN_SIGN_RULE, protocol.CHOSEN_DEPTH_RULE,
                   protocol.CHOSEN_MISSING_RULE, protocol.CHOSEN_ENSEMBLE_RULE):
        assert f"Chosen by the rule: **{chosen}**." in block
    for take in protocol.DEV_TAKES:  # chosen on every development take the code names
        assert f" {take}: Akhter/Dai |" in block
    for step in ("### Combining the seeds without ground truth", "### On each sequence, the finalist whose seeds agree best"):
        assert step in block  # every step write_results runs
    from nrsfm_models.protocol_stability import FINALISTS

    assert f"Each finalist of the development rule ({'; '.join(FINALISTS)})" in block  # what --finalists trains
    assert set(FINALISTS) <= set(protocol.DEV_CANDIDATES) and protocol.CHOSEN in FINALISTS


def test_every_candidate_names_every_key_a_candidate_changes():
    # else a change of the TrainConfig defaults would silently change what an earlier candidate trains
    keys = {frozenset(c) for c in protocol.DEV_CANDIDATES.values()}
    assert keys == {frozenset(protocol.ROUND_BASE)}


def test_candidates_only_set_training_keys_and_no_two_are_alike():
    keys = set(TrainConfig.__dataclass_fields__)
    seen = []
    for overrides in protocol.DEV_CANDIDATES.values():
        assert set(overrides) <= keys
        TrainConfig(**overrides)  # valid
        assert overrides not in seen
        seen.append(overrides)


def test_development_takes_are_seeded_views_of_the_bundled_mocap(tmp_path):
    paths = protocol.dev_sequences(tmp_path)
    again = protocol.dev_sequences(tmp_path / "again")
    assert set(paths) == set(protocol.DEV_TAKES)
    for name, path in paths.items():
        seq, twin = load_sequence(path), load_sequence(again[name])
        np.testing.assert_array_equal(seq.W, twin.W)  # the same cameras every time
        np.testing.assert_allclose(seq.W, seq.S[..., :2], atol=1e-12)  # orthographic views of the truth
        assert seq.mask.all() and seq.n_points == 31
    slow, fast = load_sequence(paths["cmu131_01_1deg"]), load_sequence(paths["cmu131_02_3deg"])
    assert slow.n_frames != fast.n_frames  # two different takes
    # the cameras span the Akhter sequences' (about 5° per frame), not only slower ones
    assert max(degrees for _, degrees, _ in protocol.DEV_TAKES.values()) >= 5
    same_motion = load_sequence(paths["cmu131_01_5deg"])
    np.testing.assert_allclose(np.linalg.norm(same_motion.S, axis=-1), np.linalg.norm(slow.S, axis=-1), atol=1e-9)
    assert not np.allclose(same_motion.W, slow.W)  # the same body seen by a faster camera


def test_zero_depth_is_the_akhter_error_of_flat_shapes_and_nan_without_complete_truth():
    seq = load_sequence("akhter_pickup")
    flat = np.concatenate([seq.W, np.zeros(seq.W.shape[:2] + (1,))], -1)
    assert zero_depth_error(seq) == pytest.approx(akhter_error(flat, seq.S))
    assert 0.3 < zero_depth_error(seq) < 1.0
    partial = Sequence("p", seq.W, np.where(np.arange(seq.n_points) == 0, False, True)[None].repeat(seq.n_frames, 0),
                       seq.S)
    assert np.isnan(zero_depth_error(partial))
    assert np.isnan(zero_depth_error(Sequence("n", seq.W, seq.mask)))


def _fake_run(error, mirrored=0.0):
    return {"akhter_error": error, "e3d_orthogonal": error / 2, "mirrored_fraction": mirrored, "train_seconds": 1.0}


def _well_formed(table: str):
    rows = [line for line in table.splitlines() if line.startswith("|")]
    assert rows and len({line.count("|") for line in rows}) == 1, table


def test_report_table_says_where_the_mean_beats_bmm_and_zero_depth(monkeypatch, tmp_path):
    # drink: mean 0.03, above the published BMM (0.0266), below the measured 0.04 and zero depth;
    # the rest: 0.5, worse than everything
    errors = iter([0.02, 0.03, 0.04] + [0.5] * 12)
    monkeypatch.setattr(experiments, "run_all", lambda jobs, workers, reuse=False: [_fake_run(next(errors)) for _ in jobs])
    monkeypatch.setattr(protocol, "classical_scores",
                        lambda ref: {"bmm": 0.04, "bmm_K": 9, "bmm_converged": True, "zero_depth": 0.45})
    monkeypatch.setattr(protocol, "without_sign_repair", lambda run_dir, seq: _fake_run(0.6, 0.2))
    by_rule = {name: 0.1 * (i + 1) for i, name in enumerate(protocol.DEPTH_RULES)}
    monkeypatch.setattr(protocol, "depth_rule_errors", lambda run_dir, seq: by_rule)
    result = protocol.report(str(tmp_path), workers=2, steps=5)
    _well_formed(result["table"])
    _well_formed(result["depth_table"])
    assert "| yoga | 0.1000 ± 0.0000 | 0.2000 ± 0.0000 | 0.3000 ± 0.0000 |" in result["depth_table"]
    drink = next(line for line in result["table"].splitlines() if line.startswith("| drink"))
    assert "0.0300 ± 0.0100" in drink and "0.0200 / 0.0300 / 0.0400" in drink
    assert "| 0.0266 | 0.0400 | 0.4500 | no | yes | yes |" in drink
    for name in ("pickup", "yoga", "stretch", "dance"):
        line = next(row for row in result["table"].splitlines() if row.startswith(f"| {name}"))
        assert line.endswith("| no | no | no | 0.6000 ± 0.0000, 0.200 |")


def _development_with(monkeypatch, tmp_path, seed0: dict, other_seeds: dict):
    """protocol.development with every run faked: ``seed0`` {candidate: error on both takes},
    ``other_seeds`` {candidate: error of seeds 1 and 2}; returns the result and the jobs run."""
    ran = []

    def fake_run_all(jobs, workers, reuse=False):
        ran.append(jobs)
        return [_fake_run(seed0[name] if job[0]["seed"] == 0 else other_seeds[name])
                for job in jobs for name in [_candidate_of(job)]]

    monkeypatch.setattr(experiments, "run_all", fake_run_all)
    monkeypatch.setattr(protocol, "classical_scores",
                        lambda ref: {"bmm": 0.2, "bmm_K": 7, "bmm_converged": True, "zero_depth": 0.6})
    result = protocol.development(str(tmp_path), workers=2, steps=5)
    _well_formed(result["table"])
    return result, ran


def _candidate_of(job) -> str:
    overrides = {k: v for k, v in job[0].items() if k != "seed"}
    return next(name for name, candidate in protocol.DEV_CANDIDATES.items() if candidate == overrides)


def test_development_names_the_winner_and_checks_the_defaults(monkeypatch, tmp_path):
    names = list(protocol.DEV_CANDIDATES)
    seed0 = {name: 0.3 + 0.1 * i for i, name in enumerate(names)}
    seed0[protocol.CHOSEN] = 0.1
    result, ran = _development_with(monkeypatch, tmp_path, seed0, {protocol.CHOSEN: 0.1})
    assert result["chosen"] == protocol.CHOSEN and result["defaults_match"]
    assert f"**{protocol.CHOSEN}**" in result["table"] and "match it." in result["table"]
    assert len(ran[0]) == len(names) * len(protocol.DEV_TAKES)  # every candidate with seed 0
    assert {_candidate_of(job) for job in ran[1]} == {protocol.CHOSEN}  # alone within the band: only it gets more seeds
    assert sorted(job[0]["seed"] for job in ran[1]) == sorted([1, 2] * len(protocol.DEV_TAKES))  # each take
    assert len({job[3] for job in ran[0] + ran[1]}) == len(ran[0]) + len(ran[1])  # every run its own folder


def test_development_chooses_among_the_finalists_by_the_mean_over_seeds(monkeypatch, tmp_path):
    names = list(protocol.DEV_CANDIDATES)
    first, second, third = names[1], names[4], names[6]
    seed0 = {name: 0.9 for name in names}
    # seed 0 puts `first` ahead; its other seeds are worse than `second`'s, which lies within the band
    # (a hair inside the band: a mean over three takes rounds differently from its one value)
    inside, outside = 0.30 + protocol.SCREEN_BAND - 1e-6, 0.30 + protocol.SCREEN_BAND + 0.001
    seed0.update({first: 0.30, second: inside, third: outside})
    result, ran = _development_with(monkeypatch, tmp_path, seed0, {first: 0.40, second: 0.33})
    assert protocol.finalists(result["scores"]) == [first, second]
    assert {_candidate_of(job) for job in ran[1]} == {first, second}  # `third` lies outside the band
    assert result["chosen"] == second
    assert result["seed_scores"][first] == pytest.approx((0.30 + 2 * 0.40) / 3)
    assert result["seed_scores"][second] == pytest.approx((inside + 2 * 0.33) / 3)
    row = next(line for line in result["table"].splitlines() if line.startswith(f"| **{second}**"))
    assert row.endswith(f"| **{result['seed_scores'][second]:.4f}** |")
    assert "0.3000 / 0.4000 / 0.4000" in next(line for line in result["table"].splitlines() if line.startswith(f"| {first} |"))


def test_finalists_are_the_candidates_within_the_band_of_the_best_in_candidate_order():
    names = list(protocol.DEV_CANDIDATES)
    scores = {name: 1.0 for name in names}
    scores[names[5]], scores[names[2]] = 0.5, 0.5 + protocol.SCREEN_BAND / 2
    assert protocol.finalists(scores) == [names[2], names[5]]
    assert protocol.finalists(scores, band=0.0) == [names[5]]
    assert protocol.SCREEN_BAND == pytest.approx(2 * protocol.SEED_NOISE)
    scores[names[0]] = float("nan")  # a diverged candidate first must not hide the others
    assert protocol.finalists(scores) == [names[2], names[5]]
    with pytest.raises(ValueError, match="every candidate's development score is NaN"):
        protocol.finalists({name: float("nan") for name in names})


def test_seeded_ablation_marks_differences_beyond_the_seed_spread(monkeypatch, tmp_path):
    rows = list(protocol.SEEDED_ABLATION)
    by_row = {rows[0]: [0.10, 0.11, 0.12], rows[1]: [0.05, 0.20, 0.35], rows[2]: [0.30, 0.31, 0.32]}
    values = iter([v for _ in protocol.SEEDED_ABLATION_SEQUENCES for r in rows for v in by_row[r]])
    monkeypatch.setattr(experiments, "run_all", lambda jobs, workers, reuse=False: [_fake_run(next(values)) for _ in jobs])
    table = protocol.seeded_ablation(str(tmp_path), workers=2, steps=5)["table"]
    _well_formed(table)
    lines = {line.split(" | ")[0][2:]: line for line in table.splitlines() if line.startswith("| ") and "---" not in line}
    assert "+0.2000*" in lines[rows[2]]  # far outside the spread
    assert "*" not in lines[rows[1]]  # inside it


def test_the_gpa_row_at_the_report_budget_reuses_the_reports_full_runs(monkeypatch, tmp_path):
    seen = []

    def fake_run_all(jobs, workers, reuse=False):
        seen.extend(jobs)
        return [_fake_run(0.1) for _ in jobs]

    monkeypatch.setattr(experiments, "run_all", fake_run_all)
    protocol.seeded_ablation(str(tmp_path / "gpa"), workers=2, steps=protocol.REPORT_STEPS,
                             rows=protocol.GPA_AT_REPORT_BUDGET, full_runs=str(tmp_path / "report"))
    full = [job for job in seen if job[0] == {"seed": job[0]["seed"]}]
    without = [job for job in seen if job[0].get("use_gpa") is False]
    assert len(full) == len(without) == len(protocol.SEEDED_ABLATION_SEQUENCES) * len(protocol.SEEDS)
    # the full model's jobs are the report's own (same overrides, same folders), so reuse finds them
    assert {(j[1], str(j[3])) for j in full} == {(f"akhter_{q}", str(tmp_path / "report" / q / f"seed{k}"))
                                               for q in protocol.SEEDED_ABLATION_SEQUENCES for k in protocol.SEEDS}
    assert all(str(j[3]).startswith(str(tmp_path / "gpa")) and j[2] == protocol.REPORT_STEPS for j in without)


def test_a_finished_run_is_reused_and_a_changed_one_retrained(monkeypatch, tmp_path):
    first = experiments.run(TINY, "akhter_yoga", 3, tmp_path / "run", progress=False, reuse=True)
    import nrsfm_models.training as training

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run of the same configuration was retrained")

    monkeypatch.setattr(training, "train", no_training)
    again = experiments.run(TINY, "akhter_yoga", 3, tmp_path / "run", progress=False, reuse=True)
    assert again["akhter_error"] == pytest.approx(first["akhter_error"])
    assert again["train_seconds"] == first["train_seconds"]
    import shutil

    shutil.copytree(tmp_path / "run", tmp_path / "copied")  # a results folder moved elsewhere
    assert experiments.run(TINY, "akhter_yoga", 3, tmp_path / "copied", progress=False, reuse=True)["train_seconds"] \
        == first["train_seconds"]
    with pytest.raises(AssertionError, match="retrained"):
        experiments.run({**TINY, "seed": 1}, "akhter_yoga", 3, tmp_path / "run", progress=False, reuse=True)
    with pytest.raises(AssertionError, match="retrained"):
        experiments.run(TINY, "akhter_yoga", 4, tmp_path / "run", progress=False, reuse=True)


def test_a_run_trained_on_other_tracks_than_its_file_holds_now_is_retrained(monkeypatch, tmp_path):
    import json

    import nrsfm_models.training as training
    from nrsfm_models import atomic

    seq = load_sequence("akhter_yoga")
    data = tmp_path / "tracks.npz"
    atomic.save_npz(data, W=seq.W[:40], mask=seq.mask[:40], S=seq.S[:40])
    experiments.run(TINY, str(data), 3, tmp_path / "run", progress=False, reuse=True)

    def no_training(*args, **kwargs):
        raise AssertionError("retrained")

    monkeypatch.setattr(training, "train", no_training)
    experiments.run(TINY, str(data), 3, tmp_path / "run", progress=False, reuse=True)  # same tracks: reused
    moved = seq.W[:40].copy()
    moved[5, 3] += 1e-9  # one coordinate of one frame: other data all the same
    atomic.save_npz(data, W=moved, mask=seq.mask[:40], S=seq.S[:40])
    with pytest.raises(AssertionError, match="retrained"):
        experiments.run(TINY, str(data), 3, tmp_path / "run", progress=False, reuse=True)
    atomic.save_npz(data, W=seq.W[:40], mask=seq.mask[:40], S=seq.S[:40])
    metrics = tmp_path / "run" / "metrics.json"
    old = json.loads(metrics.read_text())
    del old["tracks_fingerprints"]  # a run from before runs recorded their tracks
    metrics.write_text(json.dumps(old))
    with pytest.raises(AssertionError, match="retrained"):
        experiments.run(TINY, str(data), 3, tmp_path / "run", progress=False, reuse=True)


def test_a_results_folder_copied_with_its_own_tracks_is_reused_where_the_tracks_agree(monkeypatch, tmp_path):
    # the protocol writes its development takes inside --out-dir, so a copied folder's runs name
    # tracks at another path; session 19 found such a copy being retrained from nothing
    import shutil

    import nrsfm_models.training as training
    from nrsfm_models import atomic

    seq = load_sequence("akhter_yoga")
    (tmp_path / "old").mkdir()
    atomic.save_npz(tmp_path / "old" / "take.npz", W=seq.W[:40], mask=seq.mask[:40], S=seq.S[:40])
    first = experiments.run(TINY, str(tmp_path / "old" / "take.npz"), 3, tmp_path / "old" / "run", progress=False)
    shutil.copytree(tmp_path / "old", tmp_path / "new")

    def no_training(*args, **kwargs):
        raise AssertionError("retrained")

    monkeypatch.setattr(training, "train", no_training)
    again = experiments.run(TINY, str(tmp_path / "new" / "take.npz"), 3, tmp_path / "new" / "run", progress=False,
                            reuse=True)
    assert again["train_seconds"] == first["train_seconds"]
    atomic.save_npz(tmp_path / "new" / "take.npz", W=seq.W[1:41], mask=seq.mask[1:41], S=seq.S[1:41])
    with pytest.raises(AssertionError, match="retrained"):  # other tracks at the new path
        experiments.run(TINY, str(tmp_path / "new" / "take.npz"), 3, tmp_path / "new" / "run", progress=False,
                        reuse=True)


def test_generated_data_is_rewritten_only_where_it_differs(tmp_path):
    path = protocol.dev_sequences(tmp_path)["cmu131_02_3deg"]
    before = open(path, "rb").read()
    seq = load_sequence(path)
    save_npz_if_changed(seq, Path(path))
    assert open(path, "rb").read() == before  # identical: the file (and the runs on it) stay
    stale = Sequence(name="old", W=seq.W + 0.5, mask=seq.mask, S=seq.S)
    save_npz_if_changed(stale, Path(path))  # what an older loader might have left
    assert load_sequence(path).tracks_fingerprint() == stale.tracks_fingerprint()
    protocol.dev_sequences(tmp_path)  # regenerates today's data over it
    np.testing.assert_array_equal(load_sequence(path).W, seq.W)
    Path(path).write_bytes(b"torn")
    protocol.dev_sequences(tmp_path)
    np.testing.assert_array_equal(load_sequence(path).W, seq.W)
    tracks_only = tmp_path / "tracks_only.npz"
    save_npz_if_changed(Sequence(name="2-D only", W=seq.W, mask=seq.mask), tracks_only)
    assert load_sequence(tracks_only).S is None  # no truth: none written, and the file loads
    before = tracks_only.read_bytes()
    save_npz_if_changed(Sequence(name="2-D only", W=seq.W, mask=seq.mask), tracks_only)
    assert tracks_only.read_bytes() == before


def test_the_evaluations_sign_rule_is_the_one_the_rule_chose():
    # protocol.CHOSEN_SIGN_RULE records the last `nrsfm results` run's winner among SIGN_RULES
    assert protocol.CHOSEN_SIGN_RULE in protocol.SIGN_RULES
    assert protocol.default_sign_rule() == protocol.CHOSEN_SIGN_RULE


def test_sign_rules_rescore_every_development_run_and_take_the_lowest_mean(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from nrsfm_models import evaluation, training

    names = list(protocol.SIGN_RULES)
    error_of = {value: 0.5 + 0.01 * i for i, value in enumerate(protocol.SIGN_RULES.values())}
    error_of[protocol.SIGN_RULES[names[2]]] = 0.2
    loaded = []
    monkeypatch.setattr(training, "load_run",
                        lambda run_dir: loaded.append(run_dir) or (SimpleNamespace(window=32, dilation=1), None))
    monkeypatch.setattr(evaluation, "reconstruct_sequence", lambda model, seq, window, frame_signs, dilation: {})
    monkeypatch.setattr(evaluation, "with_frame_signs",
                        lambda recon, seq, rule, margin, unsure: {"rule": (rule, margin, unsure)})
    monkeypatch.setattr(evaluation, "score", lambda recon, seq: {"akhter_error": error_of[recon["rule"]]})
    result = protocol.sign_rules(str(tmp_path))
    _well_formed(result["table"])
    assert len(loaded) == len(protocol.DEV_CANDIDATES) * len(protocol.DEV_TAKES)
    assert result["chosen"] == names[2] and f"**{names[2]}**" in result["table"]
    assert result["default_matches"] == (names[2] == protocol.CHOSEN_SIGN_RULE)


def test_the_evaluations_depth_rule_is_the_one_the_rule_chose():
    # protocol.CHOSEN_DEPTH_RULE records the last `nrsfm results` run's winner among DEPTH_RULES
    assert protocol.CHOSEN_DEPTH_RULE in protocol.DEPTH_RULES
    assert protocol.default_depth_rule() == protocol.CHOSEN_DEPTH_RULE


def test_depth_rules_take_the_lowest_mean_among_rules_that_keep_the_truth_exact(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from nrsfm_models import evaluation, training

    names = list(protocol.DEPTH_RULES)
    # the middle rule has the lowest mean but spoils an exact reconstruction; the last one does neither
    on_runs = {names[0]: 0.6, names[1]: 0.3, names[2]: 0.4}
    on_truth = {names[0]: 0.0, names[1]: 0.2, names[2]: 0.005}
    rule_name = {value: name for name, value in protocol.DEPTH_RULES.items()}
    monkeypatch.setattr(training, "load_run", lambda run_dir: (SimpleNamespace(window=32, dilation=1), None))
    monkeypatch.setattr(evaluation, "reconstruct_sequence",
                        lambda model, seq, window, dilation, depth_spread: {"pred": "model", "gt": "truth"})
    monkeypatch.setattr(evaluation, "with_depth_spread", lambda recon, seq, rule: {**recon, "rule": rule_name[rule]})
    monkeypatch.setattr(evaluation, "score", lambda recon, seq: {
        "akhter_error": (on_runs if recon["pred"] == "model" else on_truth)[recon["rule"]]})
    result = protocol.depth_spread_rules(str(tmp_path))
    _well_formed(result["table"])
    assert result["chosen"] == names[2] and f"**{names[2]}**" in result["table"]
    assert result["exact"][names[1]] == 0.2 and "| no |" in result["table"]
    assert result["default_matches"] == (names[2] == protocol.CHOSEN_DEPTH_RULE)


def test_the_evaluations_missing_point_policy_is_the_one_the_rule_chose():
    # protocol.CHOSEN_MISSING_RULE records the last `nrsfm results` run's winner among MISSING_RULES
    assert protocol.CHOSEN_MISSING_RULE in protocol.MISSING_RULES
    assert protocol.default_missing_rule() == protocol.CHOSEN_MISSING_RULE


def test_occluded_development_takes_hide_points_of_the_takes_and_keep_the_truth(tmp_path):
    from nrsfm_models.data.occlusion import OCCLUSIONS

    paths = protocol.occluded_dev_sequences(tmp_path)
    assert set(paths) == {(take, p) for take in protocol.DEV_TAKES for p in OCCLUSIONS}
    whole = protocol.dev_sequences(tmp_path)
    for (take, pattern), path in paths.items():
        seq, full = load_sequence(path), load_sequence(whole[take])
        assert 0 < (~seq.mask).mean() < 0.3 and not seq.mask.all(0).all()
        np.testing.assert_array_equal(seq.W[seq.mask], full.W[seq.mask])
        np.testing.assert_array_equal(seq.S, full.S)


def test_missing_point_rules_train_each_occluded_take_and_take_the_lowest_mean(monkeypatch, tmp_path):
    from types import SimpleNamespace

    from nrsfm_models import evaluation, training

    names = list(protocol.MISSING_RULES)
    mirrored_of = {value: 0.3 + 0.01 * i for i, value in enumerate(protocol.MISSING_RULES.values())}
    mirrored_of[protocol.MISSING_RULES[names[1]]] = 0.05
    trained = []
    monkeypatch.setattr(experiments, "run_all", lambda jobs, workers, reuse: trained.extend(jobs) or [])
    monkeypatch.setattr(training, "load_run", lambda run_dir: (SimpleNamespace(window=32, dilation=1), None))
    monkeypatch.setattr(evaluation, "reconstruct_sequence", lambda model, seq, window, frame_signs, dilation: {})
    monkeypatch.setattr(evaluation, "with_frame_signs",
                        lambda recon, seq, rule, missing: {"rule": (rule, missing)})
    monkeypatch.setattr(evaluation, "score", lambda recon, seq: {"mirrored_fraction": mirrored_of[recon["rule"]]})
    result = protocol.missing_point_rules(str(tmp_path))
    _well_formed(result["table"])
    assert len(trained) == 2 * len(protocol.DEV_TAKES) and all(job[0] == {"seed": 0} for job in trained)
    assert result["chosen"] == names[1] and f"**{names[1]}**" in result["table"]
    assert result["default_matches"] == (names[1] == protocol.CHOSEN_MISSING_RULE)
