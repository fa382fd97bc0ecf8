"""protocol_stability.py: on each sequence the finalist whose seeds agree best, checked on the
development takes before the report shows it."""
from __future__ import annotations

from pathlib import Path

from nrsfm_models import experiments, protocol, protocol_stability

FINALISTS = [protocol.CHOSEN, "K = 5, beta 0.3"]


def _fake(monkeypatch, scored: dict):
    """``scored``: {(sequence, finalist): (errors, combined, disagreement)}, looked up by folder."""
    trained = []
    monkeypatch.setattr(experiments, "run_all", lambda jobs, workers, reuse=False: trained.extend(jobs) or [])
    monkeypatch.setattr(protocol_stability, "dev_sequences", lambda folder: {t: f"{t}.npz" for t in protocol.DEV_TAKES})

    def finalist_of(folder: str) -> str:
        # the default's report runs are the report's own (report/<sequence>/seed<N>)
        return next((n for n in FINALISTS if experiments._slug(n) in folder), protocol.CHOSEN)

    def seeds_scored(folders):
        folder = str(folders[0])
        sequence = next(s for s, _ in scored if f"/{s}" in folder)
        assert all(finalist_of(str(f)) == finalist_of(folder) for f in folders)  # one finalist's seeds
        errors, combined, disagreement = scored[(sequence, finalist_of(folder))]
        return {"errors": errors, "combined": combined, "disagreement": disagreement}

    monkeypatch.setattr(protocol_stability, "_seeds_scored", seeds_scored)
    return trained


def _scores(dev_choice_better: bool) -> dict:
    scored = {}
    for take in protocol.DEV_TAKES:  # the lighter term agrees best on every take but the 3° one
        low = take == "cmu131_02_3deg"
        good = [0.1, 0.1, 0.1] if dev_choice_better else [0.5, 0.5, 0.5]
        scored[(take, FINALISTS[0])] = ([0.3] * 3, 0.28, 0.5 if low else 0.2)
        scored[(take, FINALISTS[1])] = (good if low else [0.4] * 3, 0.35, 0.3 if low else 0.6)
    for seq in protocol.EVALUATION:
        scored[(seq, FINALISTS[0])] = ([0.05, 0.06, 0.07], 0.05, 0.3)
        scored[(seq, FINALISTS[1])] = ([0.03, 0.04, 0.05], 0.03, 0.1)  # agrees best, and is better
    return scored


def test_the_finalist_whose_seeds_agree_best_is_chosen_on_each_sequence(monkeypatch, tmp_path):
    trained = _fake(monkeypatch, _scores(dev_choice_better=True))
    report = {"rows": {seq: {"bmm": 0.045} for seq in protocol.EVALUATION}}
    monkeypatch.setitem(experiments.BMM, "drink", 0.0266)
    result = protocol_stability.stability_selection(str(tmp_path / "development"), FINALISTS, report,
                                                    str(tmp_path / "report"), str(tmp_path / "report_finalists"))
    # only the other finalist trains on the report's sequences: the default's runs are the report's
    assert len(trained) == len(protocol.EVALUATION) * len(protocol.SEEDS)
    assert all(job[0] == {**protocol.DEV_CANDIDATES[FINALISTS[1]], "seed": job[0]["seed"]} for job in trained)
    assert Path(trained[0][3]) == tmp_path / "report_finalists" / experiments._slug(FINALISTS[1]) / "drink" / "seed0"
    rows = result["rows"]
    assert rows["cmu131_01_1deg"]["chosen"] == FINALISTS[0] and rows["cmu131_02_3deg"]["chosen"] == FINALISTS[1]
    assert all(rows[seq]["chosen"] == FINALISTS[1] for seq in protocol.EVALUATION)
    assert result["adopted"]  # on the 3° take the choice (0.1) beats the default (0.3)
    lines = [line for line in result["table"].splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in lines}) == 1
    drink = next(line for line in lines if line.startswith("| drink |"))
    assert drink.endswith(f"| {FINALISTS[1]} | 0.0400 ± 0.0100 | 0.0300 | 0.0266 | 0.0450 | yes | yes |")
    assert "**adopted**" in result["table"]


def test_a_rule_that_picks_worse_on_the_development_takes_is_not_adopted(monkeypatch, tmp_path):
    _fake(monkeypatch, _scores(dev_choice_better=False))
    report = {"rows": {seq: {"bmm": 0.045} for seq in protocol.EVALUATION}}
    result = protocol_stability.stability_selection(str(tmp_path / "development"), FINALISTS, report,
                                                    str(tmp_path / "report"), str(tmp_path / "report_finalists"))
    assert not result["adopted"] and "**not adopted**" in result["table"]


def test_with_one_finalist_nothing_is_trained_and_it_is_always_chosen(monkeypatch, tmp_path):
    trained = _fake(monkeypatch, _scores(dev_choice_better=True))
    report = {"rows": {seq: {"bmm": 0.045} for seq in protocol.EVALUATION}}
    result = protocol_stability.stability_selection(str(tmp_path / "development"), [protocol.CHOSEN], report,
                                                    str(tmp_path / "report"), str(tmp_path / "report_finalists"))
    assert trained == [] and {per["chosen"] for per in result["rows"].values()} == {protocol.CHOSEN}
    assert result["adopted"]  # the rule is the default then, and scores what it scores


def test_seeds_are_scored_one_by_one_and_combined_from_their_real_runs(tmp_path):
    # the fakes above stand in for this: real (tiny) runs, scored as the report scores them
    from nrsfm_models.evaluation import score
    from nrsfm_models.seed_ensemble import combined_evaluation

    folders = [tmp_path / f"seed{seed}" for seed in range(2)]
    for seed, folder in enumerate(folders):
        experiments.run(dict(batch=4, width=32, log_every=100, plots=False, seed=seed), "akhter_pickup", 5, folder,
                        progress=False)
    scored = protocol_stability._seeds_scored(folders)
    sequence, recs = protocol.runs_reconstructed(folders)
    assert scored["errors"] == [score(r, sequence)["akhter_error"] for r in recs]
    assert scored["errors"][0] != scored["errors"][1]  # two seeds, two runs
    combined = combined_evaluation(recs)
    assert scored["combined"] == score(combined, sequence)["akhter_error"]
    assert 0 < scored["disagreement"] < float("inf")


def test_a_finalist_with_no_defined_disagreement_never_wins_by_coming_first():
    import numpy as np

    nan = np.full(4, np.nan)
    assert protocol_stability.choose_by_agreement({"diverged": nan, "ok": np.array([0.3, 0.5, np.nan, 0.4])}) == "ok"
    assert protocol_stability.choose_by_agreement({"a": 0.2, "b": 0.1}) == "b"
    assert protocol_stability.choose_by_agreement({"a": nan, "b": nan}) == "a"  # nothing to go on: the earlier


def test_a_finalist_with_an_unbounded_frame_loses_to_a_bounded_one_but_not_to_an_undefined_one():
    # inf (seeds spread about a combined depth of exactly zero) is the worst defined value:
    # it loses to any finite disagreement, and still beats a finalist with none defined.
    import numpy as np

    unbounded = np.array([0.1, np.inf, 0.1])
    assert protocol_stability.choose_by_agreement({"unbounded": unbounded, "finite": np.array([0.5, 0.6, 0.7])}) \
        == "finite"
    assert protocol_stability.choose_by_agreement({"undefined": np.full(3, np.nan), "unbounded": unbounded}) \
        == "unbounded"
