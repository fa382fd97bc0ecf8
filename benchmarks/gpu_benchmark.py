"""GPU targets of the CUDA kernels, each against a baseline on the same GPU in the same run.

* GPA forward, B=256 sequences, F=32, P=17, float32: the fused kernel (one launch) against the
  pure-PyTorch loop (`reference_gpa.gpa_loop` with `torch.linalg.svd`), same iteration count;
  target <= 100 us per call and >= 50x faster.
* special_procrustes on 1e6 float32 matrices against the `torch.linalg.svd` reference; target >= 20x.
* one_step backward (GPALayer, same GPA inputs): backward time / forward time; target <= 1.

Timing: `benchmarks/harness.py`'s policy with CUDA events (3 warm-up calls, then the median of 20
repeats, 5 for the slow baselines, one call per repeat). Inputs: `procrustes.testing.gpa_sequences`.
Run on a machine with a GPU:
    python benchmarks/gpu_benchmark.py [--json PATH] [--out-md PATH] [--no-write]
(`--device cpu` runs the same code on the CPU with perf_counter: a smoke test, not a result.)
"""
from __future__ import annotations

import argparse
from pathlib import Path

import harness  # first: puts the in-tree package on sys.path
import torch

import procrustes
from procrustes import reference, reference_gpa
from procrustes.testing import gpa_sequences


def time_ms(fn, device, repeats=20, warmup=3):
    return harness.time_call(fn, repeats=repeats, warmup=warmup, min_repeat_s=0.0, device=device).median_s * 1e3


def sequences(B, F, P, device, seed=0):
    return gpa_sequences(B, F, P, deformation=0.1, translation=0.0, dtype=torch.float32, device=device, seed=seed).S


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    harness.add_standard_arguments(parser, no_write="do not write the markdown (nor its JSON) to --out-md's folder")
    parser.add_argument("--out-md", type=Path, default=harness.RESULTS_DIR / "gpu_benchmark.md")
    parser.add_argument("--device", default="cuda", help="cuda (default); cpu only to smoke-test the script")
    args = parser.parse_args()
    dev = torch.device(args.device)
    if dev.type == "cuda":
        assert torch.cuda.is_available(), "needs a CUDA device"
    run = harness.Run()
    rows = {}
    S = sequences(256, 32, 17, dev)
    with torch.no_grad():
        n_iter = procrustes.gpa(S).n_iter
        fused = time_ms(lambda: procrustes.gpa(S), dev)
        loop = time_ms(lambda: reference_gpa.gpa_loop(S, n_iter=n_iter, polar=reference_gpa.svd_polar), dev, repeats=5)
    rows["gpa forward B=256 F=32 P=17 (us)"] = fused * 1e3
    rows["gpa pure-PyTorch loop, same n_iter (us)"] = loop * 1e3
    rows["gpa speedup"] = loop / fused
    M = torch.randn(1_000_000, 3, 3, device=dev)
    with torch.no_grad():
        ours = time_ms(lambda: procrustes.special_procrustes(M), dev)
        svd = time_ms(lambda: reference.special_procrustes_svd(M), dev, repeats=5)
    rows["special_procrustes 1e6 (ms)"] = ours
    rows["torch.linalg.svd reference 1e6 (ms)"] = svd
    rows["special_procrustes speedup"] = svd / ours
    x = S.clone().requires_grad_()
    layer = procrustes.GPALayer()
    fwd = time_ms(lambda: layer(x), dev)
    out = layer(x)
    loss = out.square().sum()
    bwd = time_ms(lambda: torch.autograd.grad(loss, x, retain_graph=True), dev)
    rows["one_step forward with grad (us)"] = fwd * 1e3
    rows["one_step backward (us)"] = bwd * 1e3
    rows["one_step backward / forward"] = bwd / fwd
    targets = [
        ("GPA forward <= 100 us", rows["gpa forward B=256 F=32 P=17 (us)"] <= 100),
        ("GPA forward >= 50x the PyTorch loop", rows["gpa speedup"] >= 50),
        ("special_procrustes >= 20x the SVD reference", rows["special_procrustes speedup"] >= 20),
        ("one_step backward <= 1x forward", rows["one_step backward / forward"] <= 1),
    ]
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU smoke test: {dev}"
    lines = [f"# GPU benchmark ({name}, torch {torch.__version__})", "", "`python benchmarks/gpu_benchmark.py`", "",
             "| measurement | value |", "|---|---:|"] + [f"| {k} | {v:.4g} |" for k, v in rows.items()]
    lines += ["", "## Targets", ""] + [f"- {t}: **{'MET' if ok else 'MISSED'}**" for t, ok in targets]
    env = run.environment()
    lines += [""] + harness.environment_lines(env) + [f"- total time: {run.elapsed_s:.0f} s"]
    text = "\n".join(lines) + "\n"
    print(text)
    harness.write_results(args.out_md.stem, markdown=text, payload=dict(device=name, rows=rows, targets=targets,
                                                                       environment=env),
                          json_path=args.json, no_write=args.no_write, results_dir=args.out_md.parent)


if __name__ == "__main__":
    main()
