"""Throughput of batched Kabsch alignment on the CPU: this library against common alternatives.

What is measured
----------------
Wall-clock time per batch item (ns/item) of solving ``B`` independent rigid-alignment problems
of ``P`` points each (float32, points as rows, ``aligned = X @ R^T + t``), for:

* ``procrustes``   -- this library's C++ op, ``procrustes.kabsch`` (C++ forward and backward);
* ``naive torch``  -- ``procrustes.reference.kabsch_svd``: the hand-written ``torch.linalg.svd``
                      Kabsch, differentiated by autograd through the SVD;
* ``roma``         -- ``roma.rigid_points_registration`` (its convention is checked against ours
                      on random data before anything is timed);
* ``scipy loop``   -- ``scipy.spatial.transform.Rotation.align_vectors`` in a Python loop over
                      the items (centring and translation included), forward only, B=1e3 only;
* ``memory floor`` -- ``X.sum() + Y.sum()``: the cost of just reading the inputs once, as
                      context. Its backward is a broadcast view, so the forward+backward floor
                      still only reads the inputs.

Each is run at B in {1e3, 1e4, 1e5}, P in {17, 100}, with ``torch.set_num_threads(1)`` and with
all threads (the torch default), in two modes:

* ``forward``          -- inputs without ``requires_grad``; returns (R, t);
* ``forward+backward`` -- inputs created once with ``requires_grad=True``; the loss is
                          ``R.sum() + t.sum()`` and the gradients wrt X and Y are taken with
                          ``torch.autograd.grad`` (fresh tensors, no ``.grad`` accumulation),
                          identically for every method.

Timing: ``benchmarks/harness.py``'s policy: one warm-up call (which also sizes an inner loop so
that one repeat lasts at least ``--min-repeat-s``), then the median over ``--repeats`` repeats of
``time.perf_counter``. Inputs: ``procrustes.testing.point_pairs``.

How to run (from the repository root, with the extension built)::

    python benchmarks/procrustes_throughput.py            # full run, a few minutes on 2 cores
    python benchmarks/procrustes_throughput.py --quick    # < 60 s; see QUICK_SKIPS below
    python benchmarks/procrustes_throughput.py --json out.json --no-write

By default results go to ``benchmarks/results/procrustes_throughput.{md,json,png}``
(``procrustes_throughput_quick.*`` with ``--quick``); ``--no-write`` skips those files.
"""
from __future__ import annotations

import argparse
import math
import statistics
from dataclasses import asdict, dataclass

import harness  # first: puts the in-tree package on sys.path
import numpy as np
import roma
import scipy
import torch
from harness import DEFAULT_THREADS, NOISY_SPREAD
from scipy.spatial.transform import Rotation

import procrustes
from procrustes.reference import kabsch_svd
from procrustes.testing import point_pairs

OURS, NAIVE, ROMA, SCIPY, FLOOR = "procrustes", "naive torch", "roma", "scipy loop", "memory floor"
METHOD_ORDER = (OURS, NAIVE, ROMA, SCIPY, FLOOR)
BASELINES = (ROMA, NAIVE)  # the ratios reported everywhere; speedup = their_ns / our_ns
FORWARD, FWD_BWD = "forward", "forward+backward"
MODES = (FORWARD, FWD_BWD)
BATCH_SIZES = (1_000, 10_000, 100_000)
POINT_COUNTS = (17, 100)
DTYPE = torch.float32
SCIPY_BATCH = 1_000

# Target: forward+backward, B=1e5, float32, 1 thread; minimum speedup vs roma and vs naive.
TARGET_B, TARGET_THREADS, TARGET_MODE = 100_000, 1, FWD_BWD
TARGET_SPEEDUP = {17: 10.0, 100: 5.0}

QUICK_SKIPS = (
    "B=1e5 is run only for the target configuration (forward+backward, 1 thread); "
    "2 timed repeats instead of 5; 0.02 s minimum repeat length instead of 0.1 s"
)


@dataclass
class Measurement:
    method: str
    B: int
    P: int
    dtype: str
    threads: int
    thread_setting: str
    mode: str
    ns_per_item: float
    repeats: int
    inner_loops: int
    samples_ns_per_item: list
    spread: float  # slowest / fastest repeat; large values mean interference from other load


# ---------------------------------------------------------------------------------------------
# the methods: each maps (X, Y) of shape (B, P, 3) to (R (B, 3, 3), t (B, 3))
# ---------------------------------------------------------------------------------------------
def run_procrustes(X, Y):
    result = procrustes.kabsch(X, Y)
    return result.rotation, result.translation


