"""Cost of the PRN gradient against the GPA layer's forward and backward modes (CPU).

Same inputs for every method in one run: sequences of a deforming random shape (relative
deformation 0.3), every frame under its own random rotation. Measured per configuration
(B sequences, F frames, P points, dtype), median of repeats after a warm-up:

* ``fwd C++``      -- ``procrustes.gpa`` without grad (the fused kernel), tol 1e-8;
* ``fwd torch``    -- the pure-PyTorch loop ``reference_gpa.gpa_loop`` with ``torch.linalg.svd``
  for the polar factors (no extension code), same tol;
* ``one_step``, ``unroll``, ``implicit``, ``prn_vjp``, ``prn`` (dense, as published) --
  the time of the backward call alone: the forward with grad runs outside the timer, then
  ``torch.autograd.grad`` of a linear loss sum(aligned * G) (so no loss-specific cost is
  included) is timed with ``retain_graph``.

Timing and memory follow ``benchmarks/harness.py``: warm-up, then the median of ``--repeats``
samples of ``--min-repeat-s`` (default 0: one call per sample) within a time budget per method
(a call longer than the budget is timed once). Inputs: ``procrustes.testing.gpa_sequences``.

Memory (``--memory``): the peak resident-set growth (VmHWM after a reset, see harness.py)
while a fresh subprocess runs one forward and one backward of the method (one size per F at
P=17, B=1, plus B=256, F=32), next to the dominant term of each cost formula. PRN dense is skipped where its Jacobians would need
more than ``--prn-max-gb`` (3 copies of (3PF)^2 float64 per sequence) and marked "skipped".

Run:  python benchmarks/gpa_vs_prn.py [--quick] [--memory] [--json PATH] [--no-write] [--threads N]
          [--repeats N] [--min-repeat-s S] [--prn-max-gb GB]
Writes benchmarks/results/gpa_vs_prn.{md,json,png} (``_quick`` with --quick).
"""
from __future__ import annotations

import argparse
import json

import harness  # first: puts the in-tree package on sys.path
import numpy as np
import torch

import procrustes
from procrustes import gpa_modes, reference_gpa
from procrustes.testing import gpa_sequences

BACKWARDS = gpa_modes.names()
METHODS = ("fwd C++", "fwd torch") + BACKWARDS
FORMULAS = {
    "fwd C++": ("O(K F P) time, O(F P) memory", "K: iterations"),
    "fwd torch": ("O(K F P) time, O(F P) memory", "K batched torch ops per iteration"),
    "one_step": ("O(F P) time, O(F P) memory", ""),
    "unroll": ("O(K F P) time, O(K F P) memory", ""),
    "implicit": ("O(K F P) time, O(F P) memory", "K: conjugate-gradient steps, 10-60 measured, not growing with F"),
    "prn_vjp": ("O(F^2 P + F^3) time, O(F^2 + F P) memory", ""),
    "prn": ("O(F^3 P + P^3 F^2) time, O(P^2 F^2) memory", "dense (3PF)^2 Jacobian"),
}


def make_inputs(B, F, P, dtype, seed=0):
    """Sequences (no translation) and the loss's cotangent G, drawn in float64 and cast."""
    g = torch.Generator().manual_seed(seed)
    S = gpa_sequences(B, F, P, deformation=0.3, translation=0.0, generator=g).S
    G = torch.randn(B, F, P, 3, dtype=torch.float64, generator=g)
    return S.to(dtype), G.to(dtype)


PRN_MAX_FLOPS = 3e11  # a PRN dense call above this (minutes on this machine) is skipped


def prn_dense_flops(F, P):
    """Dominant terms per sequence: C (A^+ B) and K blockdiag(T kron R_i): 2 (3PF)^2 3F + 2 (3PF) (3P)^2 F."""
    n = 3 * P * F
    return 2 * n * n * 3 * F + 2 * n * (3 * P) ** 2 * F


def prn_dense_gb(B, F, P):
    return 3 * (3 * P * F) ** 2 * 8 / 1e9  # per sequence: sequences are processed one at a time


def method_call(method, S, G):
    if method == "fwd C++":
        def run():
            with torch.no_grad():
                procrustes.gpa(S)
        return run
    if method == "fwd torch":
        def run():
            with torch.no_grad():
                reference_gpa.gpa_loop(S, polar=reference_gpa.svd_polar)
        return run
    x = S.clone().requires_grad_()
    loss = (procrustes.gpa(x, backward=method).aligned * G).sum()

    def run():
        torch.autograd.grad(loss, x, retain_graph=True)
    return run


