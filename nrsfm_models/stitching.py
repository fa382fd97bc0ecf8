"""Reconstructing a sequence from overlapping windows, with one depth sign throughout.

The model reconstructs each window on its own, and orthographic NRSfM cannot tell a shape from
its mirror image (z -> -z), so neighbouring windows may come out with opposite depth signs.
Non-overlapping windows give no way to notice. Here windows overlap, by half a window by default,
and each window's sign is chained to its predecessor's: window i is mirrored when its centred
depths over the shared frames anticorrelate with window i-1's (already aligned) ones. This uses
only the model's own output, never the ground truth.

Every frame is then taken from the window in which it lies most centrally (furthest from the
window's edges, where the sequence model sees the least context), so each frame is still
reconstructed, and scored, exactly once.

Mirroring a window flips z in the camera frame (camera_shape -> camera_shape D, D = diag(1, 1, -1))
and turns its cameras R into D R D. These stay proper rotations, and the reprojected xy is
unchanged.
"""
from __future__ import annotations

from typing import List

import torch

MIRROR = torch.tensor([1.0, 1.0, -1.0])


def window_starts(n_frames: int, window: int, stride: int) -> List[int]:
    """Starts of windows of ``window`` frames every ``stride`` frames, plus one that ends at the
    last frame when the stride does not land there, so every frame is covered."""
    if not 1 <= stride <= window <= n_frames:
        raise ValueError(f"need 1 <= stride <= window <= frames; got stride {stride}, window {window}, "
                         f"frames {n_frames}")
    starts = list(range(0, n_frames - window + 1, stride))
    if starts[-1] + window < n_frames:
        starts.append(n_frames - window)
    return starts


def centred_depth(camera_shape: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(…, F, P) depth minus each frame's mean depth over its visible points; 0 where unseen."""
    m = mask.double()
    z = camera_shape[..., 2].double()
    mean = (z * m).sum(-1, keepdim=True) / m.sum(-1, keepdim=True).clamp_min(1.0)
    return (z - mean) * m


def chained_signs(camera_shape: torch.Tensor, mask: torch.Tensor, starts: List[int]) -> torch.Tensor:
    """(N,) +1 or -1 per window: the depth signs that make each window agree with the previous
    one over their shared frames. The first window keeps its sign. A window with no shared
    visible depth, or an exact tie, also keeps the previous window's sign."""
    depth = centred_depth(camera_shape, mask)
    window = camera_shape.shape[1]
    signs = torch.ones(len(starts), dtype=torch.float64)
    for i in range(1, len(starts)):
        shift = starts[i] - starts[i - 1]
        overlap = window - shift
        if overlap <= 0:
            signs[i] = signs[i - 1]
            continue
        agreement = (depth[i - 1, shift:] * depth[i, :overlap]).sum()
        signs[i] = signs[i - 1] * (-1.0 if agreement < 0 else 1.0)
    return signs


def chained_residue_signs(camera_shapes: List[torch.Tensor], masks: List[torch.Tensor]) -> torch.Tensor:
    """(d,) +1 or -1 per residue of a sequence reconstructed as d interleaved subsequences
    (frames r, r + d, ...; ``camera_shapes[r]`` (F_r, P, 3), each with one sign throughout):
    residue r takes residue r - 1's sign, flipped when its frames' centred depths
    anticorrelate with those of the frames just before them (which are residue r - 1's).
    Neighbouring frames are nearly the same shape, so this is the overlap rule of
    ``chained_signs`` with frame pairs in place of shared frames."""
    depths = [centred_depth(shape, mask) for shape, mask in zip(camera_shapes, masks)]
    signs = torch.ones(len(depths), dtype=torch.float64)
    for r in range(1, len(depths)):
        n = depths[r].shape[0]  # residue r never has more frames than residue r - 1
        signs[r] = signs[r - 1] * (-1.0 if (depths[r] * depths[r - 1][:n]).sum() < 0 else 1.0)
    return signs


def owners(n_frames: int, window: int, starts: List[int]):
    """For every frame, (window index, position in it) of the window where it is most central."""
    frame = torch.arange(n_frames)
    best_window = torch.zeros(n_frames, dtype=torch.long)
    best_margin = torch.full((n_frames,), -1, dtype=torch.long)
    for i, start in enumerate(starts):
        pos = frame - start
        inside = (pos >= 0) & (pos < window)
        margin = torch.minimum(pos, window - 1 - pos)
        better = inside & (margin > best_margin)
        best_window[better] = i
        best_margin[better] = margin[better]
    return best_window, frame - torch.as_tensor(starts)[best_window]


def mirror_where(tensors: dict, flip: torch.Tensor) -> dict:
    """``tensors`` with the items (along the leading dims of ``flip``) where ``flip`` is True
    mirrored: ``camera_shape`` and ``pred`` get z -> -z, ``rotation`` R -> D R D (module
    docstring); every other entry is passed through. Serves whole windows (flip (N,) over
    (N, window, ...)) and single frames (flip (F,) over (F, ...))."""
    out = dict(tensors)
    if not bool(flip.any()):
        return out
    for key in ("camera_shape", "pred", "rotation"):
        if key not in tensors:
            continue
        x = tensors[key]
        D = MIRROR.to(x.dtype)
        mirrored = D[:, None] * x * D if key == "rotation" else x * D
        where = flip.reshape(flip.shape + (1,) * (x.ndim - flip.ndim))
        out[key] = torch.where(where, mirrored, x)
    return out


def mirror_windows(windowed: dict, signs: torch.Tensor) -> dict:
    """``windowed`` with the windows of sign -1 mirrored (module docstring)."""
    return mirror_where(windowed, signs < 0)


def stitch(windowed: dict, n_frames: int, starts: List[int]) -> dict:
    """Per-frame tensors (F, …) from per-window ones (N, window, …), each frame from its owner."""
    window = next(iter(windowed.values())).shape[1]
    which, pos = owners(n_frames, window, starts)
    return {k: v[which, pos] for k, v in windowed.items()}
