"""A short tour of the ops: `python -m procrustes.demo` (or `make demo`).

1. Recover 10k random rigid motions from noisy correspondences with one batched call.
2. Gradients stay finite where a generic SVD backward is NaN (identical point sets).
3. Use kabsch inside an optimisation: learn a shape whose best alignment matches a target.
"""
from __future__ import annotations

import math
import time

import torch

import procrustes
from procrustes import reference


def _random_rotations(n: int, g: torch.Generator) -> torch.Tensor:
    q = torch.randn(n, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ),
        -1,
    ).reshape(n, 3, 3)  # fmt: skip


def recover_motions(g: torch.Generator) -> None:
    B, P = 10_000, 17
    X = torch.randn(B, P, 3, generator=g)
    R_true = _random_rotations(B, g)
    t_true = torch.randn(B, 3, generator=g)
    Y = X @ R_true.mT + t_true[:, None] + 0.01 * torch.randn(B, P, 3, generator=g)
    procrustes.kabsch(X[:8], Y[:8])  # the first call pays one-time dispatcher and thread-pool set-up
    start = time.perf_counter()
    R, t, _ = procrustes.kabsch(X, Y)
    elapsed = time.perf_counter() - start
    cos = ((R * R_true).sum((-2, -1)) - 1) / 2
    err = torch.rad2deg(torch.acos(cos.clamp(-1, 1)))
    print(f"1. {B} rigid motions, {P} points each, noise 0.01: recovered in {elapsed * 1e3:.1f} ms")
    print(f"   rotation error: median {err.median():.3f} deg, max {err.max():.3f} deg; "
          f"translation error max {(t - t_true).abs().max():.4f}")


def degenerate_gradients() -> None:
    cube = torch.tensor([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    X = cube.clone().requires_grad_()
    R, t, _ = procrustes.kabsch(X, cube)
    (grad,) = torch.autograd.grad((R * torch.arange(9.0).reshape(3, 3)).sum() + t.sum(), X)
    Xn = cube.clone().requires_grad_()
    Rn, tn, _, _ = reference.kabsch_svd(Xn, cube)
    (grad_naive,) = torch.autograd.grad((Rn * torch.arange(9.0).reshape(3, 3)).sum() + tn.sum(), Xn)
    print("2. identical cubes (triple singular value):")
    print(f"   procrustes gradient finite: {bool(torch.isfinite(grad).all())}; "
          f"naive torch.linalg.svd gradient finite: {bool(torch.isfinite(grad_naive).all())}")


def fit_shape(g: torch.Generator) -> None:
    target = torch.randn(20, 3, generator=g)
    observed = target @ _random_rotations(1, g)[0].mT + 3.0  # the target seen in another pose
    shape = torch.zeros(20, 3)
    shape[:, 0] = torch.linspace(-1, 1, 20)  # start from a degenerate (collinear) shape
    shape.requires_grad_()
    opt = torch.optim.Adam([shape], lr=0.05)
    losses = []
    for _ in range(300):
        loss = (procrustes.align_points(shape, observed) - observed).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    print("3. learn a shape through the alignment (collinear start, 300 Adam steps):")
    print(f"   aligned residual {losses[0]:.4f} -> {losses[-1]:.2e}; all losses finite: "
          f"{all(math.isfinite(v) for v in losses)}")


def main() -> None:
    print(f"procrustes {procrustes.__version__}, backend: {procrustes.backend()}, torch {torch.__version__}")
    g = torch.Generator().manual_seed(0)
    recover_motions(g)
    degenerate_gradients()
    fit_shape(g)


if __name__ == "__main__":
    main()
