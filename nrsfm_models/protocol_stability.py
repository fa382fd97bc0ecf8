"""The protocol's step 7 (session 20): on each sequence, the finalist whose seeds agree best.

Step 3 (protocol.development) keeps the candidates that seed 0 cannot tell apart (the
finalists) and makes the one with the lowest error over the development takes the default for
every sequence. But the development takes and the Akhter sequences disagreed about the
finalists twice (docs/results.md: the takes chose the lighter nuclear term, the Akhter
sequences did better with the heavier one). Issue 13 names the other way out: a criterion that
needs no ground truth, such as stability across seeds. So here every finalist is trained with
every seed on the sequence itself, each finalist's seeds are combined (seed_ensemble.py), and
the finalist whose seeds disagree least (the mean over the frames of ``disagreement``) is
chosen for that sequence, ties to the earlier finalist. No ground truth is used to choose.

The rule is checked on the development takes first: it is "adopted" where the finalists it
chooses there score, on average over the takes, at most what the default scores. The report
then shows, per Akhter sequence, each finalist, the choice, and the chosen finalist's seeds
(mean ± std: what one run is worth) and their combination, beside BMM. It costs one training run
per finalist and seed on each sequence (six with two finalists and three seeds).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from .protocol import (CHOSEN, DEV_CANDIDATES, EVALUATION, REPORT_STEPS, SEEDS, _pm, dev_sequences,
                       development_run_folder, lowest, mean_std, report_run_folder, runs_reconstructed)


# The finalists of the last `nrsfm results` run (docs/results.md), in candidate order: what
# `nrsfm reconstruct --finalists` trains. A test checks that the generated block names them.
FINALISTS = ("K = 5, beta 0.3", "K = 5, beta 0.1")


def choose_by_agreement(disagreements: dict) -> str:
    """The key of ``disagreements`` ({finalist: its seeds' disagreement per frame, or already
    its mean over the frames}) whose seeds disagree least, ties to the earlier key: the rule of
    this step, without ground truth. A finalist with no defined disagreement (no frame that two
    of its runs reconstructed) ranks last (protocol.lowest)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the mean of an all-NaN disagreement: NaN, ranked last
        means = {name: float(np.nanmean(d)) for name, d in disagreements.items()}
    return lowest(means, disagreements)


def finalist_report_folder(root: Path, candidate: str, sequence: str, seed: int) -> Path:
    """Where a finalist other than the default keeps its report run (the default's are the report's)."""
    from .experiments import _slug

    return report_run_folder(Path(root) / _slug(candidate), sequence, seed)


def _seeds_scored(folders) -> dict:
    """The runs in ``folders`` (one sequence, one configuration, one seed each) scored one by one
    and combined: ``errors`` per seed, ``combined`` error, ``disagreement`` (mean over frames)."""
    from .evaluation import score
    from .seed_ensemble import combined_evaluation

    sequence, recs = runs_reconstructed(folders)
    combined = combined_evaluation(recs)
    return {"errors": [score(r, sequence)["akhter_error"] for r in recs],
            "combined": score(combined, sequence)["akhter_error"],
            "disagreement": float(np.nanmean(combined["ensemble"].disagreement))}


def stability_selection(dev_dir: str, finalists: list, report: dict, report_dir: str, finalists_dir: str,
                        workers: int = 1, steps: int = REPORT_STEPS, seeds=SEEDS) -> dict:
    """Step 7 on the development takes (the finalists' seeds that ``development`` trained) and on
    the report's sequences (the default's runs are the report's; the other finalists are trained
    into ``finalists_dir``, finished runs reused). Returns ``table``, ``adopted``, ``rows``
    ({sequence: {finalist: _seeds_scored, "chosen": finalist}})."""
    from .experiments import BMM, run_all

    others = [name for name in finalists if name != CHOSEN]
    jobs = [({**DEV_CANDIDATES[name], "seed": seed}, f"akhter_{seq}", steps,
             finalist_report_folder(finalists_dir, name, seq, seed))
            for name in others for seq in EVALUATION for seed in seeds]
    print(f"stability: {len(jobs)} report runs of the other finalists, {steps} steps, {workers} at a time", flush=True)
    run_all(jobs, workers, reuse=True)
    rows = {}
    for take in dev_sequences(Path(dev_dir) / "data"):
        rows[take] = {name: _seeds_scored([development_run_folder(Path(dev_dir), name, take, s) for s in seeds])
                      for name in finalists}
    for seq in EVALUATION:
        rows[seq] = {name: _seeds_scored([report_run_folder(report_dir, seq, s) if name == CHOSEN else
                                          finalist_report_folder(finalists_dir, name, seq, s) for s in seeds])
                     for name in finalists}
    for per in rows.values():
        per["chosen"] = choose_by_agreement({name: per[name]["disagreement"] for name in finalists})
    takes = [t for t in rows if t not in EVALUATION]
    by_rule = float(np.mean([mean_std(rows[t][rows[t]["chosen"]]["errors"])[0] for t in takes]))
    by_default = float(np.mean([mean_std(rows[t][CHOSEN]["errors"])[0] for t in takes]))
    adopted = by_rule <= by_default
    verdict = lambda ok: "yes" if ok else "no"  # noqa: E731
    head = " | ".join(f"{name}: seeds, combined, disagreement" for name in finalists)
    lines = [f"Each finalist of the development rule ({'; '.join(finalists)}) with seeds {', '.join(map(str, seeds))} "
             "on every sequence; its seeds combined (seed_ensemble.py) and their disagreement (mean over the frames). "
             "On each sequence the finalist whose seeds disagree least is chosen (protocol_stability.py); no ground "
             "truth is used to choose. Akhter/Dai: the seeds' mean ± std, and their combination.", "",
             f"| sequence | {head} | chosen | chosen: seeds | chosen: combined | BMM published | BMM measured "
             "| seeds ≤ BMM measured | combined ≤ BMM measured |",
             "|---|" + "---|" * len(finalists) + "---|---:|---:|---:|---:|:---:|:---:|"]
    for seq, per in rows.items():
        cells = [f"{_pm(per[n]['errors'])}, {per[n]['combined']:.4f}, {per[n]['disagreement']:.3f}" for n in finalists]
        chosen = per[per["chosen"]]
        mean = mean_std(chosen["errors"])[0]
        if seq in EVALUATION:
            bmm = report["rows"][seq]["bmm"]
            tail = (f"{BMM[seq]:.4f} | {bmm:.4f} | {verdict(mean <= bmm)} | {verdict(chosen['combined'] <= bmm)}")
            label = seq
        else:
            tail, label = " | | | ", f"{seq} (development)"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {per['chosen']} | {_pm(chosen['errors'])} | "
                     f"{chosen['combined']:.4f} | {tail} |")
    lines += ["", f"On the development takes the choice scores {by_rule:.4f} (the seeds' mean error, averaged over the "
              f"takes) against {by_default:.4f} for the default ({CHOSEN}) on every take: the rule is "
              + ("**adopted**." if adopted else "**not adopted** (the default stays every sequence's configuration).")]
    return {"table": "\n".join(lines), "adopted": adopted, "rows": rows}
