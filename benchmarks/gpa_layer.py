"""Cost of the GPA layer on the CPU: the fused C++ forward against the pure-PyTorch loop, and the
time and memory of each backward mode.

What is measured
----------------
Inputs are sequences of a deforming shape seen under random rotations (fixed seed, generated in
float64 and cast, so float32 and float64 see the same data)::

    base = randn(B, 1, P, 3)
    S    = (base + 0.1 * randn(B, F, P, 3)) @ random_rotations(B, F).mT + randn(B, F, 1, 3)

at B in {1, 32, 256}, F in {16, 32, 64}, P in {17, 100}, float32 and float64, with
``torch.set_num_threads(1)`` (``--threads N`` to change). All calls use the defaults
(tol=1e-8, max_iter=100, scale=False, center=True, reference="first").

1. Forward, under ``torch.no_grad()``:

   * ``C++``            -- ``procrustes.gpa(S)``: the fused C++ kernel;
   * ``loop, same n``   -- ``procrustes.reference_gpa.gpa_loop(S, n_iter=<C++ n_iter>,
                           polar=svd_polar)``: the pure-PyTorch loop (batched torch ops and
                           ``torch.linalg.svd`` for the 3x3 polar factors, no extension code)
                           forced to run exactly the iterations the C++ kernel
                           ran on each sequence (the like-for-like comparison; the largest
                           |aligned difference| between the two is recorded as a check);
   * ``loop, tol``      -- ``gpa_loop(S, tol=1e-8)``: the loop converging on its own.

   Speedup = loop time / C++ time. The median n_iter of the C++ kernel and of the loop is recorded.

2. Backward, per mode (``one_step``, ``unroll``, ``implicit``): the time of
   ``out = procrustes.gpa(X, backward=mode)`` with ``X = S.clone().requires_grad_()`` followed by
   ``torch.autograd.grad(out.aligned.square().sum(), X)``. The reported *backward time* is that
   forward+backward time minus the no-grad C++ forward time of item 1, so it contains everything a
   mode adds on top of the fused forward (one_step: one differentiable Procrustes step and its
   backward; unroll: the whole loop re-run under autograd and its backward; implicit: the forward
   and the linear solve of its VJP). It is also given as a ratio to the C++ forward time.

   Loss: ``aligned.square().sum()``. With scale=False it is invariant to the rotations, so its
   exact gradient is ``2 (S - centroid)`` in every mode; the cost of a vector-Jacobian product does
   not depend on the cotangent's values, so the timing is that of any loss of ``aligned``, and the
   known gradient gives a free correctness check (max |grad - 2 (S - centroid)|, recorded per mode).

3. Peak memory, per mode, each in a fresh subprocess (this script with a hidden
   ``--memory-child`` flag): the child imports torch, builds the inputs (and ``X``), runs the same
   mode once on a tiny input (so lazy one-off initialisation is not counted), returns free heap
   memory to the system (``malloc_trim(0)``; the child also runs with
   ``MALLOC_MMAP_THRESHOLD_=65536`` so that glibc serves every large tensor by its own mmap and
   does not hide an allocation in heap memory freed earlier), resets the kernel's
   peak-RSS mark (``echo 5 > /proc/self/clear_refs``), records its current RSS, runs the measured
   call once (forward, plus ``autograd.grad`` for the backward modes) and reads the peak RSS
   (``VmHWM`` in ``/proc/self/status``). ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` is recorded
   too but not used: Linux folds the pre-exec peak into it, so a child started from this (large)
   benchmark process reports the parent's RSS as its own starting peak and hides small calls.
   Peak memory = peak RSS - RSS just before the call: the high-water mark of everything the call
   allocated (intermediates, the autograd graph, outputs and gradients), including allocator
   slack; the inputs are excluded. Resolution is about a page per allocation and glibc's heap
   reuse, so differences below ~1 MB are noise. (``tracemalloc`` does not see torch's allocations;
   ``torch.profiler``'s memory events would have to be summed into a peak by hand.)
   The per-mode table is at the target size (full run: also B=256, F=64, P=100); the unroll table
   forces n_iter in {5, 10, 20, 40} with tol=0 and max_iter=n to show how unroll memory grows with
   the iteration count (full run: one_step and implicit alongside, for contrast).

Timing: ``benchmarks/harness.py``'s policy: one warm-up call (which also sizes an inner loop so
that one repeat lasts at least ``--min-repeat-s``), then the median over the repeats of
``time.perf_counter``; calls longer than 0.1 s get 3 repeats and longer than 0.5 s get 2
(``harness.LONG_CALL_REPEATS``, keeping the full grid to a few minutes). Inputs:
``procrustes.testing.gpa_sequences`` (quaternion rotations, seed 0).

Targets (B=256, F=32, P=17, float32): (1) C++ forward >= 20x faster than the loop at the same
iteration count; (2) one_step backward / C++ forward <= 1; (3) implicit backward / C++ forward <= 3.

How to run (from the repository root, with the extension built)::

    python benchmarks/gpa_layer.py            # full grid, about 5 minutes on 2 cores
    python benchmarks/gpa_layer.py --quick    # < 60 s; see QUICK_SKIPS below
    python benchmarks/gpa_layer.py --json out.json --no-write --threads 2

By default results go to ``benchmarks/results/gpa_layer.{md,json}`` (``gpa_layer_quick.*`` with
``--quick``); ``--no-write`` skips those files.
"""
from __future__ import annotations