def run_naive(X, Y):
    R, t, _, _ = kabsch_svd(X, Y)
    return R, t


def run_roma(X, Y):
    return roma.rigid_points_registration(X, Y)


def run_scipy_loop(X, Y):
    """One ``align_vectors`` call per item on centred points (scipy computes in float64)."""
    xs, ys = X.detach().numpy(), Y.detach().numpy()
    Rs, ts = np.empty((len(xs), 3, 3)), np.empty((len(xs), 3))
    for i, (x, y) in enumerate(zip(xs, ys)):
        x_mean, y_mean = x.mean(0), y.mean(0)
        rotation, _ = Rotation.align_vectors(y - y_mean, x - x_mean)  # y - ybar ~ R (x - xbar)
        Rs[i] = rotation.as_matrix()
        ts[i] = y_mean - Rs[i] @ x_mean
    return torch.from_numpy(Rs), torch.from_numpy(ts)


def run_floor(X, Y):
    return X.sum(), Y.sum()


METHODS = {OURS: run_procrustes, NAIVE: run_naive, ROMA: run_roma, SCIPY: run_scipy_loop, FLOOR: run_floor}
FORWARD_ONLY = {SCIPY}


# ---------------------------------------------------------------------------------------------
# inputs, convention check, one timed step
# ---------------------------------------------------------------------------------------------
def make_problem(B, P, seed=0):
    """Y = X R^T + t + noise: well-posed problems with a known random rotation."""
    return point_pairs(B, P, noise=0.05, spread=1.0, offset=0.0, translation=1.0, dtype=DTYPE, seed=seed)


def check_conventions(B=64, P=17):
    """Max |R - R_ours| and |R^T - R_ours| (and |t - t_ours|) of each baseline on random data."""
    X, Y = make_problem(B, P, seed=123)
    R0, t0 = run_procrustes(X, Y)
    report = {}
    for name in (NAIVE, ROMA, SCIPY):
        R, t = METHODS[name](X, Y)
        R, t = R.to(DTYPE), t.to(DTYPE)
        same, transposed = (R - R0).abs().max().item(), (R.mT - R0).abs().max().item()
        verdict = "same R" if same < 1e-4 else ("transposed R" if transposed < 1e-4 else "MISMATCH")
        report[name] = {
            "max_abs_diff_R": same,
            "max_abs_diff_R_transposed": transposed,
            "max_abs_diff_t": (t - t0).abs().max().item(),
            "verdict": verdict,
        }
    return report


def make_step(method, X, Y, mode):
    fn = METHODS[method]
    if mode == FORWARD:
        return lambda: fn(X, Y)

    def forward_backward():
        R, t = fn(X, Y)
        return torch.autograd.grad(R.sum() + t.sum(), (X, Y))

    return forward_backward


# ---------------------------------------------------------------------------------------------
# which cases to run
# ---------------------------------------------------------------------------------------------
def thread_settings():
    """[(threads, label)]: 1 thread and the torch default (all threads), deduplicated."""
    settings = [(1, "1 thread"), (DEFAULT_THREADS, "all threads")]
    return settings if DEFAULT_THREADS != 1 else settings[:1]


def wanted(method, B, mode, threads, quick):
    if method in FORWARD_ONLY and (mode != FORWARD or B != SCIPY_BATCH):
        return False
    if quick and B == TARGET_B and (mode, threads) != (TARGET_MODE, TARGET_THREADS):
        return False
    return True


def run_all(quick, repeats, min_repeat_s, log=print):
    results = []
    for threads, label in thread_settings():
        with harness.using_threads(threads):
            results += run_setting(threads, label, quick, repeats, min_repeat_s, log)
    return results


def run_setting(threads, label, quick, repeats, min_repeat_s, log):
    """The grid at one thread setting (the caller sets the threads)."""
    results = []
    for P in POINT_COUNTS:
        for B in BATCH_SIZES:
            X, Y = make_problem(B, P)
            inputs = {FORWARD: (X, Y), FWD_BWD: (X.clone().requires_grad_(), Y.clone().requires_grad_())}
            for mode in MODES:
                for method in METHOD_ORDER:
                    if not wanted(method, B, mode, threads, quick):
                        continue
                    timing = harness.time_call(make_step(method, *inputs[mode], mode), repeats=repeats,
                                               min_repeat_s=min_repeat_s)
                    per_item = [s / B * 1e9 for s in timing.samples_s]
                    m = Measurement(method, B, P, str(DTYPE).removeprefix("torch."), threads, label, mode,
                                    statistics.median(per_item), timing.repeats, timing.inner_loops, per_item,
                                    timing.spread)
                    results.append(m)
                    log(f"  {label:11s} P={P:3d} B={B:>6d} {mode:16s} {method:12s} {m.ns_per_item:10.1f} ns/item"
                        f"  (spread {m.spread:.2f})")
    return results


