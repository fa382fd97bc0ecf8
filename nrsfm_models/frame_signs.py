"""One depth sign for every frame of a reconstruction, chosen without ground truth.

Orthographic NRSfM cannot tell a frame's shape X (camera frame, P x 3) from its mirror image
X D, D = diag(1, 1, -1): both reproject to the same 2-D points. Across frames the two are not
interchangeable, because the frames are views of one body. A mirror image of a body is not a
rotation of it (it swaps left and right while the point labels stay), so once every frame is
rotated onto the sequence's mean shape, a frame with the wrong sign lies far from that mean
and its mirror image lies close.

``consistent_frame_signs`` is coordinate descent on the generalised Procrustes objective over
the per-frame signs: align the sequence with its current signs (GPA), then give each frame the
sign whose rotation onto the mean leaves the smaller residual, and repeat until no sign
changes. A frame is only flipped when its mirror image fits clearly better (``margin``): a
near-planar frame fits both ways and keeps the sign the model gave it. The one global mirror
that no sign choice can fix is left as the model had it for most frames (the minority is what
gets flipped).

The mean shape is only evidence when the sequence is one body that mostly keeps its shape. A
body that deforms too much, or whose mirror image is close to one of its own poses (a walking
human seen from the front and from behind), gives a typical frame no clear preference for its
own sign over its mirror image. Then nothing is flipped: the repair applies only when the
median frame's other sign fits at least ``1 / (1 - margin)`` times worse than its chosen one
(``evidence``).

The descent starts from one pass in time order (``temporal_signs``). A model that drifts into
the mirror solution does so gradually, over a few frames, so no frame differs much from its
predecessor, and when half of the frames are mirrored the mean of all of them is a blend that
fits both signs equally. Comparing each frame with the GPA mean of the ``memory`` frames before
it (already corrected) keeps the body's chirality from before the drift and carries it
across.

stitching.py makes whole windows agree with their neighbours; this goes further, frame by
frame, and catches what the window chain cannot: a block of frames inside one window, or
blocks longer than a window, that the model reconstructed mirrored.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

import procrustes

from .stitching import MIRROR as _MIRROR

MIRROR = _MIRROR.to(torch.float64)
MARGIN = 0.25  # the default margin; the repair applies when the evidence reaches 1 / (1 - MARGIN)


@dataclass
class FrameSigns:
    """``signs`` (F,) +1 or -1 per frame; ``residual`` (F, 2) each frame's weighted
    mean-squared distance to the final mean shape after its best rotation, as given (column 0)
    and mirrored (column 1), in the input's units squared; ``iterations`` the descent's sweeps;
    ``converged`` whether a sweep changed no sign within ``max_iter``; ``evidence`` the median
    over frames of the residual of the other sign over that of the chosen one; ``applied``
    whether it was enough to flip anything (module docstring; when not, ``signs`` are all +1)."""

    signs: torch.Tensor
    residual: torch.Tensor
    iterations: int
    converged: bool
    evidence: float
    applied: bool


def _centred(X: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    centroid = (X * w[..., None]).sum(-2, keepdim=True) / w.sum(-1)[..., None, None].clamp_min(1e-300)
    return (X - centroid) * (w[..., None] > 0)


def _fit_residuals(X: torch.Tensor, w: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """(F, 2): weighted mean-squared residual of each frame (as given, mirrored) after its best
    rotation and translation onto ``mean`` (P, 3)."""
    candidates = torch.stack((X, X * MIRROR), 0)  # (2, F, P, 3)
    target = mean.expand_as(candidates)
    fit = procrustes.kabsch(candidates, target, w.expand(2, *w.shape))
    moved = candidates @ fit.rotation.mT + fit.translation[..., None, :]
    squared = ((moved - target).square().sum(-1) * w).sum(-1) / w.sum(-1).clamp_min(1e-300)
    return squared.T


def _signed(X: torch.Tensor, signs: torch.Tensor) -> torch.Tensor:
    return X * torch.where(signs[:, None, None] < 0, MIRROR, torch.ones(3, dtype=X.dtype))


def temporal_signs(X: torch.Tensor, w: torch.Tensor, margin: float, memory: int) -> torch.Tensor:
    """(F,) signs from one pass in time order: each frame keeps the correction of the frame
    before it unless the other sign fits the GPA mean of the ``memory`` frames before it
    (already corrected) clearly better. A model drifting into the mirror solution changes its
    shape gradually, so no frame differs much from its predecessor; the memory spans the
    drift and still holds the body's chirality from before it."""
    F = X.shape[0]
    signs = torch.ones(F, dtype=torch.float64)
    Y = X.clone()
    for f in range(1, F):
        lo = max(0, f - memory)
        if not bool(w[lo:f].any()) or not bool(w[f].any()):
            signs[f] = signs[f - 1]
            Y[f] = X[f] * (MIRROR if signs[f] < 0 else 1.0)
            continue
        reference = procrustes.gpa(Y[lo:f], w[lo:f]).mean
        as_given, mirrored = _fit_residuals(X[f:f + 1], w[f:f + 1], reference)[0].tolist()
        keep, other = (as_given, mirrored) if signs[f - 1] > 0 else (mirrored, as_given)
        signs[f] = -signs[f - 1] if other < (1 - margin) * keep else signs[f - 1]
        Y[f] = X[f] * (MIRROR if signs[f] < 0 else 1.0)
    return signs


