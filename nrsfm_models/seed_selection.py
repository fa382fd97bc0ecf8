"""Choosing among runs that differ only in their seed, without ground truth: the lowest nuclear term.

Training from some seeds lands in a worse reconstruction than from others (docs/results.md, "Choosing
among seeds"), and the total loss does not tell them apart: the runs that failed fit the 2-D tracks a
little better and pay for it with a higher-rank sequence of shapes, so their total loss is often the
lower one. The nuclear term alone (the low-rank prior, |X|_* / |X|_F of each window's aligned shapes)
tells them apart: a failed seed ends with its term clearly above the good ones'. Among the rest the
lowest term is no better than chance: with nine seeds on the development takes it went with a
higher error on one take (docs/results.md, "The seed rule with nine seeds"). The term, measured
on the training sequences, also says nothing about how a model does on others.

A run's value is the mean of the logged nuclear term over its last ``LAST_STEPS`` training steps
(``log.csv``): every finished run has it, and the mean over many batches evens out the batch-to-batch
noise. Values are comparable only between runs of one configuration (the weight beta moves them);
``choose`` refuses runs whose configurations differ in more than the seed and the output folder.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from .errors import UserError

LAST_STEPS = 200


class SeedSelectionError(UserError, ValueError):
    """Runs that cannot be compared, or a run without the logged nuclear term."""


def _log_rows(run_dir) -> list:
    path = Path(run_dir) / "log.csv"
    try:
        with path.open() as f:
            return list(csv.DictReader(f))
    except OSError as exc:
        raise SeedSelectionError(f"{run_dir}: no training log ({path}): {exc.strerror}") from exc


def _mean_nuclear(rows: list, run_dir, last: int) -> float:
    values = [float(r.get("nuclear") or "nan") for r in rows[-last:]]
    if not values or all(math.isnan(v) for v in values):
        raise SeedSelectionError(f"{run_dir}: the log has no nuclear term (a run with use_nuclear off cannot be "
                                 "ranked by it)")
    value = sum(values) / len(values)
    if not math.isfinite(value):  # some steps' terms missing or not finite: the mean would hide them
        raise SeedSelectionError(f"{run_dir}: the logged nuclear term is not finite in some of the last "
                                 f"{len(values)} steps")
    return value


def final_nuclear(run_dir, last: int = LAST_STEPS) -> float:
    """The mean logged nuclear term over the last ``last`` steps of the run in ``run_dir``."""
    return _mean_nuclear(_log_rows(run_dir), run_dir, last)


def _saved_config(run_dir) -> dict:
    """The run's config.json, with the keys it predates at the value it ran with: a run saved
    before a key existed trained as every run then did, and compares equal to one saved after."""
    from .config import saved_run_values

    try:
        return saved_run_values(json.loads((Path(run_dir) / "config.json").read_text()))
    except (OSError, ValueError) as exc:
        raise SeedSelectionError(f"{run_dir} is not a run folder: no readable config.json") from exc


def _trajectory_keys(saved: dict) -> dict:
    """The configuration without the keys that differ between seeds of one run or leave the
    trajectory alone."""
    from .training import RESUME_FREE

    return {k: v for k, v in saved.items() if k not in RESUME_FREE | {"seed", "out_dir"}}


def choose(run_dirs) -> dict:
    """``{"chosen": run folder, "nuclear": {run folder: value}}``: the run with the lowest final
    nuclear term among ``run_dirs`` (ties to the earlier one). They must be finished and share one
    configuration but for the seed (and output-only keys)."""
    run_dirs = [str(d) for d in run_dirs]
    if not run_dirs:
        raise SeedSelectionError("choose: give at least one run folder")
    saved = {d: _saved_config(d) for d in run_dirs}
    first = _trajectory_keys(saved[run_dirs[0]])
    for other in run_dirs[1:]:
        config = _trajectory_keys(saved[other])
        differing = sorted(k for k in set(first) | set(config) if first.get(k) != config.get(k))
        if differing:
            raise SeedSelectionError(f"{run_dirs[0]} and {other} differ in {differing}, not only in the seed: their "
                                     "nuclear terms are not comparable")
    values = {}
    for run in run_dirs:
        rows = _log_rows(run)
        # an unfinished run's term is from earlier in training, where it is higher: not comparable
        last, steps = max((int(r["step"]) for r in rows), default=0), saved[run].get("steps")
        if last != steps:
            raise SeedSelectionError(f"{run} is not finished: its log ends at step {last} of {steps}")
        values[run] = _mean_nuclear(rows, run, LAST_STEPS)
    return {"chosen": min(run_dirs, key=lambda d: values[d]), "nuclear": values}
