"""Cutting sequences into training windows of F frames, normalised.

A window holds F frames ``dilation`` frames apart (1: consecutive). Spacing them out widens
the range of views and poses one window sees for the same F: under a slow camera, 32
consecutive frames see the body from a narrow arc, and the low-rank and GPA terms then say
little about depth (docs/results.md, "Why frames fail one by one").

Normalisation (per window): every frame is centred on the mean of its visible 2-D points
(the 3-D ground truth on its own visible 3-D centroid), then the whole window, 2-D and 3-D
alike, is divided by one scale: the RMS of the centred visible 2-D points over the window.
One scale per window keeps the frames' relative sizes (it is one deforming body) and keeps
W and S in the same units; ``scale`` is returned to undo it. The visibility mask travels with
every window and is what the GPA layer receives as its weights.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .sequence import DataError, Sequence


@dataclass
class Windows:
    W: torch.Tensor  # (N, F, P, 2) normalised observations
    mask: torch.Tensor  # (N, F, P) visibility as 0/1 weights
    S: Optional[torch.Tensor]  # (N, F, P, 3) normalised ground truth, if known
    scale: torch.Tensor  # (N,) the factor the window was divided by
    start: torch.Tensor  # (N,) first frame of each window in its sequence
    name: str

    def __len__(self) -> int:
        return self.W.shape[0]


def _centre(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    m = mask[..., None].astype(np.float64)
    count = np.maximum(m.sum(-2, keepdims=True), 1.0)
    return (x - (x * m).sum(-2, keepdims=True) / count) * m


def fitting_dilation(n_frames: int, length: int, dilation: int) -> int:
    """The largest dilation up to ``dilation`` at which each of the d interleaved subsequences
    of an ``n_frames`` sequence still holds a window of ``length`` frames: a short sequence is
    trained and reconstructed with closer frames rather than refused."""
    return max(1, min(dilation, n_frames // max(length, 1)))


def make_windows(sequence: Sequence, length: int = 32, stride: Optional[int] = None, dtype=torch.float32,
                 dilation: int = 1) -> Windows:
    """Windows of ``length`` frames ``dilation`` apart, one every ``stride`` frames (default:
    ``length``, no overlap). With ``dilation`` d > 1 the frames of a window share one residue
    modulo d, and every residue gets windows: in each residue's subsequence (frames r, r + d,
    ...) they start every max(1, stride // d) subsequence frames, so about the same span of
    time separates neighbouring windows as with consecutive frames. A sequence too short for
    one window is an error."""
    stride = length if stride is None else stride
    if length < 1 or stride < 1 or dilation < 1:
        raise ValueError(f"make_windows: length, stride and dilation must be >= 1; got {length}, {stride}, {dilation}")
    F, span = sequence.n_frames, (length - 1) * dilation + 1
    if F < span:
        raise DataError(f"{sequence.name}: {F} frames, fewer than one window of {length} frames {dilation} apart "
                        f"({span} frames)")
    if dilation == 1:
        starts = np.arange(0, F - span + 1, stride)
    else:
        step = max(1, stride // dilation) * dilation
        starts = np.sort(np.concatenate([np.arange(r, F - span + 1, step) for r in range(min(dilation, F - span + 1))]))
    return windows_at(sequence, length, starts, dtype, dilation)


def windows_at(sequence: Sequence, length: int, starts, dtype=torch.float32, dilation: int = 1) -> Windows:
    """The windows of ``length`` frames ``dilation`` apart that start at ``starts``, normalised
    (module docstring)."""
    starts = np.asarray(starts, dtype=np.int64)
    idx = starts[:, None] + dilation * np.arange(length)[None]
    mask = sequence.mask[idx]
    W = _centre(sequence.W[idx], mask)
    counts = np.maximum(mask.sum((-2, -1)), 1)
    scale = np.sqrt((W**2).sum((-3, -2, -1)) / counts)
    scale = np.where(scale > 0, scale, 1.0)
    W = W / scale[:, None, None, None]
    S = None
    if sequence.S is not None:
        S = torch.as_tensor(_centre(sequence.S[idx], mask) / scale[:, None, None, None], dtype=dtype)
    return Windows(torch.as_tensor(W, dtype=dtype), torch.as_tensor(mask, dtype=dtype), S,
                   torch.as_tensor(scale, dtype=dtype), torch.as_tensor(starts), sequence.name)


def concat_windows(parts: list) -> Windows:
    """The windows of several sequences as one training set; they must share the point count."""
    counts = {w.name: w.W.shape[2] for w in parts}
    if len(set(counts.values())) > 1:
        raise DataError(f"sequences trained together must have one number of points; got {counts}")
    S = None if any(w.S is None for w in parts) else torch.cat([w.S for w in parts])
    return Windows(torch.cat([w.W for w in parts]), torch.cat([w.mask for w in parts]), S,
                   torch.cat([w.scale for w in parts]), torch.cat([w.start for w in parts]),
                   "+".join(w.name for w in parts))
