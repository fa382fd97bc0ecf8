"""How the combination of seeds (``nrsfm combine``, seed_ensemble.py) grows with the number of
seeds: the measurement behind docs/results.md, "Combining the seeds".

    python scripts/seed_ensemble_trials.py RUN_DIR [RUN_DIR ...] [--sizes 2 3 5 9] [--rule mean]
        [--subsets 30]

The RUN_DIRs are finished runs of one sequence that differ only in the seed (e.g. the nine of
scripts/seed_rule_trials.py on one development take). For each size k, every choice of k of them
(at most ``--subsets``, in itertools order) is combined, and the table gives the combination's
mean Akhter/Dai error beside the mean of the same seeds' own errors, and in how many of the
choices the combination was the lower. No ground truth is used to combine; it only scores.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from nrsfm_models.evaluation import reconstruct_sequence, score  # noqa: E402
from nrsfm_models.seed_ensemble import DEFAULT_RULE, ENSEMBLE_RULES, combined_evaluation  # noqa: E402
from nrsfm_models.training import load_run, load_sequence  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished run folders of one sequence, differing only in the seed")
    p.add_argument("--sizes", type=int, nargs="+", default=[2, 3, 5, 9])
    p.add_argument("--rule", choices=ENSEMBLE_RULES, default=DEFAULT_RULE)
    p.add_argument("--subsets", type=int, default=30, help="at most this many choices of k seeds per size")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    recs, errors, sequence = [], [], None
    for folder in args.runs:
        cfg, model = load_run(folder)
        sequence = sequence or load_sequence(cfg.sequence)
        recs.append(reconstruct_sequence(model, sequence, cfg.window, dilation=cfg.dilation))
        errors.append(score(recs[-1], sequence)["akhter_error"])
    print(f"{sequence.name}: {len(recs)} seeds, their own errors {' / '.join(f'{e:.4f}' for e in errors)} "
          f"(mean {np.mean(errors):.4f}); {args.rule} of k seeds' depths:\n")
    print("| k | choices | combined, mean | the same seeds' own errors, mean | combined lower |")
    print("|---:|---:|---:|---:|---:|")
    for k in (k for k in args.sizes if 2 <= k <= len(recs)):
        choices = list(itertools.islice(itertools.combinations(range(len(recs)), k), args.subsets))
        combined = [score(combined_evaluation([recs[i] for i in c], args.rule), sequence)["akhter_error"]
                    for c in choices]
        own = [np.mean([errors[i] for i in c]) for c in choices]
        lower = sum(a < b for a, b in zip(combined, own))
        print(f"| {k} | {len(choices)} | {np.mean(combined):.4f} | {np.mean(own):.4f} | {lower} of {len(choices)} |")


if __name__ == "__main__":
    main()
