"""How much of a CPU training step is matrix products, how close they run to torch's own
matrix-product rate, and how much faster oneDNN runs the same products.

Each run of ``nrsfm results`` trains on one thread, and its training steps are nearly all of
its time. This benchmark profiles the real step (benchmarks/training_step.py's ``Trainer``:
the TrainConfig defaults, ``draw_batch``, the model, the loss and Adam) with torch.profiler,
adds up the self time and the floating-point operations of its matrix products (aten::mm,
addmm, bmm; the profiler counts 2 * m * n * k for each), and sets their rate beside plain
``torch.mm`` calls timed with the same thread count:

* a large square product (the library's sustained rate for float32 products);
* the step's products with the most work, shape by shape, as the profiler recorded them.

If the step's products already run at about the square product's rate, no rewrite of the code
around them makes a step cheaper than their time. That bound is the rate of torch's own BLAS
(MKL in the x86 wheels), not of the core: so the same shapes are also timed through oneDNN,
the other matrix-product library inside the same torch: as models/onednn_linear.py calls it
(``_linear_pointwise``, ordinary tensors in and out) and through ``mkldnn_linear`` (which
converts to oneDNN's own tensors and back in each call), and the whole step is timed with each
``TrainConfig.linear_backend`` (models/onednn_linear.py: "onednn", the default, and "aten"), interleaved round by round. The
two round differently, so their losses drift apart, as two CPUs' runs do. Run:
    python benchmarks/training_gemm.py [--sequence NAME] [--threads 1] [--steps 20] [--rounds 6] [--json PATH]
        [--no-write]
"""
from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import harness  # first: puts the in-tree package on sys.path
import torch
from torch.profiler import ProfilerActivity, profile

from nrsfm_models.config import TrainConfig
from nrsfm_models.models import onednn_linear
from nrsfm_models.models.onednn_linear import onednn_available
from training_step import Trainer, in_mode, training_windows

MATRIX_PRODUCTS = ("aten::mm", "aten::addmm", "aten::bmm")
TRAINING_MODE = (True, False)  # deterministic, without the NaN fill: what nrsfm train runs
TOP_SHAPES = 3
BACKENDS = {"plain": "aten", "oneDNN": "onednn"}  # name in the table: TrainConfig.linear_backend


def product_rate(m: int, k: int, n: int) -> float:
    """GFLOP/s of ``torch.mm`` on (m, k) @ (k, n) float32: the median of harness.time_call."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    return 2 * m * k * n / harness.time_call(lambda: a @ b, repeats=7, min_repeat_s=0.1).median_s / 1e9


def onednn_rate(m: int, k: int, n: int, *, route: bool) -> float:
    """GFLOP/s of the same product, (m, k) @ (k, n), in oneDNN: ``route``, as
    models/onednn_linear.py calls it (``_linear_pointwise`` on ordinary tensors); else through
    ``mkldnn_linear``, which takes oneDNN's own tensors, converted to and back in each call."""
    a, w = torch.randn(m, k), torch.randn(n, k)
    if route:
        call = lambda: onednn_linear._product(a, w)  # noqa: E731
    else:
        call = lambda: torch._C._nn.mkldnn_linear(a.to_mkldnn(), w.to_mkldnn(), None).to_dense()  # noqa: E731
    return 2 * m * k * n / harness.time_call(call, repeats=7, min_repeat_s=0.1).median_s / 1e9


def interleaved_steps(cfg: TrainConfig, steps: int, rounds: int) -> dict:
    """ms per step (median over rounds of ``steps`` steps) of the step with each linear_backend,
    two trainers from the same seed stepped in turn."""
    windows = training_windows(cfg)
    trainers = {name: Trainer(replace(cfg, linear_backend=backend), windows) for name, backend in BACKENDS.items()}
    samples = {name: [] for name in trainers}
    for round_ in range(rounds + 1):  # round 0 warms both up
        for name, trainer in trainers.items():
            def run():
                started = time.perf_counter()
                for _ in range(steps):
                    trainer.step()
                return (time.perf_counter() - started) / steps

            elapsed = in_mode(*TRAINING_MODE, run)
            if round_:
                samples[name].append(elapsed * 1e3)
    return {name: {"ms_per_step": statistics.median(v), "spread": max(v) / min(v),
                   "loss_after": trainers[name].loss} for name, v in samples.items()}