def measure(configs, repeats, min_repeat_s, budget_s, prn_max_gb, log):
    rows = []
    for B, F, P, dtype in configs:
        S, G = make_inputs(B, F, P, dtype)
        with torch.no_grad():
            n_iter = procrustes.gpa(S).n_iter.float().median().item()
        for method in METHODS:
            row = dict(method=method, B=B, F=F, P=P, dtype=str(dtype).replace("torch.", ""), n_iter=n_iter)
            if method == "prn" and prn_dense_gb(B, F, P) > prn_max_gb:
                row.update(seconds=None, skipped=f"Jacobian memory {prn_dense_gb(B, F, P):.1f} GB per sequence")
            elif method == "prn" and B * prn_dense_flops(F, P) > PRN_MAX_FLOPS:
                row.update(seconds=None, skipped=f"about {B * prn_dense_flops(F, P) / 1e9:.0f} GFLOP per call")
            else:
                timing = harness.time_call(method_call(method, S, G), repeats=repeats, min_repeat_s=min_repeat_s,
                                           budget_s=budget_s)
                row.update(seconds=timing.median_s, repeats=timing.repeats)
            rows.append(row)
            log(row)
    return rows


def memory_child(spec):
    """Runs in the subprocess (``--memory-child``): one JSON line with the peak RSS growth."""
    torch.set_num_threads(1)
    dtype = getattr(torch, spec["dtype"])
    tiny, tiny_g = make_inputs(1, 4, 5, dtype)
    method_call(spec["method"], tiny, tiny_g)()  # one-off lazy initialisation, not counted
    S, G = make_inputs(spec["B"], spec["F"], spec["P"], dtype)
    record, _ = harness.measure_peak(lambda: method_call(spec["method"], S, G)())
    harness.print_child_record(record)


def peak_rss_mb(method, B, F, P, dtype):
    """Peak resident-set growth (MB) of one forward + backward in a fresh process."""
    m = harness.run_memory_child(__file__, dict(method=method, B=B, F=F, P=P, dtype=dtype), timeout=600)
    return None if "error" in m else m["peak_growth_bytes"] / 2**20


def fit_slope(rows, method, B, P, dtype):
    pts = [(r["F"], r["seconds"]) for r in rows
           if r["method"] == method and r["B"] == B and r["P"] == P and r["dtype"] == dtype and r.get("seconds")]
    if len(pts) < 2:
        return None
    F, t = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(F, t, 1)[0])


def lookup(rows, method, B, F, P, dtype):
    for r in rows:
        if (r["method"], r["B"], r["F"], r["P"], r["dtype"]) == (method, B, F, P, dtype):
            return r.get("seconds")
    return None