def consistent_frame_signs(camera_shape: torch.Tensor, mask: torch.Tensor = None, *, margin: float = MARGIN,
                           max_iter: int = 20, memory: int = 30) -> FrameSigns:
    """The per-frame depth signs that make a reconstruction one body (module docstring).

    Args:
        camera_shape: (F, P, 3) the reconstruction, camera frame (depth is the last column).
        mask: optional (F, P) visibility; unseen points, and points that are not finite, take
            no part.
        margin: a frame is flipped only when its mirror image's residual is below ``1 - margin``
            times its own (and kept flipped only while it stays below ``1 / (1 - margin)``
            times): hysteresis, so that ambiguous frames do not oscillate.
        max_iter: sweeps of the descent at most.
        memory: frames behind each frame whose mean it is compared with in the first pass
            (0: no first pass, the descent starts from the model's signs).
    """
    if camera_shape.ndim != 3 or camera_shape.shape[-1] != 3:
        raise ValueError(f"consistent_frame_signs: camera_shape must have shape (F, P, 3); got "
                         f"{tuple(camera_shape.shape)}")
    F, P, _ = camera_shape.shape
    if mask is None:
        mask = torch.ones(F, P)
    if mask.shape != (F, P):
        raise ValueError(f"consistent_frame_signs: mask must have shape (F, P) = ({F}, {P}); got {tuple(mask.shape)}")
    if not 0 <= margin < 1:
        raise ValueError(f"consistent_frame_signs: margin must lie in [0, 1); got {margin}")
    if F < 2 or P < 4:  # one frame has no other to agree with; three points or fewer are planar
        return FrameSigns(torch.ones(F, dtype=torch.float64), torch.ones(F, 2, dtype=torch.float64), 0, True, 1.0,
                          False)
    # a non-finite point (a model's NaN) is treated as unseen rather than as a point at 0
    w = mask.to(torch.float64) * torch.isfinite(camera_shape).all(-1)
    X = _centred(torch.nan_to_num(camera_shape.to(torch.float64)), w)
    signs = temporal_signs(X, w, margin, memory) if memory > 0 else torch.ones(F, dtype=torch.float64)
    if (signs < 0).sum() * 2 > F:
        signs = -signs
    converged, iterations = False, 0
    for iterations in range(1, max_iter + 1):
        mean = procrustes.gpa(_signed(X, signs), w).mean
        residual = _fit_residuals(X, w, mean)
        as_given, mirrored = residual[:, 0], residual[:, 1]
        flip = torch.where(signs < 0, mirrored * (1 - margin) < as_given, mirrored < (1 - margin) * as_given)
        new = torch.where(flip, -1.0, 1.0).to(torch.float64)
        if (new < 0).sum() * 2 > F:  # keep the model's global sign: flip the minority
            new = -new
        if torch.equal(new, signs):
            converged = True
            break
        signs = new
    chosen = torch.where(signs > 0, residual[:, 0], residual[:, 1])
    other = torch.where(signs > 0, residual[:, 1], residual[:, 0])
    ratio = other / chosen.clamp_min(torch.finfo(torch.float64).tiny)
    evidence = float(ratio[torch.isfinite(ratio)].median()) if bool(torch.isfinite(ratio).any()) else 1.0
    applied = evidence >= 1 / (1 - margin)
    if not applied:
        signs = torch.ones(F, dtype=torch.float64)
    return FrameSigns(signs, residual, iterations, converged, evidence, applied)