def _mm_shape(event) -> tuple:
    """(m, k, n) of an mm / addmm event from its recorded input shapes (bmm: batch folded into m)."""
    shapes = [s for s in event.input_shapes if s]
    if event.key == "aten::addmm":
        (m, k), (_, n) = shapes[1], shapes[2]
    elif event.key == "aten::bmm":
        (b, m, k), (_, _, n) = shapes[0], shapes[1]
        m *= b
    else:
        (m, k), (_, n) = shapes[0], shapes[1]
    return m, k, n


def measure(cfg: TrainConfig, steps: int, rounds: int) -> dict:
    # the profile needs torch's own products: the profiler counts the FLOPs of aten's only
    trainer = Trainer(replace(cfg, linear_backend="aten"), training_windows(cfg))
    # the median step: the window draws vary a little from step to step
    step_s = in_mode(*TRAINING_MODE, lambda: harness.time_call(trainer.step, repeats=steps, min_repeat_s=0.0,
                                                                 warmup=3).median_s)

    def profiled():
        with profile(activities=[ProfilerActivity.CPU], with_flops=True, record_shapes=True) as prof:
            started = time.perf_counter()
            for _ in range(steps):
                trainer.step()
            elapsed = time.perf_counter() - started
        return prof, elapsed / steps

    prof, profiled_step_s = in_mode(*TRAINING_MODE, profiled)
    events = [e for e in prof.key_averages() if e.key in MATRIX_PRODUCTS]
    product_s = sum(e.self_cpu_time_total for e in events) / 1e6 / steps  # the profiler reports microseconds
    flops = sum(e.flops for e in events) / steps
    by_shape = {}
    for e in prof.key_averages(group_by_input_shape=True):
        if e.key in MATRIX_PRODUCTS and e.flops:
            shape = _mm_shape(e)
            entry = by_shape.setdefault(shape, {"flops": 0.0, "calls": 0})
            entry["flops"] += e.flops / steps
            entry["calls"] += e.count // steps
    top = sorted(by_shape.items(), key=lambda item: -item[1]["flops"])[:TOP_SHAPES]
    onednn = onednn_available()

    def rates(shape):
        return {"mm_gflops": product_rate(*shape),
                "onednn_gflops": onednn_rate(*shape, route=True) if onednn else None,
                "onednn_converted_gflops": onednn_rate(*shape, route=False) if onednn else None}

    square_rates = rates((1024, 1024, 1024))
    square = square_rates["mm_gflops"]
    rate = flops / product_s / 1e9
    return {"square": square_rates,
            "interleaved": interleaved_steps(cfg, steps, rounds) if onednn and rounds else None,
            "step_ms": step_s * 1e3, "profiled_step_ms": profiled_step_s * 1e3,
            "products_ms": product_s * 1e3, "products_share": product_s / profiled_step_s,
            "products_gflop_per_step": flops / 1e9, "products_gflops": rate, "square_gflops": square,
            "products_vs_square": rate / square,
            "products_per_step": {e.key: e.count // steps for e in events},
            "top_shapes": [{"m_k_n": list(shape), "calls_per_step": v["calls"], "share_of_flops": v["flops"] / flops,
                            **rates(shape)} for shape, v in top],
            "run_3000_steps_s": 3000 * step_s, "run_3000_steps_products_s": 3000 * product_s,
            "steps": steps, "rounds": rounds, "last_loss": trainer.loss}


def markdown(cfg: TrainConfig, r: dict, env: dict) -> str:
    calls = ", ".join(f"{k} x{v}" for k, v in r["products_per_step"].items())
    lines = ["# Matrix products in one training step (CPU)", "",
             f"TrainConfig defaults on `{cfg.sequence}` (batch {cfg.batch} windows of {cfg.window} frames, "
             f"K = {cfg.n_basis}, width {cfg.width}), deterministic mode without the NaN fill (what `nrsfm train` "
             f"runs), {env['threads']} thread(s), with `linear_backend = \"aten\"` (torch's BLAS: the profiler counts "
             f"the FLOPs of aten's products only). The median of {r['steps']} timed steps; then {r['steps']} steps "
             f"profiled (torch.profiler with FLOP counts). Products: {calls} per step. Their time is the profiler's "
             "self time: it leaves out the bias copy under addmm and the products inside the procrustes ops (Eigen, "
             "not aten); their share is of the profiled step.", "",
             "| quantity | value |", "|---|---:|",
             f"| time per step | {r['step_ms']:.1f} ms (profiled: {r['profiled_step_ms']:.1f} ms) |",
             f"| of it in matrix products | {r['products_ms']:.1f} ms ({r['products_share']:.0%}) |",
             f"| their work | {r['products_gflop_per_step']:.2f} GFLOP per step |",
             f"| their rate in the step | {r['products_gflops']:.1f} GFLOP/s |",
             f"| torch.mm 1024 x 1024 x 1024, same thread count | {r['square_gflops']:.1f} GFLOP/s |",
             f"| the step's products against the square product | {r['products_vs_square']:.2f} |",
             f"| a 3000-step run, as timed | {r['run_3000_steps_s']:.0f} s |",
             f"| of it in the products alone | {r['run_3000_steps_products_s']:.0f} s |",
             "", "The square product and the shapes with the most work, each timed alone, GFLOP/s: torch.mm (torch's "
             "BLAS); oneDNN as `linear_backend = \"onednn\"` calls it (`_linear_pointwise` on ordinary tensors); "
             "oneDNN through `mkldnn_linear`, which converts to its own tensors and back in each call:", "",
             "| m x k x n | calls per step | share of the step's product FLOPs | torch.mm | oneDNN, the route "
             "| oneDNN, converting |", "|---|---:|---:|---:|---:|---:|",
             f"| 1024 x 1024 x 1024 | | | {_rates_cells(r['square'])} |"]
    lines += [f"| {' x '.join(map(str, s['m_k_n']))} | {s['calls_per_step']} | {s['share_of_flops']:.0%} "
              f"| {_rates_cells(s)} |" for s in r["top_shapes"]]
    if r["interleaved"]:
        plain, dnn = r["interleaved"]["plain"], r["interleaved"]["oneDNN"]
        lines += ["", f"The whole step with `linear_backend` aten (plain) and onednn (every linear layer's products "
                  f"in oneDNN), two trainers from the same seed stepped in turn: the median over {r['rounds']} rounds "
                  f"of {r['steps']} steps. The losses differ by rounding alone, which compounds along a run.", "",
                  "| step | ms per step | against plain | spread | loss after the last step |",
                  "|---|---:|---:|---:|---:|"]
        lines += [f"| {name} | {v['ms_per_step']:.1f} | {v['ms_per_step'] / plain['ms_per_step']:.2f} "
                  f"| {v['spread']:.2f} | {v['loss_after']:.6g} |" for name, v in (("plain", plain), ("oneDNN", dnn))]
    lines += ["", *harness.environment_lines(env)]
    return "\n".join(lines) + "\n"


def _rates_cells(rates: dict) -> str:
    return " | ".join("n/a" if rates[key] is None else f"{rates[key]:.1f}"
                      for key in ("mm_gflops", "onednn_gflops", "onednn_converted_gflops"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", default="akhter_drink", help="a bundled sequence (default %(default)s)")
    parser.add_argument("--steps", type=int, default=20, help="steps timed, and as many profiled")
    parser.add_argument("--rounds", type=int, default=6,
                        help="rounds of --steps steps of the plain and the oneDNN step (0: skip them)")
    harness.add_standard_arguments(parser, threads=1)
    args = parser.parse_args()
    if args.steps < 1 or args.rounds < 0:
        parser.error(f"--steps must be >= 1 and --rounds >= 0 (got {args.steps}, {args.rounds})")
    run = harness.Run()
    cfg = TrainConfig(sequence=args.sequence, plots=False)
    with harness.using_threads(args.threads):
        results = measure(cfg, args.steps, args.rounds)
    env = run.environment(threads=args.threads, steps=args.steps, rounds=args.rounds, sequence=args.sequence)
    text = markdown(cfg, results, env)
    print(text.split("## Environment")[0])
    harness.write_results("training_gemm", markdown=text, payload={"results": results, "environment": env},
                          json_path=args.json, no_write=args.no_write)


if __name__ == "__main__":
    main()