def render(rows, slopes, memory, targets, env, elapsed_s):
    lines = ["# GPA layer vs PRN gradient: cost (CPU)", "",
             "Generated by `benchmarks/gpa_vs_prn.py` (see its docstring). Times are medians in ms; "
             "backward rows time the backward call alone; `x PRN` = PRN dense time / method time.", ""]
    lines += harness.environment_lines(env) + [f"- total time: {elapsed_s:.0f} s", ""]
    lines += ["## Targets (F=32, P=17)", ""] + targets + [""]
    lines += ["## Cost formulas and fitted log-log slopes against F (P=17, B=1)", "",
              "| method | formula | slope (float32) | slope (float64) |", "|---|---|---:|---:|"]
    for m in METHODS:
        s32, s64 = slopes.get((m, "float32")), slopes.get((m, "float64"))
        fmt = lambda s: "-" if s is None else f"{s:.2f}"  # noqa: E731
        lines.append(f"| {m} | {FORMULAS[m][0]} | {fmt(s32)} | {fmt(s64)} |")
    if memory:
        lines += ["", "## Peak memory (MB of resident-set growth for one forward + backward, fresh process, float64)", "",
                  "| B | F | P | " + " | ".join(memory[0]["by_method"].keys()) + " |",
                  "|---|---|---|" + "---:|" * len(memory[0]["by_method"])]
        for m in memory:
            vals = ["-" if v is None else f"{v:.1f}" for v in m["by_method"].values()]
            lines.append(f"| {m['B']} | {m['F']} | {m['P']} | " + " | ".join(vals) + " |")
    lines += ["", "## Times", ""]
    groups = sorted({(r["dtype"], r["B"], r["P"]) for r in rows})
    for dtype, B, P in groups:
        lines += [f"### {dtype}, B={B}, P={P}", "",
                  "| F | n_iter | " + " | ".join(f"{m} ms" for m in METHODS) + " | one_step x PRN | implicit x PRN |",
                  "|---|---:|" + "---:|" * (len(METHODS) + 2)]
        for F in sorted({r["F"] for r in rows if (r["dtype"], r["B"], r["P"]) == (dtype, B, P)}):
            cells, n_iter = [], "-"
            for m in METHODS:
                r = next(x for x in rows if (x["method"], x["B"], x["F"], x["P"], x["dtype"]) == (m, B, F, P, dtype))
                n_iter = f"{r['n_iter']:.0f}"
                cells.append("skipped" if r.get("seconds") is None else f"{r['seconds'] * 1e3:.3g}")
            prn_t = lookup(rows, "prn", B, F, P, dtype)
            ratio = lambda m: "-" if not prn_t or not lookup(rows, m, B, F, P, dtype) else f"{prn_t / lookup(rows, m, B, F, P, dtype):.0f}x"  # noqa: E731
            lines.append(f"| {F} | {n_iter} | " + " | ".join(cells) + f" | {ratio('one_step')} | {ratio('implicit')} |")
        lines.append("")
    skipped = sorted({(r["B"], r["F"], r["P"], r["skipped"]) for r in rows if r.get("skipped")})
    if skipped:
        lines += ["Skipped PRN dense runs:", ""] + [f"- B={b}, F={f}, P={p}: {why}" for b, f, p, why in skipped]
    return "\n".join(lines) + "\n"


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, dtype in zip(axes, ("float32", "float64")):
        for m in METHODS:
            pts = sorted((r["F"], r["seconds"]) for r in rows if r["method"] == m and r["B"] == 1 and r["P"] == 17
                         and r["dtype"] == dtype and r.get("seconds"))
            if pts:
                ax.loglog([p[0] for p in pts], [p[1] * 1e3 for p in pts], marker="o", label=m)
        ax.set_xlabel("F (frames)")
        ax.set_ylabel("ms")
        ax.set_title(f"one sequence, P=17, {dtype}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    harness.add_standard_arguments(parser, quick="under 60 s: B=1, P=17, F <= 64 and B=256, F=32, P=17 float32; 3 repeats, "
                                   "0.5 s budget per method", threads=1,
                                   repeats="timed repeats per measurement (default 5, quick 3)",
                                   min_repeat_s="minimum length of one repeat (default 0: one call per sample)",
                                   memory_child=True)
    parser.add_argument("--prn-max-gb", type=float, default=3.0)
    parser.add_argument("--memory", action="store_true", help="also measure peak memory in subprocesses")
    args = parser.parse_args()
    if args.memory_child:
        memory_child(json.loads(args.memory_child))
        return
    torch.set_num_threads(args.threads)
    run = harness.Run()
    dtypes = (torch.float32, torch.float64)
    if args.quick:
        configs = [(1, F, 17, dt) for dt in dtypes for F in (8, 16, 32, 64)] + [(256, 32, 17, torch.float32)]
        repeats, budget = 3, 0.5
    else:
        configs = [(1, F, P, dt) for dt in dtypes for P in (17, 31, 100) for F in (8, 16, 32, 64, 128)]
        configs += [(256, F, P, dt) for dt in dtypes for P in (17, 31) for F in (8, 16, 32)]
        configs += [(256, 64, 17, torch.float32), (256, 32, 100, torch.float32)]
        repeats, budget = 5, 2.0
    repeats = args.repeats or repeats
    min_repeat_s = args.min_repeat_s if args.min_repeat_s is not None else 0.0
    rows = measure(configs, repeats, min_repeat_s, budget, args.prn_max_gb,
                   lambda r: print(f"{r['method']:>10} B={r['B']:<3} F={r['F']:<3} P={r['P']:<3} {r['dtype']}: "
                                   + ("skipped" if r.get('seconds') is None else f"{r['seconds'] * 1e3:.3f} ms"),
                                   flush=True))
    slopes = {(m, dt): fit_slope(rows, m, 1, 17, dt) for m in METHODS for dt in ("float32", "float64")}
    targets = []
    for dtype in ("float32", "float64"):
        for B in (1, 256):
            prn_t = lookup(rows, "prn", B, 32, 17, dtype)
            for m, need in (("one_step", 100), ("implicit", 20)):
                t = lookup(rows, m, B, 32, 17, dtype)
                if prn_t and t:
                    ratio = prn_t / t
                    targets.append(f"- {dtype}, B={B}: `{m}` is {ratio:.0f}x cheaper than PRN dense "
                                   f"(need >= {need}x) -> **{'MET' if ratio >= need else 'MISSED'}**")
                else:
                    targets.append(f"- {dtype}, B={B}: `{m}` vs PRN dense: not measured in this run")
        s = slopes.get(("one_step", dtype))
        if s is not None:
            targets.append(f"- {dtype}: log-log slope of `one_step` against F = {s:.2f} (need <= 1.2) -> "
                           f"**{'MET' if s <= 1.2 else 'MISSED'}**")
    memory = []
    if args.memory:
        sizes = [(1, 32, 17)] if args.quick else [(1, F, 17) for F in (8, 16, 32, 64, 128)] + [(256, 32, 17)]
        for B, F, P in sizes:
            memory.append(dict(B=B, F=F, P=P, by_method={m: (None if m == "prn" and prn_dense_gb(1, F, P) > args.prn_max_gb
                                                           else peak_rss_mb(m, B, F, P, "float64")) for m in METHODS}))
    elapsed = run.elapsed_s
    env = run.environment(torch_threads=torch.get_num_threads())
    text = render(rows, slopes, memory, targets, env, elapsed)
    print("\n".join(targets))
    payload = dict(environment=env, quick=args.quick, repeats=repeats, min_repeat_s=min_repeat_s, budget_s=budget,
                   elapsed_s=elapsed, rows=rows, slopes={f"{m}/{dt}": s for (m, dt), s in slopes.items()},
                   memory=memory, targets=targets)
    harness.write_results("gpa_vs_prn_quick" if args.quick else "gpa_vs_prn", markdown=text, payload=payload,
                          json_path=args.json, no_write=args.no_write, figures={"png": lambda path: plot(rows, path)})


if __name__ == "__main__":
    main()
