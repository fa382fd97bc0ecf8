"""PNG figures of a run: the loss curve, and ground truth against reconstruction for a few frames."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_losses(log_csv: Path, out_png: Path) -> None:
    plt = _pyplot()
    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("loss", "reprojection", "nuclear"):
        values = [float(r[key]) for r in rows]
        if not all(np.isnan(values)):
            ax.plot(steps, values, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def plot_reconstructions(gt: np.ndarray, pred: np.ndarray, out_png: Path, frames=(0, 10, 20)) -> None:
    """gt, pred (F, P, 3) in the camera frame: side views (x against depth z), where the
    reconstruction differs from the input; depth is shown with the better of its two signs."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.2))
    for ax, f in zip(np.atleast_1d(axes), frames):
        g, p = gt[f] - gt[f].mean(0), pred[f] - pred[f].mean(0)
        if np.abs(p[:, 2] - g[:, 2]).mean() > np.abs(-p[:, 2] - g[:, 2]).mean():
            p = p * np.array([1, 1, -1])
        ax.scatter(g[:, 0], g[:, 2], s=12, label="ground truth")
        ax.scatter(p[:, 0], p[:, 2], s=12, marker="x", label="reconstruction")
        ax.set_title(f"frame {f}: x vs depth")
        ax.set_aspect("equal")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
