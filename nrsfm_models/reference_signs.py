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
when the correlation with its mirror image exceeds ``margin``. A frame that BMM's depth barely
distinguishes from its mirror (within the margin) keeps the window chain's sign (``"keep"``) or,
with ``unsure="previous frame"``, takes the sign under which its depth agrees with the previous
frame's final depth, chained in time order: consecutive frames of a body are alike, and the
window chain's sign is what a model that drifts into the mirror solution inside a window gets
wrong (dance kept 3 % of its frames mirrored that way, session 11). The defaults (``MARGIN``,
``UNSURE``) are the development rule's choice: margin 0.2 chained from session 11, margin 0
(where no frame lies within the margin) since session 18's regenerated round.

Where this is better than the GPA-mean repair (frame_signs.py): a body whose mirror image is
close to another of its own poses (a dancer turning in front of a fixed camera) gives the
sequence's mean shape no preference, while BMM's cameras still carry one sign through the
turn. The margin was chosen on the development takes (protocol.SIGN_MARGINS), not on a
reported sequence.

BMM needs complete tracks. Where points are missing, three policies (``MISSING_POLICIES``):
``"common"`` runs BMM on the points observed in every frame and compares the depths over
those; ``"fill"`` gives BMM every point, each missing one at the model's own reprojection of
it, and compares each frame over the points it observed (the default, ``MISSING``, since
session 18); ``"common, else fill"`` (the default from session 9 to 17) is ``"common"`` where
BMM can run on those points and ``"fill"`` where it cannot. Occlusion that moves about leaves
few or no points seen in every frame, so ``"common"`` alone often has nothing to run on; where
a group of points stays hidden for long, the model's guesses at them can mislead BMM's
cameras, which is why observed points came first until the regenerated development round
measured the other way. The choice is made on occluded development takes
(protocol.missing_point_rules). BMM also
needs enough frames and points (baselines/bmm.max_rank), and tracks that some basis of
shapes under an orthographic camera fits. Where it cannot give a reference,
:func:`factorisation_signs` returns None and the caller falls back to the GPA-mean repair.
BMM is deterministic, so its result is cached per set of tracks: evaluation during training
asks for the same sequence many times. Filled tracks hold the model's reprojection, which
changes as it trains, so they rarely hit the cache.
"""
from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from .arrays import as_tensor, fingerprint
from .stitching import centred_depth

MARGIN = 0.0  # chosen on the development takes: protocol.SIGN_MARGINS, docs/results.md
MISSING_POLICIES = ("common", "fill", "common, else fill")  # what BMM sees where points are missing (module docstring)
MISSING = "fill"  # chosen on occluded development takes: protocol.missing_point_rules, docs/results.md
# What a frame gets whose correlation with BMM is within the margin: the window chain's sign
# ("keep") or the one that agrees with the previous frame's final depth ("previous frame")
UNSURE_POLICIES = ("keep", "previous frame")
UNSURE = "keep"  # chosen on the development takes with MARGIN: protocol.SIGN_RULES, docs/results.md
_CACHE_SIZE = 8


@dataclass
class ReferenceSigns:
    """``signs`` (F,) +1 or -1 per frame; ``correlation`` (F,) of each frame's centred depth
    (as the model gave it) with the reference's, after the reference's global reflection (NaN
    where a frame has no depth spread or a non-finite point); ``K`` the reference's basis size;
    ``converged`` whether every iterative step of BMM met its tolerance; ``points`` (P,) the
    points BMM saw (all of them when it was given the missing ones, else those observed in
    every frame); ``missing`` how they were chosen (``"none"``: no point was missing;
    ``"common"`` or ``"fill"``: the policy as it was applied); ``filled`` how many missing
    point positions BMM was given at the model's reprojection; ``compared`` (F, P) the points
    each frame was compared over, and ``spread`` (F,) the norm of the reference's centred depth
    there, in the tracks' units (depth_spread.py takes the depth's magnitude from it)."""

    signs: torch.Tensor
    correlation: torch.Tensor
    K: int
    converged: bool
    points: torch.Tensor
    missing: str = "none"
    filled: int = 0
    compared: torch.Tensor = None
    spread: torch.Tensor = None


_cache: "OrderedDict[str, tuple]" = OrderedDict()


def reference_shapes(tracks: np.ndarray):
    """BMM's camera-frame shapes (F, P, 3) of complete (F, P, 2) tracks, with its K and
    convergence flag, or None where BMM cannot give one (too few frames or points, a single
    point per frame, tracks that no K basis shapes under an orthographic camera fit). Cached
    per set of tracks."""
    from .baselines.bmm import BMMNotConverged, bmm, max_rank
    from .data.sequence import DataError
    from .errors import ConfigError

    tracks = np.asarray(tracks, dtype=np.float64)
    key = fingerprint(tracks)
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


def signs_from_reference(camera_shape: torch.Tensor, reference: torch.Tensor, margin: float = MARGIN,
                         mask: torch.Tensor = None) -> tuple:
    """(signs (F,), correlation (F,)): each frame of ``camera_shape`` (F, P, 3) flipped where
    its centred depth correlates with ``reference``'s (F, P, 3; same frames and points, any
    global depth reflection) below ``-margin``, after choosing the reference's reflection that
    agrees with most of the frames (module docstring). With ``mask`` (F, P) each frame's depths
    are centred and compared over its visible points only."""
    if camera_shape.ndim != 3 or camera_shape.shape[-1] != 3:
        raise ValueError(f"signs_from_reference: camera_shape must have shape (F, P, 3); got "
                         f"{tuple(camera_shape.shape)}")
    if reference.shape != camera_shape.shape:
        raise ValueError(f"signs_from_reference: reference must have camera_shape's shape "
                         f"{tuple(camera_shape.shape)}; got {tuple(reference.shape)}")
    if mask is not None and tuple(mask.shape) != tuple(camera_shape.shape[:2]):
        raise ValueError(f"signs_from_reference: mask must have shape (F, P) = {tuple(camera_shape.shape[:2])}; "
                         f"got {tuple(mask.shape)}")
    if not 0 <= margin < 1:
        raise ValueError(f"signs_from_reference: margin must lie in [0, 1); got {margin}")
    seen = torch.ones(camera_shape.shape[:2]) if mask is None else as_tensor(mask).double()
    # an unseen point may hold anything, NaN included, and NaN * 0 would spoil its whole frame
    hide = lambda x: torch.where(seen[..., None] > 0, as_tensor(x).double(), 0.0)  # noqa: E731
    a, b = centred_depth(hide(camera_shape), seen), centred_depth(hide(reference), seen)
    correlation = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
    known = torch.isfinite(correlation)
    if correlation[known].sum() < 0:  # BMM's global reflection: the one most frames agree with
        correlation = -correlation
    signs = torch.where(correlation < -margin, -1.0, 1.0).to(torch.float64)  # NaN compares False: kept
    return signs, correlation


def factorisation_signs(camera_shape: torch.Tensor, mask: torch.Tensor, tracks, margin: float = MARGIN,
                        reprojection=None, missing: str = None, unsure: str = None):
    """:class:`ReferenceSigns` for a reconstruction ``camera_shape`` (F, P, 3) of the tracks
    ``tracks`` (F, P, 2, the sequence's own image coordinates, frames in temporal order), with
    BMM as the reference. Where points are missing (``mask`` (F, P)), ``missing`` (one of
    MISSING_POLICIES, None: the module's ``MISSING``) decides what BMM sees (module docstring);
    filling takes ``reprojection`` (F, P, 2: the model's reprojection of every point, in the
    tracks' units), and without it nothing is filled. ``unsure`` (one of UNSURE_POLICIES, None:
    the module's ``UNSURE``) is what a frame gets whose correlation with BMM is within the
    margin. None where BMM cannot give a reference: too few points or frames, or tracks no
    basis fits."""
    missing = MISSING if missing is None else missing
    unsure = UNSURE if unsure is None else unsure
    if unsure not in UNSURE_POLICIES:
        raise ValueError(f"factorisation_signs: unsure must be one of {', '.join(UNSURE_POLICIES)}; got {unsure!r}")
    if missing not in MISSING_POLICIES:
        raise ValueError(f"factorisation_signs: missing must be one of {', '.join(MISSING_POLICIES)}; got {missing!r}")
    tracks = np.asarray(tracks, dtype=np.float64)
    if tracks.shape != tuple(camera_shape.shape[:2]) + (2,):
        raise ValueError(f"factorisation_signs: tracks must have shape (F, P, 2) = "
                         f"{tuple(camera_shape.shape[:2]) + (2,)}; got {tracks.shape}")
    visible = as_tensor(mask).bool()
    if tuple(visible.shape) != tracks.shape[:2]:
        raise ValueError(f"factorisation_signs: mask must have shape (F, P) = {tracks.shape[:2]}; got "
                         f"{tuple(visible.shape)}")
    if reprojection is not None:
        reprojection = np.asarray(reprojection, dtype=np.float64)
        if reprojection.shape != tracks.shape:
            raise ValueError(f"factorisation_signs: reprojection must have the tracks' shape {tracks.shape}; got "
                             f"{reprojection.shape}")
    result = None
    if missing != "fill" or bool(visible.all()):
        result = _on_common_points(camera_shape, visible, tracks, margin)
    if result is None and missing != "common" and not bool(visible.all()) and reprojection is not None:
        result = _on_filled_tracks(camera_shape, visible, tracks, reprojection, margin)
    if result is not None and unsure == "previous frame":
        result.signs = chained_unsure_signs(camera_shape, visible, result.signs, ~(result.correlation.abs() >= margin))
    return result


def chained_unsure_signs(camera_shape: torch.Tensor, visible: torch.Tensor, signs: torch.Tensor,
                         unsure: torch.Tensor) -> torch.Tensor:
    """``signs`` (F,) with each ``unsure`` frame's sign replaced by the one under which its
    centred depth (``camera_shape`` (F, P, 3) times its sign, over the points it shares with the
    neighbour) agrees with the previous frame's, in time order; unsure frames before the first
    sure one are chained backwards from it. A frame sharing no depth with its neighbour, or
    with a non-finite point, keeps its sign. Nothing changes where no frame is sure."""
    sure = (~unsure).nonzero().flatten()
    if len(sure) == 0 or not bool(unsure.any()):
        return signs
    depth = centred_depth(torch.where(visible[..., None], camera_shape.double(), 0.0), visible)
    signs = signs.clone()
    first = int(sure[0])
    order = [(f, f - 1) for f in range(first + 1, len(signs))] + [(f, f + 1) for f in range(first - 1, -1, -1)]
    for f, neighbour in order:
        if not bool(unsure[f]):
            continue
        agreement = float((depth[f] * depth[neighbour]).sum()) * float(signs[neighbour])
        if math.isfinite(agreement) and agreement != 0:
            signs[f] = 1.0 if agreement > 0 else -1.0
    return signs





def _on_common_points(camera_shape, visible, tracks, margin):
    """BMM on the points observed in every frame, compared over those (None: BMM cannot run)."""
    points = visible.all(0)
    if points.sum() < 4:  # BMM's minimum (baselines/bmm.max_rank); fewer are planar anyway
        return None
    reference = reference_shapes(tracks[:, points.numpy()])
    if reference is None:
        return None
    S, K, converged = reference
    signs, correlation = signs_from_reference(camera_shape[:, points], torch.as_tensor(S), margin)
    compared = points.expand(visible.shape).clone()
    spread = _spread(S, points, compared)
    return ReferenceSigns(signs, correlation, K, converged, points, "none" if bool(visible.all()) else "common", 0,
                          compared, spread)


def _on_filled_tracks(camera_shape, visible, tracks, reprojection, margin):
    """BMM on every point, each missing one at ``reprojection``; each frame compared over its
    visible points (None: BMM cannot run)."""
    reference = reference_shapes(np.where(visible.numpy()[..., None], tracks, reprojection))
    if reference is None:
        return None
    S, K, converged = reference
    signs, correlation = signs_from_reference(camera_shape, torch.as_tensor(S), margin, visible)
    points = torch.ones(tracks.shape[1], dtype=torch.bool)
    spread = _spread(S, points, visible)
    return ReferenceSigns(signs, correlation, K, converged, points, "fill", int((~visible).sum()), visible.clone(), spread)


def _spread(S: np.ndarray, points: torch.Tensor, compared: torch.Tensor) -> torch.Tensor:
    """(F,) the norm of BMM's centred depth (``S``, its shapes over ``points``) over each
    frame's ``compared`` points."""
    from .depth_spread import depth_norms

    full = torch.zeros(tuple(compared.shape) + (3,), dtype=torch.float64)
    full[:, points] = torch.as_tensor(S, dtype=torch.float64)
    return depth_norms(full, compared)
