"""A/B timing of this checkout's kernels against another checkout's (a commit before a change).

Why a separate script: on a shared 2-core VM the machine's speed drifts by 20-40 % over
minutes, which swamps a before/after comparison of two separate benchmark runs. Here the two
builds run in alternating child processes, round after round, on the same inputs, and each
case keeps the fastest of its repeats over all rounds (the minimum is the least disturbed
estimate of a fixed amount of work). The children use only the public API, so any checkout
with a built extension can be the baseline:

    git worktree add /tmp/base <commit> && (cd /tmp/base && python setup.py build_ext --inplace)
    python benchmarks/compare_checkouts.py --baseline /tmp/base

Writes benchmarks/results/compare_checkouts.{md,json} (unless --no-write).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def child(threads: int, repeats: int) -> dict:
    """Times each case in this process (the checkout on PYTHONPATH); ms, fastest repeat."""
    import torch

    torch.set_num_threads(threads)
    import procrustes

    g = torch.Generator().manual_seed(0)
    X, Y = torch.randn(10000, 17, 3, generator=g), torch.randn(10000, 17, 3, generator=g)
    X100, Y100 = torch.randn(2000, 100, 3, generator=g), torch.randn(2000, 100, 3, generator=g)
    M = torch.randn(100000, 3, 3, generator=g)
    S = torch.randn(64, 32, 17, 3, generator=g)

    def kabsch_forward_backward(X, Y):
        X = X.clone().requires_grad_()
        R, t, s = procrustes.kabsch(X, Y, scale=True)
        (R.sum() + t.sum() + s.sum()).backward()

    def gpa_forward_backward():
        Sg = S.clone().requires_grad_()
        procrustes.gpa(Sg).aligned.square().sum().backward()

    cases = {
        "special_procrustes forward, B=1e5": lambda: procrustes.special_procrustes(M),
        "kabsch forward, B=1e4, P=17": lambda: procrustes.kabsch(X, Y),
        "kabsch forward+backward, B=1e4, P=17": lambda: kabsch_forward_backward(X, Y),
        "kabsch forward+backward, B=2e3, P=100": lambda: kabsch_forward_backward(X100, Y100),
        "gpa forward, B=64, F=32, P=17": lambda: procrustes.gpa(S),
        "gpa one_step forward+backward, B=64, F=32, P=17": gpa_forward_backward,
    }
    out = {"procrustes_file": procrustes.__file__, "backend": procrustes.backend(), "ms": {}}
    for name, fn in cases.items():
        fn()
        fn()
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - start)
        out["ms"][name] = min(samples) * 1e3
    return out


def run_child(tree: Path, threads: int, repeats: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--threads", str(threads), "--repeats", str(repeats)]
    result = subprocess.run(cmd, env=env, cwd=str(tree), capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, help="the other checkout (with its extension built in place)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per thread count (default 3)")
    parser.add_argument("--repeats", type=int, default=15, help="timed repeats per case per round (default 15)")
    parser.add_argument("--threads", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the results as JSON to PATH")
    parser.add_argument("--no-write", action="store_true", help="do not write benchmarks/results/*")
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.threads, args.repeats)))
        return
    if args.baseline is None:
        parser.error("--baseline is required")
    sys.path.insert(0, str(HERE))
    import harness

    run = harness.Run()
    baseline_head = subprocess.run(["git", "-C", str(args.baseline), "rev-parse", "--short", "HEAD"],
                                   capture_output=True, text=True).stdout.strip()
    rows, lines = {}, []
    for threads in (1, 2):
        best = {"baseline": {}, "this checkout": {}}
        for _ in range(args.rounds):
            for label, tree in (("baseline", args.baseline), ("this checkout", ROOT)):
                record = run_child(tree, threads, args.repeats)
                assert record["backend"] == "cpp", f"{label}: backend {record['backend']}"
                for case, ms in record["ms"].items():
                    best[label][case] = min(ms, best[label].get(case, float("inf")))
        rows[threads] = best
    lines += ["# This checkout against a baseline checkout (CPU)", "",
              f"Fastest of {args.repeats} repeats x {args.rounds} alternating rounds, ms per call; lower is better.",
              "Generated by `benchmarks/compare_checkouts.py` (see its docstring for why A/B).", "",
              f"Baseline: `{args.baseline}` at {baseline_head}; this checkout at {harness.git_head()}.", "",
              "| threads | case | baseline ms | this checkout ms | this / baseline |", "|---|---|---:|---:|---:|"]
    for threads, best in rows.items():
        for case, base_ms in best["baseline"].items():
            new_ms = best["this checkout"][case]
            lines.append(f"| {threads} | {case} | {base_ms:.3f} | {new_ms:.3f} | {new_ms / base_ms:.3f} |")
    env = run.environment(baseline=str(args.baseline), baseline_head=baseline_head, rounds=args.rounds,
                          repeats=args.repeats)
    markdown = "\n".join(lines + [""] + harness.environment_lines(env)) + "\n"
    print(markdown)
    harness.write_results("compare_checkouts", markdown=markdown, payload={"environment": env, "rows": rows},
                          json_path=args.json, no_write=args.no_write)


if __name__ == "__main__":
    main()