import argparse
import json
import time

import harness  # first: puts the in-tree package on sys.path
import numpy as np
import torch
from harness import NOISY_SPREAD

import procrustes
from procrustes.reference_gpa import gpa_loop, svd_polar
from procrustes.testing import gpa_sequences

BATCH_SIZES = (1, 32, 256)
FRAME_COUNTS = (16, 32, 64)
POINT_COUNTS = (17, 100)
DTYPES = ("float32", "float64")
MODES = tuple(n for n, m in procrustes.gpa_modes.MODES.items() if not m.baseline)  # PRN: gpa_vs_prn.py
TOL = 1e-8
NOISE = 0.1
SEED = 0

CPP, LOOP_SAME, LOOP_TOL = "cpp_forward", "loop_same_n_iter", "loop_tol"
FWD_BWD = {mode: f"fwd_bwd_{mode}" for mode in MODES}

TARGET = (256, 32, 17, "float32")  # (B, F, P, dtype)
TARGET_SPEEDUP = 20.0  # loop (same n_iter) / C++ forward, at least
TARGET_BWD_RATIO = {"one_step": 1.0, "implicit": 3.0}  # backward / C++ forward, at most

QUICK_CONFIGS = ((256, 32, 17, "float32"), (1, 16, 17, "float32"))
MEMORY_CONFIGS_FULL = (TARGET, (256, 64, 100, "float32"))
MEMORY_KINDS = ("forward", "loop", *MODES)  # forward: C++ no-grad; loop: gpa_loop no-grad, tol
UNROLL_ITERS = (5, 10, 20, 40)

QUICK_SKIPS = (
    "times only B=256,F=32,P=17 and B=1,F=16,P=17, float32 (not the other 34 grid points); "
    "memory only at the target size and unroll-vs-n_iter for unroll alone (not one_step/implicit, "
    "not B=256,F=64,P=100); 3 timed repeats instead of 5 (2 for calls > 0.1 s); "
    "0.02 s minimum repeat length instead of 0.05 s"
)


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------
def make_sequences(B, F, P, dtype, seed=SEED):
    """Generated in float64 and cast, so float32 and float64 see the same data."""
    return gpa_sequences(B, F, P, deformation=NOISE, translation=1.0, rotation_method="quaternion",
                         dtype=getattr(torch, dtype), generator=torch.Generator().manual_seed(seed)).S


def gradient_error(S, grad):
    """max |grad - 2 (S - centroid)|: the exact gradient of aligned.square().sum() (scale=False)."""
    expected = 2 * (S.detach() - S.detach().mean(-2, keepdim=True))
    return (grad - expected).abs().max().item()


# ---------------------------------------------------------------------------------------------
# the steps
# ---------------------------------------------------------------------------------------------
def cpp_forward(S, **kw):
    with torch.no_grad():
        return procrustes.gpa(S, tol=kw.get("tol", TOL), max_iter=kw.get("max_iter", 100))


def loop_forward(S, n_iter=None, **kw):
    with torch.no_grad():
        return gpa_loop(S, tol=kw.get("tol", TOL), max_iter=kw.get("max_iter", 100), n_iter=n_iter,
                        polar=svd_polar)


def fwd_bwd(X, mode, **kw):
    out = procrustes.gpa(X, tol=kw.get("tol", TOL), max_iter=kw.get("max_iter", 100), backward=mode)
    (grad,) = torch.autograd.grad(out.aligned.square().sum(), X)
    return out, grad