def compute_ratios(results):
    """Speedup of this library (their_ns / our_ns) at every (B, P, mode, threads) it was run."""
    by_key = {(m.B, m.P, m.mode, m.threads, m.method): m.ns_per_item for m in results}
    ratios = []
    for (B, P, mode, threads, method), ours in by_key.items():
        if method != OURS:
            continue
        entry = {"B": B, "P": P, "mode": mode, "threads": threads, "procrustes_ns_per_item": ours}
        for other in (ROMA, NAIVE, SCIPY):
            theirs = by_key.get((B, P, mode, threads, other))
            if theirs is not None:
                entry[f"speedup_vs_{other.replace(' ', '_')}"] = theirs / ours
        ratios.append(entry)
    return ratios


def check_target(ratios):
    rows = []
    for P, needed in TARGET_SPEEDUP.items():
        entry = next((r for r in ratios if (r["B"], r["P"], r["mode"], r["threads"])
                      == (TARGET_B, P, TARGET_MODE, TARGET_THREADS)), None)
        got = {b: None if entry is None else entry.get(f"speedup_vs_{b.replace(' ', '_')}") for b in BASELINES}
        met = all(v is not None and v >= needed for v in got.values())
        rows.append({"P": P, "required_speedup": needed, "speedups": got, "met": met})
    return rows


# ---------------------------------------------------------------------------------------------
# reporting
# ---------------------------------------------------------------------------------------------
def environment(run):
    return run.environment(torch_default_threads=DEFAULT_THREADS, roma=getattr(roma, "__version__", "unknown"),
                           scipy=scipy.__version__)


def fmt_b(B):
    """1000 -> '1e3'."""
    exponent = round(math.log10(B))
    return f"1e{exponent}" if B == 10**exponent else str(B)


def fmt_ns(value):
    return "-" if value is None else (f"{value:,.0f}" if value >= 100 else f"{value:.1f}")


def fmt_ratio(value):
    return "-" if value is None else f"{value:.2f}x"


def markdown_tables(results, ratios):
    ns = {(m.B, m.P, m.mode, m.threads, m.method): m.ns_per_item for m in results}
    noisy = {(m.B, m.P, m.mode, m.threads, m.method) for m in results if m.spread > NOISY_SPREAD}
    ratio = {(r["B"], r["P"], r["mode"], r["threads"]): r for r in ratios}
    lines = []
    for threads, label in thread_settings():
        for mode in MODES:
            methods = [m for m in METHOD_ORDER if any(k[2:] == (mode, threads, m) for k in ns)]
            title = label if threads == 1 else f"{label} ({threads})"
            lines += [f"### {mode}, {title}", "",
                      "| P | B | " + " | ".join(f"{m} ns/item" for m in methods)
                      + " | speedup vs roma | speedup vs naive |",
                      "|---|---|" + "---:|" * (len(methods) + 2)]
            for P in POINT_COUNTS:
                for B in BATCH_SIZES:
                    if (B, P, mode, threads, OURS) not in ns:
                        continue
                    r = ratio.get((B, P, mode, threads), {})
                    cells = [fmt_ns(ns.get((B, P, mode, threads, m)))
                             + (" †" if (B, P, mode, threads, m) in noisy else "") for m in methods]
                    cells += [fmt_ratio(r.get("speedup_vs_roma")), fmt_ratio(r.get("speedup_vs_naive_torch"))]
                    lines.append(f"| {P} | {fmt_b(B)} | " + " | ".join(cells) + " |")
            lines.append("")
    return lines


