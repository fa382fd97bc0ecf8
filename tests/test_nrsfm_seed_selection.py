"""Choosing among seeds without ground truth (nrsfm_models/seed_selection.py): the value read from
a run's log, the choice, the refusals, the command, and the protocol's table."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest

from helpers import load_script
from nrsfm_models import cli, experiments, protocol
from nrsfm_models.config import TrainConfig
from nrsfm_models.seed_selection import LAST_STEPS, SeedSelectionError, choose, final_nuclear
from nrsfm_models.training import train


def fake_run(folder: Path, nuclear: list, seed: int = 0, **config) -> Path:
    """A run folder with a config.json of the defaults (``config`` changed; steps: as many as the
    log has, a finished run) and a log.csv whose nuclear column holds ``nuclear``, one value a step."""
    folder.mkdir(parents=True, exist_ok=True)
    cfg = asdict(TrainConfig(seed=seed, out_dir=str(folder), **{"steps": len(nuclear), **config}))
    (folder / "config.json").write_text(json.dumps(cfg))
    rows = ["step,loss,reprojection,nuclear,canonicalization,mean_shape,lr,seconds"]
    rows += [f"{i + 1},1.0,0.1,{v},nan,nan,0.001,{i}" for i, v in enumerate(nuclear)]
    (folder / "log.csv").write_text("\n".join(rows) + "\n")
    return folder


def test_the_value_is_the_mean_of_the_last_steps(tmp_path):
    run = fake_run(tmp_path / "a", [9.0] * 50 + [1.0] * (LAST_STEPS - 1) + [1.2])
    assert final_nuclear(run) == pytest.approx((1.0 * (LAST_STEPS - 1) + 1.2) / LAST_STEPS)
    assert final_nuclear(fake_run(tmp_path / "short", [2.0, 4.0])) == pytest.approx(3.0)


def test_the_lowest_final_nuclear_term_is_chosen_and_ties_go_to_the_first(tmp_path):
    runs = [fake_run(tmp_path / f"s{s}", [1.0] * 10 + [v] * LAST_STEPS, seed=s)
            for s, v in enumerate((1.12, 1.07, 1.09))]
    picked = choose(runs)
    assert picked["chosen"] == str(runs[1])
    assert picked["nuclear"][str(runs[0])] == pytest.approx(1.12)
    tied = [fake_run(tmp_path / f"t{s}", [1.05] * 5, seed=s) for s in range(2)]
    assert choose(tied)["chosen"] == str(tied[0])


def test_runs_of_different_configurations_or_without_the_term_are_refused(tmp_path):
    a = fake_run(tmp_path / "a", [1.0], seed=0)
    with pytest.raises(SeedSelectionError, match=r"differ in \['beta'\], not only in the seed"):
        choose([a, fake_run(tmp_path / "b", [0.9], seed=1, beta=1.0)])
    with pytest.raises(SeedSelectionError, match="no nuclear term"):
        final_nuclear(fake_run(tmp_path / "c", ["nan"], use_nuclear=False))
    with pytest.raises(SeedSelectionError, match="not finite in some of the last 3 steps"):
        final_nuclear(fake_run(tmp_path / "partly", [1.0, "nan", 1.1]))
    with pytest.raises(SeedSelectionError, match="not finite in some"):
        final_nuclear(fake_run(tmp_path / "inf", [1.0, "inf"]))
    with pytest.raises(SeedSelectionError, match="no training log"):
        final_nuclear(tmp_path / "missing")
    with pytest.raises(SeedSelectionError, match="not a run folder"):
        choose([tmp_path / "missing"])
    with pytest.raises(SeedSelectionError, match="at least one"):
        choose([])
    with pytest.raises(SeedSelectionError, match="is not finished: its log ends at step 2 of 5"):
        choose([fake_run(tmp_path / "e", [1.0] * 5, seed=0), fake_run(tmp_path / "d", [1.0, 1.0], seed=1, steps=5)])


def test_real_runs_from_two_seeds_are_compared_and_the_command_names_the_choice(tmp_path, capsys):
    runs = []
    for seed in (0, 1):
        cfg = TrainConfig(sequence="akhter_yoga", steps=6, batch=4, width=32, plots=False, seed=seed,
                          out_dir=str(tmp_path / f"seed{seed}"))
        train(cfg, progress=False)
        runs.append(tmp_path / f"seed{seed}")
    picked = choose(runs)
    values = [picked["nuclear"][str(r)] for r in runs]
    assert values[0] != values[1] and picked["chosen"] == str(runs[values.index(min(values))])
    cli.main(["choose-seed", *map(str, runs)])
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and [line.endswith("<- lowest nuclear term") for line in out[:2]] == [
        r == picked["chosen"] for r in map(str, runs)]
    gap = abs(values[0] - values[1])
    assert out[2].startswith(f"The widest gap between consecutive terms is {gap:.4f}, with 1 run(s) above it (all "
                             f"span {gap:.4f}).")
    assert "no better than chance" in out[2]
    with pytest.raises(SystemExit) as exit_:
        cli.main(["choose-seed", str(runs[0]), str(tmp_path / "nothing")])
    assert exit_.value.code == 2 and "not a run folder" in capsys.readouterr().err


def test_the_protocol_adopts_the_rule_only_where_it_beats_the_seed_mean_on_every_take(monkeypatch, tmp_path):
    dev, rep = tmp_path / "development", tmp_path / "report"
    # development: the lowest nuclear term sits on the best seed of each take
    dev_errors = {"cmu131_01_1deg": [0.50, 0.40, 0.60], "cmu131_02_3deg": [0.20, 0.30, 0.17],
                  "cmu131_01_5deg": [0.30, 0.35, 0.25]}
    dev_nuclear = {"cmu131_01_1deg": [1.30, 1.25, 1.35], "cmu131_02_3deg": [1.19, 1.20, 1.18],
                   "cmu131_01_5deg": [1.22, 1.23, 1.21]}
    monkeypatch.setattr(protocol, "dev_sequences", lambda folder: {t: f"{t}.npz" for t in protocol.DEV_TAKES})
    jobs_seen = []

    def run_all(jobs, workers, reuse=False):
        jobs_seen.extend(jobs)
        out = []
        for overrides, path, steps, folder in jobs:
            take, seed = Path(path).stem, overrides["seed"]
            fake_run(folder, [dev_nuclear[take][seed]], seed=seed)
            out.append({"akhter_error": dev_errors[take][seed]})
        return out

    monkeypatch.setattr(experiments, "run_all", run_all)
    report = {"rows": {}}
    for name, errors, nuclear in (("drink", [0.03, 0.02, 0.04], [1.02, 1.03, 1.01]),):
        for seed, v in enumerate(nuclear):
            fake_run(rep / name / f"seed{seed}", [v], seed=seed)
        report["rows"][name] = {"runs": [{"akhter_error": e} for e in errors], "bmm": 0.027}
    result = protocol.seed_selection(str(dev), report, str(rep), workers=2, steps=5)
    assert all(job[0] == {**protocol.DEV_CANDIDATES[protocol.CHOSEN], "seed": job[0]["seed"]} for job in jobs_seen)
    assert Path(jobs_seen[0][3]) == dev / experiments._slug(protocol.CHOSEN) / "cmu131_01_1deg"  # seed 0 reused
    assert result["adopted"]
    assert result["rows"]["cmu131_01_1deg"]["chosen"] == 0.40 and result["rows"]["drink"]["chosen"] == 0.04
    rows = [line for line in result["table"].splitlines() if line.startswith("|")]
    assert len({line.count("|") for line in rows}) == 1
    drink = ("| drink | 0.0300 / 0.0200 / 0.0400 | 1.0200 / 1.0300 / 1.0100 | 0.0300 ± 0.0100 | 0.0400 | 0.0200 "
             "| 0.0270 |")
    assert drink in result["table"]
    assert "**adopted**" in result["table"]
    dev_errors["cmu131_02_3deg"] = [0.20, 0.30, 0.40]  # now the lowest nuclear term (seed 2) is the worst seed
    assert not protocol.seed_selection(str(dev), report, str(rep), workers=2, steps=5)["adopted"]


def test_a_run_saved_before_a_key_existed_compares_equal_to_one_saved_after(tmp_path):
    # `nrsfm results` reuses old finished seeds and trains the missing ones anew: the old
    # config.json lacks the newer keys, which it ran at their ADDED_LATER values
    from nrsfm_models.config import ADDED_LATER

    old = fake_run(tmp_path / "old", [1.0] * 5, seed=0)
    saved = json.loads((old / "config.json").read_text())
    (old / "config.json").write_text(json.dumps({k: v for k, v in saved.items() if k not in ADDED_LATER}))
    new = fake_run(tmp_path / "new", [0.9] * 5, seed=1, **ADDED_LATER)
    assert choose([old, new])["chosen"] == str(new)
    with pytest.raises(SeedSelectionError, match=r"differ in \['linear_backend'\]"):
        choose([old, fake_run(tmp_path / "onednn", [0.9] * 5, seed=1, linear_backend="onednn")])


def _seed_rule_trials():
    return load_script("seed_rule_trials")


def test_the_seed_trials_train_in_the_protocols_folders_and_score_every_trio(monkeypatch, tmp_path):
    trials = _seed_rule_trials()
    # the term's order is not the error's: the lowest term (seed 3) is the best seed, the next (seed 2) the worst
    errors, nuclear = [0.50, 0.40, 0.60, 0.30], [1.30, 1.35, 1.25, 1.20]
    take = "cmu131_01_1deg"
    monkeypatch.setattr(protocol, "dev_sequences", lambda folder: {take: f"{take}.npz"})
    jobs_seen = []

    def run_all(jobs, workers, reuse=False):
        assert reuse and workers == 2
        jobs_seen.extend(jobs)
        for overrides, path, steps, folder in jobs:
            fake_run(folder, [nuclear[overrides["seed"]]], seed=overrides["seed"])
        return [{"akhter_error": errors[job[0]["seed"]]} for job in jobs]

    monkeypatch.setattr(experiments, "run_all", run_all)
    rows = trials.train_seeds(tmp_path, range(4), workers=2, steps=5)
    row = rows[take]
    assert row["errors"] == errors and row["nuclear"] == nuclear
    assert row["folders"] == [str(protocol.development_run_folder(tmp_path, protocol.CHOSEN, take, seed))
                              for seed in range(4)]
    assert row["folders"][1] == str(tmp_path / "seeds" / experiments._slug(protocol.CHOSEN) / take / "seed1")
    trio = trials.subsets_of_three(errors, nuclear)
    # (0, 1, 2) picks seed 2, the worst of the three; the other three trios pick seed 3, their best
    assert trio["trios"] == 4 and trio["at_or_below_mean"] == 3
    assert trio["pick"] == pytest.approx((0.60 + 3 * 0.30) / 4)
    assert trio["mean"] == pytest.approx((0.50 + 0.40 + 1.40 / 3 + 1.30 / 3) / 4)
    assert trio["best"] == pytest.approx((0.40 + 3 * 0.30) / 4)
    env = {"workers": 2, "load_start": 1.0, "load_end": 2.0, "wall_s": 3.0}
    assert "| cmu131_01_1deg | 0.4500 ± 0.1291 | 0.3000 | 0.3000 | +0.20, 0.80 | 3 of 4 | 0.3750 / 0.4500 / 0.3250 |" in (
        trials.markdown(rows, range(4), 5, env))
    # a trial's changes never land in the protocol's folders, where run() would replace its runs
    jobs_seen.clear()
    changed = trials.train_seeds(tmp_path, range(3), workers=2, steps=5, changes={"linear_backend": "onednn"})
    assert all(job[0]["linear_backend"] == "onednn" for job in jobs_seen)
    assert changed[take]["folders"][0] == str(protocol.development_run_folder(
        tmp_path / "changed" / "linear_backend_onednn", protocol.CHOSEN, take))
    with pytest.raises(SystemExit):
        trials.main([str(tmp_path), "--seeds", "2"])


def test_the_command_shows_the_widest_gap_and_how_many_runs_lie_above_it(tmp_path, capsys):
    terms = [1.175, 1.205, 1.170, 1.200]  # two seeds apart above the rest, as the failed ones were
    runs = [fake_run(tmp_path / f"seed{seed}", [v], seed=seed) for seed, v in enumerate(terms)]
    cli.main(["choose-seed", *map(str, runs)])
    out = capsys.readouterr().out.splitlines()
    assert [line.endswith("<- lowest nuclear term") for line in out[:4]] == [False, False, True, False]
    assert out[4].startswith("The widest gap between consecutive terms is 0.0250, with 2 run(s) above it (all span "
                             "0.0350).")