def median_int(t):
    return float(t.double().median().item())


def run_config(B, F, P, dtype, repeats, min_repeat_s):
    S = make_sequences(B, F, P, dtype)
    X = S.clone().requires_grad_()
    ref = cpp_forward(S)
    n_iter = ref.n_iter.clone()
    same = loop_forward(S, n_iter=n_iter)
    own = loop_forward(S)
    row = {"B": B, "F": F, "P": P, "dtype": dtype,
           "n_iter_cpp_median": median_int(ref.n_iter), "n_iter_cpp_max": int(ref.n_iter.max()),
           "n_iter_loop_tol_median": median_int(own[5]), "n_iter_loop_tol_max": int(own[5].max()),
           "cpp_all_converged": bool(ref.converged.all()), "loop_all_converged": bool(own[6].all()),
           "max_abs_diff_aligned_cpp_vs_loop_same_n": (ref.aligned - same[0]).abs().max().item(),
           "timings": {}, "grad_max_abs_error": {}, "errors": {}}
    steps = {CPP: lambda: cpp_forward(S), LOOP_SAME: lambda: loop_forward(S, n_iter=n_iter),
             LOOP_TOL: lambda: loop_forward(S)}
    for mode in MODES:
        steps[FWD_BWD[mode]] = (lambda m=mode: fwd_bwd(X, m))
    for name, step in steps.items():
        try:
            row["timings"][name] = harness.time_call(step, repeats=repeats, min_repeat_s=min_repeat_s,
                                                     long_call_repeats=harness.LONG_CALL_REPEATS).to_dict()
        except Exception as error:  # a mode that fails is reported, not fatal
            row["errors"][name] = f"{type(error).__name__}: {error}"
    for mode in MODES:
        if FWD_BWD[mode] in row["timings"]:
            row["grad_max_abs_error"][mode] = gradient_error(S, fwd_bwd(X, mode)[1])
    t = {k: v["median_s"] for k, v in row["timings"].items()}
    cpp = t.get(CPP)
    row["speedup_same_n_iter"] = t[LOOP_SAME] / cpp if cpp and LOOP_SAME in t else None
    row["speedup_tol"] = t[LOOP_TOL] / cpp if cpp and LOOP_TOL in t else None
    row["backward_s"] = {m: t[FWD_BWD[m]] - cpp for m in MODES if cpp and FWD_BWD[m] in t}
    row["backward_over_forward"] = {m: v / cpp for m, v in row["backward_s"].items()}
    return row


def grid(quick):
    if quick:
        return list(QUICK_CONFIGS)
    return [(B, F, P, dtype) for dtype in DTYPES for P in POINT_COUNTS for F in FRAME_COUNTS for B in BATCH_SIZES]


def run_timings(quick, repeats, min_repeat_s, log=print):
    rows = []
    for B, F, P, dtype in grid(quick):
        started = time.perf_counter()
        row = run_config(B, F, P, dtype, repeats, min_repeat_s)
        rows.append(row)
        t = {k: v["median_s"] * 1e3 for k, v in row["timings"].items()}
        bwd = " ".join(f"{m} {row['backward_over_forward'].get(m, float('nan')):.2f}" for m in MODES)
        log(f"  B={B:3d} F={F:2d} P={P:3d} {dtype}: n_iter {row['n_iter_cpp_median']:.0f} "
            f"C++ {t.get(CPP, float('nan')):.3f} ms, loop same-n {fmt_x(row['speedup_same_n_iter'])}, "
            f"loop tol {fmt_x(row['speedup_tol'])}; bwd/fwd {bwd}"
            + (f"; ERRORS {row['errors']}" if row["errors"] else "")
            + f"  [{time.perf_counter() - started:.1f} s]")
    return rows


# ---------------------------------------------------------------------------------------------
# memory: one fresh subprocess per measurement (harness.run_memory_child)
# ---------------------------------------------------------------------------------------------
def memory_child(spec):
    """Runs in the subprocess: prints one JSON line with the peak RSS growth of one call."""
    torch.set_num_threads(spec["threads"])
    kind, kw = spec["kind"], {"tol": spec["tol"], "max_iter": spec["max_iter"]}

    def call(S, X):
        if kind == "forward":
            return cpp_forward(S, **kw).n_iter
        if kind == "loop":
            return loop_forward(S, **kw)[5]
        return fwd_bwd(X, kind, **kw)[0].n_iter

    tiny = make_sequences(1, 4, 5, spec["dtype"], seed=1)
    call(tiny, tiny.clone().requires_grad_())  # one-off lazy initialisation, not counted
    S = make_sequences(spec["B"], spec["F"], spec["P"], spec["dtype"])
    X = S.clone().requires_grad_()
    record, n_iter = harness.measure_peak(lambda: call(S, X))
    harness.print_child_record({**record, "n_iter_median": median_int(n_iter),
                                "input_bytes": S.numel() * S.element_size()})


