"""Evaluation metrics. Every number the project reports carries the name of its metric; the
families are never mixed (docs/results.md). Shapes: (F, P, 3) per sequence, points as rows;
an optional mask (F, P) selects the visible points (default: all).

* ``mpjpe_best_flip``: C3DPO-style MPJPE: per frame, prediction and ground truth centred on
  their (visible) centroid, mean point error for z and for -z, the better of the two; no
  rotation or scale alignment; mean over frames.
* ``stress``: C3DPO's Stress: mean over point pairs j < k of | |g_j - g_k| - |p_j - p_k| |
  (the code's convention, not the paper's halved one), mean over frames.
* ``e3d``: per-frame normalised Frobenius error |S^_f - S_f|_F / |S_f|_F, mean over frames, with
  the alignment named: ``"none"``, ``"flip"`` (better of z / -z), ``"rotation"`` (per-frame
  optimal SO(3) rotation, no scale) or ``"orthogonal"`` (per-frame optimal O(3) matrix, i.e.
  reflections allowed, as in Kong & Lucey's evaluation: the better of the rotation-aligned
  prediction and its mirror image).
* ``mirrored_frames``: a diagnostic, not an error: which frames have their depth mirrored against
  the sequence's majority (the sign of the per-frame correlation of centred predicted and true
  depth). One global alignment can undo a mirrored sequence but not mirrored segments.
* ``akhter_error``: the Akhter/Dai metric (``compareStructs``): GT divided by s (mean over the
  3F coordinate rows of the population std across points) and re-centred per row, the
  prediction divided by s; one global orthonormal 3x3 (least squares, then U V^T, reflections
  allowed) aligns the whole predicted sequence; mean point error, mean over frames.
"""
from __future__ import annotations

from typing import Optional

import torch

import procrustes

from .arrays import as_tensor

FLIP_Z = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)


def _prepare(pred, gt, mask):
    pred, gt = as_tensor(pred, dtype=torch.float64), as_tensor(gt, dtype=torch.float64)
    if pred.shape != gt.shape or pred.shape[-1] != 3:
        raise ValueError(f"metrics: pred and gt must have one shape (F, P, 3); got {tuple(pred.shape)} and {tuple(gt.shape)}")
    m = torch.ones(pred.shape[:-1], dtype=torch.float64) if mask is None else as_tensor(mask, dtype=torch.float64)
    return pred, gt, m


def _centre(x, m):
    return x - (x * m[..., None]).sum(-2, keepdim=True) / m.sum(-1, keepdim=True)[..., None].clamp(min=1)


def mpjpe_best_flip(pred, gt, mask: Optional[torch.Tensor] = None) -> float:
    pred, gt, m = _prepare(pred, gt, mask)
    p, g = _centre(pred, m), _centre(gt, m)
    err = [((q - g).norm(dim=-1) * m).sum(-1) / m.sum(-1).clamp(min=1) for q in (p, p * FLIP_Z)]
    return torch.minimum(*err).mean().item()


def stress(pred, gt, mask: Optional[torch.Tensor] = None) -> float:
    pred, gt, m = _prepare(pred, gt, mask)
    P = pred.shape[-2]
    j, k = torch.triu_indices(P, P, offset=1)
    dp = (pred[..., j, :] - pred[..., k, :]).norm(dim=-1)
    dg = (gt[..., j, :] - gt[..., k, :]).norm(dim=-1)
    pair_mask = m[..., j] * m[..., k]
    return ((dp - dg).abs() * pair_mask).sum(-1).div(pair_mask.sum(-1).clamp(min=1)).mean().item()


def e3d(pred, gt, align: str = "none", mask: Optional[torch.Tensor] = None) -> float:
    pred, gt, m = _prepare(pred, gt, mask)
    w = m[..., None]
    norm = (gt * w).flatten(-2).norm(dim=-1)
    if align == "none":
        return (((pred - gt) * w).flatten(-2).norm(dim=-1) / norm).mean().item()
    if align == "flip":
        errs = [(((q - gt) * w).flatten(-2).norm(dim=-1)) for q in (pred, pred * FLIP_Z)]
        return (torch.minimum(*errs) / norm).mean().item()
    if align in ("rotation", "orthogonal"):
        candidates = (pred, pred * FLIP_Z) if align == "orthogonal" else (pred,)
        errs = []
        for q in candidates:
            R = procrustes.special_procrustes((gt * w).mT @ q)  # maximises tr((q R^T)^T gt) per frame
            errs.append(((q @ R.mT - gt) * w).flatten(-2).norm(dim=-1))
        return (torch.stack(errs).amin(0) / norm).mean().item()
    raise ValueError(f"e3d: align must be 'none', 'flip', 'rotation' or 'orthogonal'; got {align!r}")


def akhter_error(pred, gt) -> float:
    pred, gt, _ = _prepare(pred, gt, None)
    rows = gt.permute(0, 2, 1)  # (F, 3, P): the 3F coordinate rows
    s = rows.std(dim=-1, unbiased=False).mean()
    g = (rows - rows.mean(dim=-1, keepdim=True)) / s
    p = pred.permute(0, 2, 1) / s
    G, Pm = g.permute(1, 0, 2).reshape(3, -1), p.permute(1, 0, 2).reshape(3, -1)
    Y = _least_squares_3x3(Pm, G)  # G ~ Y Pm
    U, _, Vh = torch.linalg.svd(Y)
    aligned = (U @ Vh) @ p  # (F, 3, P)
    return (aligned - g).norm(dim=1).mean().item()


def _least_squares_3x3(Pm: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """The minimum-norm Y (3 x 3) minimising |G - Y Pm|_F, Pm and G (3, N), through the 3 x 3
    normal equations and an eigen-decomposition cut at 1e-12 of the largest eigenvalue.
    ``torch.linalg.lstsq`` is not usable here: on a rank-deficient Pm (a flat reconstruction,
    zero depth) its result varied from call to call (0.546 or 2.78 on the same input)."""
    vals, vecs = torch.linalg.eigh(Pm @ Pm.T)
    keep = vals > 1e-12 * vals.max().clamp_min(torch.finfo(vals.dtype).tiny)
    inverse = (vecs * torch.where(keep, 1 / vals.clamp_min(torch.finfo(vals.dtype).tiny), 0.0)) @ vecs.T
    return (G @ Pm.T) @ inverse


def mirrored_frames(pred, gt, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(F,) bool: frames whose depth sign disagrees with the majority of the sequence."""
    pred, gt, m = _prepare(pred, gt, mask)
    p, g = _centre(pred, m)[..., 2] * m, _centre(gt, m)[..., 2] * m
    agrees = (p * g).sum(-1) > 0
    return agrees != (agrees.double().mean() >= 0.5)
