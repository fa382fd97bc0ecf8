"""Forward + backward ns per item of the 2-D Kabsch op (procrustes.ops.kabsch2d) against
roma.rigid_points_registration on the same (B, P, 2) float32 data, loss R.sum() + t.sum(),
best of N runs. Run on a quiet machine with one thread:

    OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/kabsch2d_vs_roma.py
"""
import argparse
import time

import torch

from procrustes.ops.kabsch2d import kabsch2d


def ours(X, Y):
    R, t, _, _ = kabsch2d(X, Y, None, False, False)
    return R, t


def theirs(X, Y):
    import roma

    return roma.rigid_points_registration(X, Y)


def best_ns_per_item(fn, X, Y, repeats):
    best = float("inf")
    for _ in range(repeats + 1):  # the first run warms up
        Xl, Yl = X.clone().requires_grad_(), Y.clone().requires_grad_()
        start = time.perf_counter()
        R, t = fn(Xl, Yl)
        (R.sum() + t.sum()).backward()
        best = min(best, time.perf_counter() - start)
    return best / X.shape[0] * 1e9


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=100_000)
    parser.add_argument("--points", type=int, nargs="+", default=[17, 100])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    for P in args.points:
        X = torch.randn(args.batch, P, 2, generator=g)
        Y = X @ torch.tensor([[0.6, -0.8], [0.8, 0.6]]) + 0.05 * torch.randn(args.batch, P, 2, generator=g)
        a = best_ns_per_item(ours, X, Y, args.repeats)
        b = best_ns_per_item(theirs, X, Y, args.repeats)
        print(f"B={args.batch} P={P} float32 fwd+bwd: kabsch2d {a:8.1f} ns/item   roma {b:8.1f} ns/item   ({b / a:.1f}x)")


if __name__ == "__main__":
    main()