def measure_memory(B, F, P, dtype, kind, threads, tol=TOL, max_iter=100):
    spec = {"B": B, "F": F, "P": P, "dtype": dtype, "kind": kind, "threads": threads, "tol": tol,
            "max_iter": max_iter}
    return harness.run_memory_child(__file__, spec)


def run_memory(quick, threads, log=print):
    per_mode, unroll = [], []
    for B, F, P, dtype in ((TARGET,) if quick else MEMORY_CONFIGS_FULL):
        for kind in MEMORY_KINDS:
            m = measure_memory(B, F, P, dtype, kind, threads)
            per_mode.append(m)
            log(f"  memory B={B} F={F} P={P} {dtype} {kind:9s}: {fmt_mb(m.get('peak_growth_bytes'))} MB"
                + (f" ERROR {m['error']}" if "error" in m else ""))
    B, F, P, dtype = TARGET
    for kind in (("unroll",) if quick else MODES):
        for n in UNROLL_ITERS:
            m = measure_memory(B, F, P, dtype, kind, threads, tol=0.0, max_iter=n)
            unroll.append(m)
            log(f"  memory {kind:9s} n_iter={n:2d}: {fmt_mb(m.get('peak_growth_bytes'))} MB"
                + (f" ERROR {m['error']}" if "error" in m else ""))
    return per_mode, unroll


def unroll_slope(unroll):
    """Least-squares MB per extra iteration of unroll, from the forced-n_iter runs."""
    pts = [(m["max_iter"], m["peak_growth_bytes"] / 2**20) for m in unroll
           if m["kind"] == "unroll" and "peak_growth_bytes" in m]
    if len(pts) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


# ---------------------------------------------------------------------------------------------
# targets
# ---------------------------------------------------------------------------------------------
def check_targets(rows):
    row = next((r for r in rows if (r["B"], r["F"], r["P"], r["dtype"]) == TARGET), None)
    get = (lambda f: None) if row is None else (lambda f: f(row))
    speed = get(lambda r: r["speedup_same_n_iter"])
    targets = [{"name": "C++ forward vs loop at the same n_iter", "measured": speed, "required": f">= {TARGET_SPEEDUP:g}x",
                "met": speed is not None and speed >= TARGET_SPEEDUP}]
    for mode, limit in TARGET_BWD_RATIO.items():
        ratio = get(lambda r: r["backward_over_forward"].get(mode))
        targets.append({"name": f"{mode} backward / C++ forward", "measured": ratio, "required": f"<= {limit:g}",
                        "met": ratio is not None and ratio <= limit})
    return targets


# ---------------------------------------------------------------------------------------------
# reporting
# ---------------------------------------------------------------------------------------------


def fmt_x(value):
    return "-" if value is None else f"{value:.2f}x"


def fmt_ratio(value):
    return "-" if value is None else f"{value:.2f}"


def fmt_ms(entry):
    if entry is None:
        return "-"
    ms = entry["median_s"] * 1e3
    text = f"{ms:,.0f}" if ms >= 100 else (f"{ms:.1f}" if ms >= 1 else f"{ms:.3f}")
    return text + (" †" if entry["spread"] > NOISY_SPREAD else "")


def fmt_mb(value):
    return "-" if value is None else f"{value / 2**20:.1f}"


def fmt_n(row, key):
    return f"{row[f'{key}_median']:g} (max {row[f'{key}_max']})"


