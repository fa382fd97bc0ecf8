"""One depth sign per frame, taken from a whole-sequence factorisation (BMM), without ground truth.

The learned model reconstructs a sequence window by window. Under orthographic projection
every frame's shape X (camera frame, P x 3) and its mirror image X D, D = diag(1, 1, -1),
reproject to the same 2-D points, so nothing in one window fixes the sign, and the window
chain (stitching.py) carries it only as far as neighbouring windows agree.

Dai et al.'s block matrix method (baselines/bmm.py) sees the whole sequence at once: one
corrective matrix gives every frame's camera, and each camera's sign is fixed against the
previous frame's (consecutive cameras turn by less than 90 degrees). Its depths therefore
share one sign over the whole sequence, up to a single global reflection, whatever the body
does. Its shapes can be worse than the model's, but the sign of a frame's depth is a much
coarser fact than the depth itself: it only needs BMM's depth to correlate with the true one.

So each frame keeps the model's depth and takes the sign under which its centred depth
correlates with BMM's centred depth for that frame. The global reflection BMM leaves open is
the one that agrees with most of the model's frames (weighted by how clearly they agree), so
the model's majority sign is kept and only the minority is flipped. A frame is flipped only
when the correlation with its mirror image exceeds ``margin``: a frame that BMM's depth barely
distinguishes from its mirror keeps the sign the window chain gave it.

Where this is better than the GPA-mean repair (frame_signs.py): a body whose mirror image is
close to another of its own poses (a dancer turning in front of a fixed camera) gives the
sequence's mean shape no preference, while BMM's cameras still carry one sign through the
turn. The margin was chosen on the development takes (protocol.SIGN_MARGINS), not on a
reported sequence.

BMM needs complete tracks: where points are missing it runs on the points observed in every
frame, and the depths are compared over those. It also needs enough frames and such points
(baselines/bmm.max_rank), and tracks that some basis of shapes under an orthographic camera
fits. Where it cannot give a reference, :func:`factorisation_signs` returns None and the caller falls back to the
GPA-mean repair. BMM is deterministic, so its result is cached per set of tracks: evaluation
during training asks for the same sequence many times.
"""
from __future__ import annotations

import hashlib
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from .stitching import centred_depth

MARGIN = 0.2  # chosen on the development takes: protocol.SIGN_MARGINS, docs/results.md
_CACHE_SIZE = 8


@dataclass
class ReferenceSigns:
    """``signs`` (F,) +1 or -1 per frame; ``correlation`` (F,) of each frame's centred depth
    (as the model gave it) with the reference's, after the reference's global reflection (NaN
    where a frame has no depth spread or a non-finite point); ``K`` the reference's basis size;
    ``converged`` whether every iterative step of BMM met its tolerance; ``points`` (P,) the
    points BMM saw and the correlation is taken over (those observed in every frame)."""

    signs: torch.Tensor
    correlation: torch.Tensor
    K: int
    converged: bool
    points: torch.Tensor


_cache: "OrderedDict[str, tuple]" = OrderedDict()


def _fingerprint(tracks: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(tracks, dtype=np.float64).tobytes()).hexdigest() + str(tracks.shape)


def reference_shapes(tracks: np.ndarray):
    """BMM's camera-frame shapes (F, P, 3) of complete (F, P, 2) tracks, with its K and
    convergence flag, or None where BMM cannot give one (too few frames or points, a single
    point per frame, tracks that no K basis shapes under an orthographic camera fit). Cached
    per set of tracks."""
    from .baselines.bmm import BMMNotConverged, bmm, max_rank
    from .data.sequence import DataError
    from .errors import ConfigError

    tracks = np.asarray(tracks, dtype=np.float64)
    key = _fingerprint(tracks)
    if key in _cache:
        _cache.move_to_end(key)
        return _cache[key]
    if not np.isfinite(tracks).all() or max_rank(*tracks.shape[:2]) < 1:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BMMNotConverged)  # reported as ``converged``
            result = bmm(tracks)
        entry = (result.S, result.K, result.converged)
    except (ConfigError, DataError, np.linalg.LinAlgError):
        entry = None  # cached too: a failure costs as long as a success
    _cache[key] = entry
    if len(_cache) > _CACHE_SIZE:
        _cache.popitem(last=False)
    return entry


def signs_from_reference(camera_shape: torch.Tensor, reference: torch.Tensor, margin: float = MARGIN) -> tuple:
    """(signs (F,), correlation (F,)): each frame of ``camera_shape`` (F, P, 3) flipped where
    its centred depth correlates with ``reference``'s (F, P, 3; same frames and points, any
    global depth reflection) below ``-margin``, after choosing the reference's reflection that
    agrees with most of the frames (module docstring)."""
    if camera_shape.ndim != 3 or camera_shape.shape[-1] != 3:
        raise ValueError(f"signs_from_reference: camera_shape must have shape (F, P, 3); got "
                         f"{tuple(camera_shape.shape)}")
    if reference.shape != camera_shape.shape:
        raise ValueError(f"signs_from_reference: reference must have camera_shape's shape "
                         f"{tuple(camera_shape.shape)}; got {tuple(reference.shape)}")
    if not 0 <= margin < 1:
        raise ValueError(f"signs_from_reference: margin must lie in [0, 1); got {margin}")
    every = torch.ones(camera_shape.shape[:2])
    a, b = centred_depth(camera_shape, every), centred_depth(torch.as_tensor(reference), every)
    correlation = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
    known = torch.isfinite(correlation)
    if correlation[known].sum() < 0:  # BMM's global reflection: the one most frames agree with
        correlation = -correlation
    signs = torch.where(correlation < -margin, -1.0, 1.0).to(torch.float64)  # NaN compares False: kept
    return signs, correlation


def factorisation_signs(camera_shape: torch.Tensor, mask: torch.Tensor, tracks, margin: float = MARGIN):
    """:class:`ReferenceSigns` for a reconstruction ``camera_shape`` (F, P, 3) of the tracks
    ``tracks`` (F, P, 2, the sequence's own image coordinates, frames in temporal order), with
    BMM as the reference. BMM needs complete tracks, so with points missing (``mask`` (F, P))
    it runs on the points observed in every frame, and each frame's depth is compared over
    those points only (``points`` in the result). None where BMM cannot give a reference: too
    few such points or frames, or tracks no basis fits."""
    tracks = np.asarray(tracks, dtype=np.float64)
    if tracks.shape != tuple(camera_shape.shape[:2]) + (2,):
        raise ValueError(f"factorisation_signs: tracks must have shape (F, P, 2) = "
                         f"{tuple(camera_shape.shape[:2]) + (2,)}; got {tracks.shape}")
    if tuple(torch.as_tensor(mask).shape) != tracks.shape[:2]:
        raise ValueError(f"factorisation_signs: mask must have shape (F, P) = {tracks.shape[:2]}; got "
                         f"{tuple(torch.as_tensor(mask).shape)}")
    always = torch.as_tensor(mask).bool().all(0).numpy()
    if always.sum() < 4:  # BMM's minimum (baselines/bmm.max_rank); fewer are planar anyway
        return None
    reference = reference_shapes(tracks[:, always])
    if reference is None:
        return None
    S, K, converged = reference
    signs, correlation = signs_from_reference(camera_shape[:, torch.as_tensor(always)], torch.as_tensor(S), margin)
    return ReferenceSigns(signs, correlation, K, converged, torch.as_tensor(always))