def render_markdown(env, conventions, results, ratios, target, quick, elapsed_s):
    lines = ["# procrustes throughput (CPU)", "",
             "ns per batch item (median over repeats; lower is better); speedup = baseline ns / procrustes ns.",
             "Generated by `benchmarks/procrustes_throughput.py`; see its docstring for what is measured.", ""]
    lines += harness.environment_lines(env)
    lines += [f"- total benchmark time: {elapsed_s:.1f} s", f"- mode: {'quick' if quick else 'full'}"]
    if quick:
        lines.append(f"- quick mode skips: {QUICK_SKIPS}")
    lines += ["", "## Convention check (vs procrustes.kabsch, random data)", "",
              "| method | max abs diff R | max abs diff R^T | max abs diff t | verdict |", "|---|---:|---:|---:|---|"]
    lines += [f"| {name} | {c['max_abs_diff_R']:.2e} | {c['max_abs_diff_R_transposed']:.2e} | "
              f"{c['max_abs_diff_t']:.2e} | {c['verdict']} |" for name, c in conventions.items()]
    lines += ["", "## Target", "",
              f"{TARGET_MODE}, B={fmt_b(TARGET_B)}, float32, {TARGET_THREADS} thread: "
              "procrustes must be at least the given factor faster than roma and than naive torch.", ""]
    for row in target:
        got = ", ".join(f"vs {b}: {fmt_ratio(v)}" for b, v in row["speedups"].items())
        lines.append(f"- P={row['P']}: need >= {row['required_speedup']:.0f}x; {got} -> "
                     f"**{'MET' if row['met'] else 'MISSED'}**")
    lines += ["", "## Results", "",
              f"† its repeats differed by more than {NOISY_SPREAD}x (slowest / fastest): likely interference "
              "from other load on the machine, so treat that number and its ratios with care.", ""]
    lines += markdown_tables(results, ratios)
    return "\n".join(lines) + "\n"


def plot(results, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(POINT_COUNTS), len(MODES), figsize=(11, 8), squeeze=False)
    for i, P in enumerate(POINT_COUNTS):
        for j, mode in enumerate(MODES):
            ax = axes[i][j]
            for method in METHOD_ORDER:
                pts = sorted((m.B, m.ns_per_item) for m in results
                             if (m.P, m.mode, m.threads, m.method) == (P, mode, 1, method))
                if pts:
                    ax.plot(*zip(*pts), marker="o", linestyle="--" if method == FLOOR else "-", label=method,
                            color=f"C{METHOD_ORDER.index(method)}")
            ax.set(xscale="log", yscale="log", title=f"P={P}, {mode}, 1 thread", xlabel="B (items)",
                   ylabel="ns / item")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    harness.add_standard_arguments(parser, quick=f"under 60 s: {QUICK_SKIPS}",
                                   repeats="timed repeats per measurement (default 5, quick 2)",
                                   min_repeat_s="minimum length of one repeat (default 0.1, quick 0.02)")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    repeats = args.repeats or (2 if args.quick else 5)
    min_repeat_s = args.min_repeat_s if args.min_repeat_s is not None else (0.02 if args.quick else 0.1)
    if args.quick:
        print(f"quick mode: {QUICK_SKIPS}")

    run = harness.Run()
    conventions = check_conventions()
    for name, c in conventions.items():
        print(f"convention {name}: {c['verdict']} (max |dR| {c['max_abs_diff_R']:.1e}, "
              f"|dR^T| {c['max_abs_diff_R_transposed']:.1e}, |dt| {c['max_abs_diff_t']:.1e})")
    results = run_all(args.quick, repeats, min_repeat_s)
    ratios = compute_ratios(results)
    target = check_target(ratios)
    elapsed = run.elapsed_s

    env = environment(run)
    payload = {"environment": env, "quick": args.quick, "quick_skips": QUICK_SKIPS if args.quick else None,
               "repeats": repeats, "min_repeat_s": min_repeat_s, "elapsed_s": elapsed,
               "conventions": conventions, "measurements": [asdict(m) for m in results],
               "ratios": ratios, "target": target}
    markdown = render_markdown(env, conventions, results, ratios, target, args.quick, elapsed)
    for row in target:
        got = ", ".join(f"vs {b} {fmt_ratio(v)}" for b, v in row["speedups"].items())
        print(f"target P={row['P']} (>= {row['required_speedup']:.0f}x): {got} -> {'MET' if row['met'] else 'MISSED'}")
    harness.write_results("procrustes_throughput_quick" if args.quick else "procrustes_throughput",
                          markdown=markdown, payload=payload, json_path=args.json, no_write=args.no_write,
                          figures={"png": lambda path: plot(results, path)})
    print(f"total {elapsed:.1f} s")


if __name__ == "__main__":
    main()