def render_markdown(payload):
    env, rows, quick = payload["environment"], payload["timings"], payload["quick"]
    lines = ["# GPA layer cost (CPU)", "",
             "Times are medians over repeats, in ms per call (lower is better). Speedup = loop time / C++ time; "
             "backward = (forward+backward time) - (no-grad C++ forward time).",
             "Generated by `benchmarks/gpa_layer.py`; see its docstring for what is measured and how.", ""]
    lines += harness.environment_lines(env)
    lines += [f"- total benchmark time: {payload['elapsed_s']:.1f} s", f"- mode: {'quick' if quick else 'full'}",
              f"- repeats: {payload['repeats']} (3 for calls > 0.1 s, 2 for > 0.5 s); minimum repeat length "
              f"{payload['min_repeat_s']} s",
              "- inputs: base = randn(B,1,P,3); S = (base + 0.1 randn(B,F,P,3)) @ R(B,F)^T + randn(B,F,1,3), "
              f"seed {SEED}; gpa defaults (tol={TOL:g}, max_iter=100, reference='first')",
              "- loss for the backward modes: `aligned.square().sum()` (gradient checked against its exact value "
              "2 (S - centroid))"]
    if quick:
        lines.append(f"- quick mode skips: {QUICK_SKIPS}")

    B, F, P, dtype = TARGET
    lines += ["", "## Targets", "", f"B={B}, F={F}, P={P}, {dtype}, {env['torch_threads']} thread(s):", ""]
    for t in payload["targets"]:
        value = fmt_x(t["measured"]) if "vs loop" in t["name"] else fmt_ratio(t["measured"])
        lines.append(f"- {t['name']}: {value} (need {t['required']}) -> **{'MET' if t['met'] else 'MISSED'}**")
    target_row = next((r for r in rows if (r["B"], r["F"], r["P"], r["dtype"]) == TARGET), None)
    if target_row:
        lines.append(f"- (context: loop at tol={TOL:g}, converging on its own: {fmt_x(target_row['speedup_tol'])}; "
                     f"median n_iter {target_row['n_iter_cpp_median']:g})")

    lines += ["", "## 1. Forward (no grad): C++ kernel vs pure-PyTorch loop", "",
              f"† its repeats differed by more than {NOISY_SPREAD}x (slowest / fastest): likely interference from "
              "other load; treat that number and its ratios with care. "
              "max |Δ aligned| compares the C++ output with the loop's at the same n_iter.", "",
              "| dtype | P | F | B | n_iter C++ median (max) | n_iter loop median (max) | C++ ms | loop same-n ms "
              "| speedup same-n | loop tol ms | speedup tol | max abs Δ aligned |",
              "|---|---|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        t = r["timings"]
        lines.append(f"| {r['dtype']} | {r['P']} | {r['F']} | {r['B']} | {fmt_n(r, 'n_iter_cpp')} | "
                     f"{fmt_n(r, 'n_iter_loop_tol')} | {fmt_ms(t.get(CPP))} | {fmt_ms(t.get(LOOP_SAME))} | "
                     f"{fmt_x(r['speedup_same_n_iter'])} | {fmt_ms(t.get(LOOP_TOL))} | {fmt_x(r['speedup_tol'])} | "
                     f"{r['max_abs_diff_aligned_cpp_vs_loop_same_n']:.1e} |")
    capped = [r for r in rows if not (r["cpp_all_converged"] and r["loop_all_converged"])]
    if capped:
        lines += ["", "Not every sequence converged within max_iter=100 at: "
                  + ", ".join(f"B={r['B']} F={r['F']} P={r['P']} {r['dtype']}" for r in capped) + "."]

    lines += ["", "## 2. Backward modes: time", "",
              "fwd+bwd = `gpa(X, backward=mode)` + `autograd.grad(aligned.square().sum(), X)`; "
              "bwd = fwd+bwd - C++ forward; ratio = bwd / C++ forward; grad err = max |grad - 2 (S - centroid)|.", "",
              "| dtype | P | F | B | C++ fwd ms | " + " | ".join(
                  f"{m} fwd+bwd ms | {m} bwd/fwd | {m} grad err" for m in MODES) + " |",
              "|---|---|---|---|---:|" + "---:|" * (3 * len(MODES))]
    for r in rows:
        t = r["timings"]
        cells = []
        for m in MODES:
            err = r["grad_max_abs_error"].get(m)
            cells += [fmt_ms(t.get(FWD_BWD[m])), fmt_ratio(r["backward_over_forward"].get(m)),
                      "-" if err is None else f"{err:.1e}"]
        lines.append(f"| {r['dtype']} | {r['P']} | {r['F']} | {r['B']} | {fmt_ms(t.get(CPP))} | " + " | ".join(cells) + " |")
    errors = [(r, name, e) for r in rows for name, e in r["errors"].items()]
    if errors:
        lines += ["", "Errors:", ""] + [f"- B={r['B']} F={r['F']} P={r['P']} {r['dtype']} {name}: `{e}`"
                                         for r, name, e in errors]

    lines += ["", "## 3. Peak memory per mode", "",
              "Peak RSS growth of one call in a fresh subprocess (peak RSS `VmHWM`, reset just before the call, "
              "- RSS just before the call; "
              "inputs excluded; differences under ~1 MB are noise; the single-call time is one cold call under "
              "MALLOC_MMAP_THRESHOLD_=65536, for orientation only). forward = C++ `gpa` under no_grad; "
              "loop = `gpa_loop` under no_grad (tol); the modes include forward and `autograd.grad`.", "",
              "| dtype | P | F | B | input MB | kind | n_iter median | peak MB | peak / input | single call ms |",
              "|---|---|---|---|---:|---|---:|---:|---:|---:|"]
    for m in payload["memory"]:
        lines.append(memory_row(m))
    kinds = sorted({m["kind"] for m in payload["memory_vs_n_iter"]}, key=MODES.index)
    lines += ["", f"### memory vs n_iter: {', '.join(kinds)} (B={B}, F={F}, P={P}, {dtype}; tol=0, max_iter=n_iter)", "",
              "| dtype | P | F | B | input MB | kind | n_iter median | peak MB | peak / input | single call ms |",
              "|---|---|---|---|---:|---|---:|---:|---:|---:|"]
    for m in payload["memory_vs_n_iter"]:
        lines.append(memory_row(m))
    slope = payload.get("unroll_mb_per_iteration")
    if slope is not None:
        lines += ["", f"unroll: least-squares slope {slope:.2f} MB per iteration "
                  f"({slope * 2**20 / max(1, payload['memory_vs_n_iter'][0].get('input_bytes', 1)):.1f}x the input "
                  "per iteration)."]
    return "\n".join(lines) + "\n"


def memory_row(m):
    head = f"| {m['dtype']} | {m['P']} | {m['F']} | {m['B']} | "
    if "error" in m:
        return head + f"- | {m['kind']} | - | error: `{m['error']}` | - | - |"
    peak = m["peak_growth_bytes"]
    note = "" if m.get("peak_was_reset") else " (peak mark not reset: upper bound)"
    return head + (f"{m['input_bytes'] / 2**20:.2f} | {m['kind']} | {m['n_iter_median']:g} | {fmt_mb(peak)}{note} | "
                   f"{peak / m['input_bytes']:.1f} | {m['single_call_s'] * 1e3:.1f} |")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    harness.add_standard_arguments(parser, quick=f"under 60 s: {QUICK_SKIPS}", threads=1,
                                   no_write="do not write benchmarks/results/gpa_layer*",
                                   repeats="timed repeats per measurement (default 5, quick 3)",
                                   min_repeat_s="minimum length of one repeat (default 0.05, quick 0.02)",
                                   memory_child=True)
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.memory_child:
        memory_child(json.loads(args.memory_child))
        return
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (3 if args.quick else 5)
    min_repeat_s = args.min_repeat_s if args.min_repeat_s is not None else (0.02 if args.quick else 0.05)
    if args.quick:
        print(f"quick mode: {QUICK_SKIPS}")

    run = harness.Run()
    rows = run_timings(args.quick, repeats, min_repeat_s)
    memory, memory_vs_n = run_memory(args.quick, args.threads)
    targets = check_targets(rows)
    elapsed = run.elapsed_s

    env = run.environment(torch_threads=args.threads)
    payload = {"environment": env, "quick": args.quick, "quick_skips": QUICK_SKIPS if args.quick else None,
               "repeats": repeats, "min_repeat_s": min_repeat_s, "elapsed_s": elapsed,
               "loss": "aligned.square().sum()", "targets": targets, "timings": rows, "memory": memory,
               "memory_vs_n_iter": memory_vs_n, "unroll_mb_per_iteration": unroll_slope(memory_vs_n)}
    markdown = render_markdown(payload)
    for t in targets:
        value = fmt_x(t["measured"]) if "vs loop" in t["name"] else fmt_ratio(t["measured"])
        print(f"target {t['name']}: {value} (need {t['required']}) -> {'MET' if t['met'] else 'MISSED'}")
    harness.write_results("gpa_layer_quick" if args.quick else "gpa_layer", markdown=markdown, payload=payload,
                          json_path=args.json, no_write=args.no_write)
    print(f"total {elapsed:.1f} s")


if __name__ == "__main__":
    main()
