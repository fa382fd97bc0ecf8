"""How the ``implicit`` GPA backward scales with the number of frames: the compiled op (the
default), the torch code it replaced with each of its solves, and the implicit backward as it was
before the structured solve, all in the same run.

What is measured
----------------
Inputs as in ``benchmarks/gpa_layer.py`` (``procrustes.testing.gpa_sequences``, deformation 0.1,
quaternion rotations, seed 0) at B = 256, P = 17, F in {8, 16, 32, 64, 128} (``--frames``), in
float32 by default (``--dtype``; the gpa_layer target's dtype), with ``torch.set_num_threads(1)``.

* ``forward``: ``procrustes.gpa(S)`` under ``torch.no_grad()`` (the fused C++ kernel);
* per variant, forward + backward: ``out = procrustes.gpa(X, backward="implicit")`` and
  ``torch.autograd.grad(out.aligned.square().sum(), X)``; *backward* = that time minus the
  no-grad forward time (as in gpa_layer.py), also given as a ratio to the forward. It includes
  the loss's own square and its backward, which are the same for every variant.

Variants (``--variants``):

* ``auto``: the default path users get: the compiled op ``gpa_implicit_backward``
  (csrc/core/gpa_implicit.h), which picks its iterative solve (conjugate gradients) wherever
  there is a system, with a direct solve as the fallback;
* ``compiled-dense``, ``compiled-structured``: the compiled op with that direct solve at every F
  (``gpa_implicit.COMPILED_SOLVE``);
* ``torch``: the torch code of ``procrustes/gpa_implicit.py`` with its own rule
  (``solve_method``: the iterative solve, dense for the items it cannot vouch for);
* ``torch-dense``, ``torch-structured``, ``torch-iterative``: the torch code with
  ``gpa_implicit.SOLVE_METHOD`` forced to that solve (all in float64, around the same O(F P)
  part in the inputs' dtype);
* ``before``: ``procrustes/gpa_implicit.py`` as of ``--before-ref`` (default 960bbb6, the last
  commit before the structured solve), loaded from git into its own module and registered as
  the implicit mode for the duration of its measurement: the dense (3F-3)^2 Cholesky solve in the
  inputs' dtype and the previous O(F P) part of the vector-Jacobian product.

The slope is the least-squares slope of log(backward time) against log(F) over the frame counts
measured (also over F >= 32, where the structured solve runs throughout). Every row
records the 1-minute load average before it and ``uptime`` is recorded at the start and the end:
the machine may be shared, so compare variants within a row (they are measured back to back).
Gradient check: max |grad - 2 (S - centroid)|, the exact gradient of the loss (scale=False).
The ``auto`` solve per F is the one the compiled op reports (and the torch rule's in brackets).

Timing: ``benchmarks/harness.py``'s policy (median over repeats; calls > 0.1 s get at most 3
repeats, > 0.5 s at most 2), on the wall clock, or with ``--cpu-time`` on this process's CPU time
(``time.process_time``: on a machine shared with other jobs it leaves out the time they hold the
core, not the slowdown from sharing caches and memory bandwidth). Results go to
``benchmarks/results/implicit_scaling[_float64][_cpu_time].{md,json}``.

Targets (B=256, F=32, P=17, 1 thread): ``auto`` backward / forward <= 1.5, and the slope of the
``auto`` backward time in F <= 1.1.

How to run (from the repository root, with the extension built)::

    python benchmarks/implicit_scaling.py                    # about 1 minute on 2 cores
    python benchmarks/implicit_scaling.py --rounds 3         # each F three times (a shared machine)
    python benchmarks/implicit_scaling.py --dtype float64 --frames 8,32,128 --no-write
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import time
import types

import harness  # first: puts the in-tree package on sys.path
import numpy as np
import torch
from harness import NOISY_SPREAD

import procrustes
from procrustes import gpa_implicit, gpa_modes
from procrustes.testing import gpa_sequences

B, P = 256, 17
FRAMES = (8, 16, 32, 64, 128)
VARIANTS = ("before", "torch-dense", "torch-structured", "torch-iterative", "torch", "compiled-dense",
            "compiled-structured", "auto")
# variant -> (gpa_implicit.SOLVE_METHOD, gpa_implicit.COMPILED_SOLVE)
SWITCHES = {"torch-dense": ("dense", "auto"), "torch-structured": ("structured", "auto"),
            "torch-iterative": ("iterative", "auto"), "torch": ("torch", "auto"),
            "compiled-dense": ("auto", "dense"), "compiled-structured": ("auto", "structured"),
            "auto": ("auto", "auto")}
BEFORE_REF = "960bbb6"
TARGET_F = 32
TARGET_RATIO = 1.5
TARGET_SLOPE = 1.1
SEED = 0


def make_sequences(F, dtype):
    return gpa_sequences(B, F, P, deformation=0.1, translation=1.0, rotation_method="quaternion",
                         dtype=getattr(torch, dtype), generator=torch.Generator().manual_seed(SEED)).S


def load_before(ref):
    """procrustes/gpa_implicit.py at ``ref`` as a module of the procrustes package, or None."""
    try:
        source = subprocess.run(["git", "show", f"{ref}:procrustes/gpa_implicit.py"], cwd=harness.REPO_ROOT,
                                capture_output=True, text=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    module = types.ModuleType(f"procrustes._gpa_implicit_at_{ref}")
    module.__package__ = "procrustes"
    exec(compile(source, f"gpa_implicit.py@{ref}", "exec"), module.__dict__)
    return module


class Variants:
    """Switches what ``gpa(..., backward="implicit")`` runs."""

    def __init__(self, before_module):
        self.mode = gpa_modes.MODES["implicit"]
        self.before = before_module
        self.saved = (gpa_implicit.SOLVE_METHOD, gpa_implicit.COMPILED_SOLVE)

    def use(self, variant):
        if variant == "before":
            gpa_modes.MODES["implicit"] = dataclasses.replace(self.mode, backward=self.before.implicit)
        else:
            gpa_modes.MODES["implicit"] = self.mode
            gpa_implicit.SOLVE_METHOD, gpa_implicit.COMPILED_SOLVE = SWITCHES[variant]

    def restore(self):
        gpa_modes.MODES["implicit"] = self.mode
        gpa_implicit.SOLVE_METHOD, gpa_implicit.COMPILED_SOLVE = self.saved


def uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load average: " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def compiled_solve(S):
    """The solve the compiled op picks for these sequences (from the codes it returns)."""
    with torch.no_grad():
        out = procrustes.gpa(S)
        _, solved = torch.ops.procrustes.gpa_implicit_backward(out.aligned, None, out.rotations, out.translations,
                                                               out.mean, 2 * out.aligned, None, None, None, True, 0)
    names = {0: "unsolved", 1: "dense", 2: "structured", 3: "iterative"}
    return "/".join(names[int(c)] for c in torch.unique(solved))


def run_row(F, dtype, variants, switch, repeats, min_repeat_s, cpu_time=False):
    S = make_sequences(F, dtype)
    X = S.clone().requires_grad_()
    expected = 2 * (S - S.mean(-2, keepdim=True))

    def forward():
        with torch.no_grad():
            return procrustes.gpa(S)

    def forward_backward():
        out = procrustes.gpa(X, backward="implicit")
        return torch.autograd.grad(out.aligned.square().sum(), X)[0]

    row = {"F": F, "P": P, "B": B, "dtype": dtype, "load_1min_before": os.getloadavg()[0], "timings": {},
           "grad_max_abs_error": {}, "solve": compiled_solve(S), "torch_solve": gpa_implicit.solve_method(F, P, "auto", B)}
    kw = dict(repeats=repeats, min_repeat_s=min_repeat_s, long_call_repeats=harness.LONG_CALL_REPEATS,
              cpu_time=cpu_time)
    row["timings"]["forward"] = harness.time_call(forward, **kw).to_dict()
    for variant in variants:
        switch.use(variant)
        try:
            row["grad_max_abs_error"][variant] = (forward_backward() - expected).abs().max().item()
            row["timings"][variant] = harness.time_call(forward_backward, **kw).to_dict()
        finally:
            switch.restore()
    row["load_1min_after"] = os.getloadavg()[0]
    fwd = row["timings"]["forward"]["median_s"]
    row["backward_s"] = {v: row["timings"][v]["median_s"] - fwd for v in variants}
    row["backward_over_forward"] = {v: t / fwd for v, t in row["backward_s"].items()}
    return row


def combine_rounds(rounds):
    """One row from the rounds of the same F: the round whose ``auto`` (else first variant)
    backward / forward is the median, so every figure of the row comes from one back-to-back
    measurement; all rounds' ratios are kept."""
    ratios = rounds[0]["backward_over_forward"]
    variant = "auto" if "auto" in ratios else next(iter(ratios))
    ordered = sorted(rounds, key=lambda r: r["backward_over_forward"][variant])
    row = dict(ordered[(len(ordered) - 1) // 2])
    row["rounds"] = [{"load_1min_before": r["load_1min_before"], "backward_over_forward": r["backward_over_forward"],
                      "backward_s": r["backward_s"], "forward_s": r["timings"]["forward"]["median_s"]} for r in rounds]
    return row


def slope(rows, variant, min_frames=0):
    pts = [(r["F"], r["backward_s"][variant]) for r in rows
           if r["F"] >= min_frames and r["backward_s"].get(variant, 0) > 0]
    if len(pts) < 2:
        return None
    x, y = np.log(np.array(pts)).T
    return float(np.polyfit(x, y, 1)[0])


def fmt_ms(entry):
    ms = entry["median_s"] * 1e3
    text = f"{ms:,.0f}" if ms >= 100 else (f"{ms:.1f}" if ms >= 1 else f"{ms:.3f}")
    return text + (" †" if entry["spread"] > NOISY_SPREAD else "")


def render_markdown(payload):
    env, rows, variants = payload["environment"], payload["rows"], payload["variants"]
    lines = ["# Implicit GPA backward: scaling in the number of frames (CPU)", "",
             "Generated by `benchmarks/implicit_scaling.py`; see its docstring for what is measured and how. "
             "Times are medians over repeats in ms (lower is better); backward = (forward+backward) - no-grad "
             f"forward; † = repeats differed by more than {NOISY_SPREAD}x (interference).", ""]
    lines += harness.environment_lines(env)
    lines += [f"- uptime at start: `{payload['uptime_start']}`", f"- uptime at end: `{payload['uptime_end']}`",
              f"- total benchmark time: {payload['elapsed_s']:.1f} s",
              f"- inputs: B={B}, P={P}, {payload['dtype']}, gpa defaults (tol=1e-8, max_iter=100); loss "
              "`aligned.square().sum()`",
              "- clock: " + ("time.process_time (CPU time of this process)" if payload["cpu_time"]
                             else "time.perf_counter (wall)"),
              f"- rounds per F: {payload['rounds']} (the row shown is the round with the median auto backward / "
              "forward; every round's ratios are listed below)",
              f"- `before` = procrustes/gpa_implicit.py at {payload['before_ref']}"
              + ("" if payload["before_loaded"] else " (NOT AVAILABLE: git show failed)"),
              "- `auto` (compiled) solve per F, the torch rule's in brackets: "
              + ", ".join(f"F={r['F']}: {r['solve']} ({r.get('torch_solve', '-')})" for r in rows), ""]
    lines += ["## Targets", ""]
    for t in payload["targets"]:
        value = "-" if t["measured"] is None else f"{t['measured']:.2f}"
        lines.append(f"- {t['name']}: {value} (need {t['required']}) -> **{'MET' if t['met'] else 'MISSED'}**")
    lines += ["", "## Backward time and backward / forward", "",
              "| F | load before | forward ms | " + " | ".join(f"{v} bwd ms | {v} bwd/fwd" for v in variants) + " |",
              "|---:|---:|---:|" + "---:|---:|" * len(variants)]
    for r in rows:
        t = r["timings"]
        cells = []
        for v in variants:
            cells += [fmt_ms({"median_s": r["backward_s"][v], "spread": t[v]["spread"]}),
                      f"{r['backward_over_forward'][v]:.2f}"]
        lines.append(f"| {r['F']} | {r['load_1min_before']:.2f} | {fmt_ms(t['forward'])} | " + " | ".join(cells) + " |")
    lines += ["", "Speedup of the backward over `before` (same row):", "",
              "| F | " + " | ".join(v for v in variants if v != "before") + " |",
              "|---:|" + "---:|" * (len(variants) - 1)]
    if "before" in variants:
        for r in rows:
            b = r["backward_s"]["before"]
            lines.append(f"| {r['F']} | " + " | ".join(f"{b / r['backward_s'][v]:.2f}x" for v in variants
                                                       if v != "before") + " |")
    lines += ["", "## Log-log slope of the backward time in F", "",
              "| variant | slope, all F | slope, F >= 32 |", "|---|---:|---:|"]
    for v in variants:
        s_all, s_big = payload["slopes"][v], payload["slopes_from_32"][v]
        cells = ["-" if x is None else f"{x:.2f}" for x in (s_all, s_big)]
        lines.append(f"| {v} | {cells[0]} | {cells[1]} |")
    if payload["rounds"] > 1:
        lines += ["", "## Every round (backward / forward; load before the round)", "",
                  "| F | round | load | " + " | ".join(variants) + " |", "|---:|---:|---:|" + "---:|" * len(variants)]
        for r in rows:
            for k, rnd in enumerate(r["rounds"]):
                lines.append(f"| {r['F']} | {k + 1} | {rnd['load_1min_before']:.2f} | "
                             + " | ".join(f"{rnd['backward_over_forward'][v]:.2f}" for v in variants) + " |")
    lines += ["", "## Gradient check", "", "max |grad - 2 (S - centroid)|:", "",
              "| F | " + " | ".join(variants) + " |", "|---:|" + "---:|" * len(variants)]
    for r in rows:
        lines.append(f"| {r['F']} | " + " | ".join(f"{r['grad_max_abs_error'][v]:.1e}" for v in variants) + " |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", default=",".join(map(str, FRAMES)), help="comma-separated F values")
    parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    parser.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated subset of {VARIANTS}")
    parser.add_argument("--before-ref", default=BEFORE_REF, help="git ref of the 'before' gpa_implicit.py")
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with time.process_time (this process's CPU time) instead of the wall clock: "
                             "on a machine shared with other jobs it leaves out the time they hold the core")
    parser.add_argument("--rounds", type=int, default=1,
                        help="measure each F this many times (a shared machine); the row reported is the round with "
                             "the median auto backward / forward")
    harness.add_standard_arguments(parser, repeats="timed repeats (default 5)",
                                   min_repeat_s="minimum repeat length in s (default 0.05)", threads=1)
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    frames = [int(f) for f in args.frames.split(",")]
    variants = [v for v in args.variants.split(",") if v]
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        raise SystemExit(f"unknown variants {sorted(unknown)}; choose from {VARIANTS}")
    before = load_before(args.before_ref) if "before" in variants else None
    if "before" in variants and before is None:
        print(f"warning: could not load gpa_implicit.py at {args.before_ref}; skipping 'before'")
        variants.remove("before")
    switch = Variants(before)
    repeats = args.repeats or 5
    min_repeat_s = args.min_repeat_s if args.min_repeat_s is not None else 0.05

    run = harness.Run()
    start = uptime()
    print(f"uptime: {start}")
    rows = []
    for F in frames:
        started = time.perf_counter()
        rounds = []
        for _ in range(args.rounds):
            rounds.append(run_row(F, args.dtype, variants, switch, repeats, min_repeat_s, args.cpu_time))
            r = rounds[-1]
            forward_ms = r["timings"]["forward"]["median_s"] * 1e3
            print(f"  F={F:4d} load {r['load_1min_before']:.2f}: forward {forward_ms:.2f} ms;"
                  + "; ".join(f" {v} bwd {r['backward_s'][v] * 1e3:.1f} ms ({r['backward_over_forward'][v]:.2f}x)"
                              for v in variants) + f"  [{time.perf_counter() - started:.1f} s]", flush=True)
        rows.append(combine_rounds(rounds))
    end = uptime()
    slopes = {v: slope(rows, v) for v in variants}
    slopes_from_32 = {v: slope(rows, v, 32) for v in variants}
    target_row = next((r for r in rows if r["F"] == TARGET_F), None)
    ratio = None if target_row is None or "auto" not in variants else target_row["backward_over_forward"]["auto"]
    s_auto = slopes.get("auto")
    targets = [
        {"name": f"auto backward / forward at B={B}, F={TARGET_F}, P={P}", "measured": ratio,
         "required": f"<= {TARGET_RATIO:g}", "met": ratio is not None and ratio <= TARGET_RATIO},
        {"name": f"slope of the auto backward time in F over F in {frames}", "measured": s_auto,
         "required": f"<= {TARGET_SLOPE:g}", "met": s_auto is not None and s_auto <= TARGET_SLOPE},
    ]
    payload = {"environment": run.environment(torch_threads=args.threads), "uptime_start": start, "uptime_end": end,
               "elapsed_s": run.elapsed_s, "dtype": args.dtype, "variants": variants, "before_ref": args.before_ref,
               "before_loaded": before is not None, "repeats": repeats, "min_repeat_s": min_repeat_s,
               "rounds": args.rounds, "cpu_time": args.cpu_time, "rows": rows, "slopes": slopes,
               "slopes_from_32": slopes_from_32, "targets": targets}
    for t in targets:
        value = "-" if t["measured"] is None else f"{t['measured']:.2f}"
        print(f"target {t['name']}: {value} (need {t['required']}) -> {'MET' if t['met'] else 'MISSED'}")
    print("slopes: " + ", ".join(f"{v} {'-' if s is None else f'{s:.2f}'}" for v, s in slopes.items()))
    stem = "implicit_scaling" + ("" if args.dtype == "float32" else f"_{args.dtype}")
    stem += "_cpu_time" if args.cpu_time else ""
    harness.write_results(stem, markdown=render_markdown(payload), payload=payload, json_path=args.json,
                          no_write=args.no_write)
    print(f"uptime: {end}; total {run.elapsed_s:.1f} s")


if __name__ == "__main__":
    main()
