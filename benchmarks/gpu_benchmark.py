"""GPU targets of the CUDA kernels, each against a baseline on the same GPU in the same run.

* GPA forward, B=256 sequences, F=32, P=17, float32: the fused kernel (one launch) against the
  pure-PyTorch loop (`reference_gpa.gpa_loop` with `torch.linalg.svd`), same iteration count;
  target <= 100 us per call and >= 50x faster.
* special_procrustes on 1e6 float32 matrices against the `torch.linalg.svd` reference; target >= 20x.
* one_step backward (GPALayer, same GPA inputs): backward time / forward time; target <= 1.

Timing with CUDA events, median of repeats after warm-up. Run on a machine with a GPU:
    python benchmarks/gpu_benchmark.py [--json PATH] [--out-md PATH]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import procrustes  # noqa: E402
from procrustes import reference, reference_gpa  # noqa: E402


def cuda_time_ms(fn, repeats=20, warmup=3):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def sequences(B, F, P, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(B, 1, P, 3, generator=g)
    S = base + 0.1 * torch.randn(B, F, P, 3, generator=g)
    Q, _ = torch.linalg.qr(torch.randn(B * F, 3, 3, generator=g))
    return (S @ Q.reshape(B, F, 3, 3).mT).to(device)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--out-md", type=Path, default=ROOT / "benchmarks" / "results" / "gpu_benchmark.md")
    args = parser.parse_args()
    assert torch.cuda.is_available(), "needs a CUDA device"
    dev = torch.device("cuda")
    rows = {}
    S = sequences(256, 32, 17, dev)
    with torch.no_grad():
        n_iter = procrustes.gpa(S).n_iter
        fused = cuda_time_ms(lambda: procrustes.gpa(S))
        loop = cuda_time_ms(lambda: reference_gpa.gpa_loop(S, n_iter=n_iter, polar=reference_gpa.svd_polar), repeats=5)
    rows["gpa forward B=256 F=32 P=17 (us)"] = fused * 1e3
    rows["gpa pure-PyTorch loop, same n_iter (us)"] = loop * 1e3
    rows["gpa speedup"] = loop / fused
    M = torch.randn(1_000_000, 3, 3, device=dev)
    with torch.no_grad():
        ours = cuda_time_ms(lambda: procrustes.special_procrustes(M))
        svd = cuda_time_ms(lambda: reference.special_procrustes_svd(M), repeats=5)
    rows["special_procrustes 1e6 (ms)"] = ours
    rows["torch.linalg.svd reference 1e6 (ms)"] = svd
    rows["special_procrustes speedup"] = svd / ours
    x = S.clone().requires_grad_()
    layer = procrustes.GPALayer()
    fwd = cuda_time_ms(lambda: layer(x))
    out = layer(x)
    loss = out.square().sum()
    bwd = cuda_time_ms(lambda: torch.autograd.grad(loss, x, retain_graph=True))
    rows["one_step forward with grad (us)"] = fwd * 1e3
    rows["one_step backward (us)"] = bwd * 1e3
    rows["one_step backward / forward"] = bwd / fwd
    targets = [
        ("GPA forward <= 100 us", rows["gpa forward B=256 F=32 P=17 (us)"] <= 100),
        ("GPA forward >= 50x the PyTorch loop", rows["gpa speedup"] >= 50),
        ("special_procrustes >= 20x the SVD reference", rows["special_procrustes speedup"] >= 20),
        ("one_step backward <= 1x forward", rows["one_step backward / forward"] <= 1),
    ]
    name = torch.cuda.get_device_name()
    lines = [f"# GPU benchmark ({name}, torch {torch.__version__})", "", "`python benchmarks/gpu_benchmark.py`", "",
             "| measurement | value |", "|---|---:|"] + [f"| {k} | {v:.4g} |" for k, v in rows.items()]
    lines += ["", "## Targets", ""] + [f"- {t}: **{'MET' if ok else 'MISSED'}**" for t, ok in targets]
    text = "\n".join(lines) + "\n"
    print(text)
    args.out_md.write_text(text)
    if args.json:
        args.json.write_text(json.dumps(dict(device=name, rows=rows, targets=targets), indent=2))


if __name__ == "__main__":
    main()
