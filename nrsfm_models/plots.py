"""PNG figures of a run: the loss curve, and ground truth against reconstruction for a few frames.
matplotlib is optional: callers check have_matplotlib() and skip the figures without it."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


LOSS_TERMS = ("loss", "reprojection", "nuclear", "canonicalization", "mean_shape", "temporal")


def have_matplotlib() -> bool:
    import importlib.util

    return importlib.util.find_spec("matplotlib") is not None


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
    for key in LOSS_TERMS:  # every term the run logged (unweighted; "loss" is the weighted total)
        values = [float(r.get(key) or "nan") for r in rows]
        if not all(np.isnan(values)):
            ax.plot(steps, values, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.set_ylabel("loss term (normalised units, log scale)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def skeleton_edges(shape: np.ndarray) -> list:
    """Bones to draw for points without a known skeleton (the Akhter files have none): the
    minimum spanning tree of the distances between the points of a (P, 3) shape, which on a
    body links neighbouring markers. Drawing only; no metric uses it."""
    from scipy.sparse.csgraph import minimum_spanning_tree
    from scipy.spatial.distance import pdist, squareform

    tree = minimum_spanning_tree(squareform(pdist(shape))).tocoo()
    return list(zip(tree.row.tolist(), tree.col.tolist()))


def sequence_edges(sequence) -> list:
    """The bones a file provides (BVH hierarchy, Akhter ``list``, an npz ``edges`` entry; the
    bundled Akhter npz copies take theirs from the .mat they were made from), else a spanning
    tree of the median shape."""
    edges = sequence.extras.get("edges")
    if edges is None and sequence.name.startswith("akhter_"):
        edges = _bundled_akhter_edges(sequence.name.removeprefix("akhter_"), sequence.n_points)
    if edges is None:
        body = sequence.extras.get("S_world", sequence.S if sequence.S is not None else None)
        if body is None:
            body = np.concatenate([sequence.W, np.zeros_like(sequence.W[..., :1])], -1)
        edges = skeleton_edges(np.median(body - body.mean(1, keepdims=True), axis=0))
    return edges


def _bundled_akhter_edges(stem: str, n_points: int):
    from scipy.io import loadmat

    from .data.akhter import akhter_edges
    from .resources import bundled_path, list_bundled

    relative = f"akhter2008/{stem}.mat"
    if relative not in list_bundled():
        return None
    return akhter_edges(loadmat(bundled_path(relative), variable_names=["list"]), n_points)


def plot_reconstructions(gt: np.ndarray, pred: np.ndarray, out_png: Path, frames=None, edges=None) -> None:
    """gt, pred (F, P, 3) in the camera frame, drawn as skeletons in side view (x against depth
    z), where the reconstruction can differ from the input (its xy is the input's). Depth is
    shown with the better of its two signs, as MPJPE (best flip) scores it."""
    plt = _pyplot()
    F = len(gt)
    frames = frames if frames is not None else sorted({0, F // 3, (2 * F) // 3, F - 1})
    edges = edges if edges is not None else skeleton_edges(gt[0] - gt[0].mean(0))
    fig, axes = plt.subplots(1, len(frames), figsize=(3.0 * len(frames), 3.4))
    for ax, f in zip(np.atleast_1d(axes), frames):
        g, p = gt[f] - gt[f].mean(0), pred[f] - pred[f].mean(0)
        if np.abs(p[:, 2] - g[:, 2]).mean() > np.abs(-p[:, 2] - g[:, 2]).mean():
            p = p * np.array([1, 1, -1])
        for points, style, label in ((g, dict(color="tab:blue", lw=1.6), "ground truth"),
                                     (p, dict(color="tab:orange", lw=1.2, ls="--"), "reconstruction")):
            for a, b in edges:
                ax.plot(points[[a, b], 0], points[[a, b], 2], **style)
            ax.scatter(points[:, 0], points[:, 2], s=8, color=style["color"], label=label)
        ax.set_title(f"frame {f}: side view", fontsize=9)
        ax.set_xlabel("x (image, normalised units)", fontsize=8)
        ax.set_ylabel("depth z (normalised units)", fontsize=8)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
