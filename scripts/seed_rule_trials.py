"""More seeds for the seed rule (``nrsfm choose-seed``: keep the seed whose logged nuclear term
ends lowest), on the development takes only: the measurements behind docs/results.md, "The seed
rule with nine seeds".

    python scripts/seed_rule_trials.py OUT_DIR [--seeds 9] [--workers 2] [--steps 3000] [--linear-backend B]
        [--results FILE.md]

The protocol checks the rule with three seeds per take (protocol.seed_selection), none of which
failed there. This trains the protocol's chosen candidate (the TrainConfig defaults) on both
development takes with seeds 0 .. N-1, 3000 steps each, and asks of the rule what the protocol
cannot with three seeds:

- how the final nuclear term and the error are ranked against each other (Spearman's rho);
- over every choice of three seeds out of N, how often the lowest-nuclear seed is at or below
  the three's mean error, and its error against the mean and against the best of the three.

Runs already finished in OUT_DIR are read back (experiments.run_all with reuse).
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

from nrsfm_models import protocol
from nrsfm_models.models.onednn_linear import LINEAR_BACKENDS
from nrsfm_models.seed_selection import choose


def train_seeds(root: Path, seeds: range, workers: int, steps: int, changes: dict = None) -> dict:
    """{take: {"errors": [...], "nuclear": [...]}} for every development take and seed, in the
    protocol's own folders (so a protocol run folder's seeds 0-2 are reused)."""
    rows = protocol.chosen_on_development_takes(root, seeds, workers, steps, changes)
    for row in rows.values():
        nuclear = choose(row["folders"])["nuclear"]
        row["nuclear"] = [nuclear[str(f)] for f in row["folders"]]
        row["folders"] = [str(f) for f in row["folders"]]
    return rows


def subsets_of_three(errors: list, nuclear: list) -> dict:
    """What the rule does over every choice of three seeds."""
    picks, means, bests, at_or_below = [], [], [], 0
    for trio in itertools.combinations(range(len(errors)), 3):
        chosen = min(trio, key=lambda i: (nuclear[i], i))
        trio_errors = [errors[i] for i in trio]
        picks.append(errors[chosen])
        means.append(float(np.mean(trio_errors)))
        bests.append(min(trio_errors))
        at_or_below += errors[chosen] <= np.mean(trio_errors)
    return {"trios": len(picks), "at_or_below_mean": at_or_below, "pick": float(np.mean(picks)),
            "mean": float(np.mean(means)), "best": float(np.mean(bests))}


def markdown(rows: dict, seeds: range, steps: int, env: dict) -> str:
    changed = "".join(f", {k} = {v}" for k, v in env.get("changes", {}).items())
    lines = [f"The TrainConfig defaults ({protocol.CHOSEN}{changed}) on each development take, seeds "
             f"{seeds.start}-{seeds.stop - 1}, {steps} steps, one thread per run, {env['workers']} at a time "
             f"(load {env['load_start']:.2f} at the start, {env['load_end']:.2f} at the end; {env['wall_s']:.0f} s). Akhter/Dai error; nuclear: the logged term, "
             "mean over the last steps (seed_selection.py).", "",
             "| take | seed | Akhter/Dai | nuclear |", "|---|---:|---:|---:|"]
    for take, row in rows.items():
        lines += [f"| {take} | {seed} | {e:.4f} | {v:.4f} |" for seed, e, v in zip(seeds, row["errors"], row["nuclear"])]
    lines += ["", "| take | mean ± std over the seeds | lowest nuclear (all seeds) | best seed | Spearman rho "
              "(nuclear, error), p | trios: pick at or below their mean | trios: pick / mean / best, mean |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    for take, row in rows.items():
        e, v = np.array(row["errors"]), np.array(row["nuclear"])
        rho, p = stats.spearmanr(v, e)
        trio = subsets_of_three(row["errors"], row["nuclear"])
        lines.append(f"| {take} | {e.mean():.4f} ± {e.std(ddof=1):.4f} | {e[int(np.argmin(v))]:.4f} | {e.min():.4f} | "
                     f"{rho:+.2f}, {p:.2f} | {trio['at_or_below_mean']} of {trio['trios']} | "
                     f"{trio['pick']:.4f} / {trio['mean']:.4f} / {trio['best']:.4f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--seeds", type=int, default=9)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=protocol.DEV_STEPS, help="the protocol's, unless smoke-testing")
    parser.add_argument("--linear-backend", choices=LINEAR_BACKENDS, default=None,
                        help="train with this TrainConfig.linear_backend (default: the TrainConfig default)")
    parser.add_argument("--results", type=Path, help="also write the tables and the raw numbers here (.md, .json)")
    args = parser.parse_args(argv)
    seeds = range(args.seeds)
    if args.seeds < 3:
        parser.error(f"--seeds: the trios need at least 3 seeds (got {args.seeds})")
    changes = {} if args.linear_backend is None else {"linear_backend": args.linear_backend}
    env = {"workers": args.workers, "changes": changes,
           "load_start": os.getloadavg()[0], "started": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    started = time.perf_counter()
    rows = train_seeds(args.out_dir, seeds, args.workers, args.steps, changes)
    env["wall_s"] = round(time.perf_counter() - started, 1)
    env["load_end"] = os.getloadavg()[0]
    text = markdown(rows, seeds, args.steps, env)
    print(text)
    if args.results:
        args.results.write_text(text)
        args.results.with_suffix(".json").write_text(json.dumps({"env": env, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
