"""One reconstruction from several runs of the same tracks: each point's depth combined over the
runs, without ground truth.

Runs that differ only in their seed reconstruct the same frames differently, and their errors
are partly independent: on the development takes and the report the mean of three seeds' depths
scores below the mean of the three seeds' own errors on every sequence (docs/results.md,
"Combining the seeds"). Under orthography the observed x, y are every run's, so only the depth
(camera frame, centred on each frame's visible centroid) is combined, and the x, y of points
a run did not observe (its own prediction there) are averaged.

Depth is known only up to one sign per frame, and two runs may carry opposite signs: a whole run
mirrored (the Akhter/Dai metric allows one global reflection, so nothing in a run fixes it), or
single frames where a run's sign is unsure. ``combine`` therefore first turns each run to the
first run's global sign (the sign most of their common frames' depth products have), then gives each
run, frame by frame, the sign that agrees with the frames' consensus (their sum after the global
turn), and only then combines. Averaging unaligned depths would cancel a mirrored run against
the others and flatten the result toward zero depth.

A run whose frame is not finite (a diverged run, a frame it could not reconstruct) is left out
of that frame only; a frame no run reconstructed stays NaN. ``disagreement`` (F,) measures the
runs' spread around the combined depth, relative to its size: the RMS over the runs and the
observed points of (run - combined), over the RMS of the combined depth (0 where every run
puts the frame at zero depth, inf where the runs spread about a combined depth of zero). It is
high where the runs tell different stories, which is where no single run can be trusted either.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .errors import UserError

ENSEMBLE_RULES = ("mean", "median")
# chosen on the development takes (protocol.seed_ensembles); a test checks the two agree
DEFAULT_RULE = "mean"


class EnsembleError(UserError, ValueError):
    """Reconstructions that cannot be combined (not of the same tracks), or a wrong rule."""


@dataclass
class Combined:
    depth: np.ndarray  # (F, P) the combined depth
    signs: np.ndarray  # (N, F) the sign each run's frame was given before combining (+1 kept, -1 mirrored)
    members: np.ndarray  # (F,) how many runs had a finite frame there
    disagreement: np.ndarray  # (F,) the runs' RMS spread about the combined depth over its RMS (NaN: <2 runs)


def combine(depths, mask, rule: str = DEFAULT_RULE) -> Combined:
    """``depths`` (N, F, P): N runs' depths of the same F frames of P points, each frame centred
    (any units, the same for every run); ``mask`` (F, P) the observed points, which alone
    decide the signs and the disagreement. ``rule``: "mean" or "median" over the runs, point by
    point."""
    if rule not in ENSEMBLE_RULES:
        raise EnsembleError(f"rule must be one of {ENSEMBLE_RULES} (got {rule!r})")
    z = np.asarray(depths, dtype=np.float64)
    if z.ndim != 3 or z.shape[0] < 1:
        raise EnsembleError(f"depths must have shape (runs, frames, points); got {z.shape}")
    m = np.asarray(mask, dtype=bool)
    if m.shape != z.shape[1:]:
        raise EnsembleError(f"mask must have shape (frames, points) = {z.shape[1:]}; got {m.shape}")
    finite = (np.isfinite(z) | ~m).all(-1) & m.any(-1)  # (N, F): a frame with a NaN at an observed point is left out
    zm = np.where(finite[..., None] & m, z, 0.0)
    # the global turn: each run against the first run with a finite frame, by a vote of the
    # frames (a sum of products would let one deep frame outvote all the others)
    signs = np.ones(z.shape[:2])
    first = int(np.argmax(finite.any(1)))
    for i in range(len(z)):
        votes = np.sign((zm[i] * zm[first]).sum(-1)).sum()
        signs[i] = -1.0 if votes < 0 else 1.0
    aligned = zm * signs[..., None]
    consensus = aligned.sum(0)  # (F, P)
    per_frame = np.where((aligned * consensus).sum(-1) < 0, -1.0, 1.0)  # (N, F)
    signs = signs * per_frame
    aligned = np.where(finite[..., None] & np.isfinite(z), z * signs[..., None], np.nan)
    members = finite.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        # an all-NaN frame (no run reconstructed it) is expected: it stays NaN and ``members`` says why
        warnings.simplefilter("ignore", RuntimeWarning)
        depth = np.nanmean(aligned, 0) if rule == "mean" else np.nanmedian(aligned, 0)
        spread = np.sqrt(np.nanmean(np.where(m, (aligned - depth) ** 2, np.nan), axis=(0, 2)))
        size = np.sqrt(np.nanmean(np.where(m, depth ** 2, np.nan), axis=1))
        # a frame every run puts at zero depth (flat, or a degenerate fit) agrees exactly: 0, not 0/0;
        # spread about a zero combination is unbounded relative to it: inf, not a silent NaN
        relative = np.where((size == 0) & (spread == 0), 0.0, spread / size)
        disagreement = np.where(members >= 2, relative, np.nan)
    return Combined(depth=depth, signs=signs, members=members, disagreement=disagreement)


def _unobserved_xy_averaged(shapes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """x, y (F, P, 2) of the first of ``shapes`` (N, F, P, 3), with each unobserved point's x, y
    (every run's own prediction there, unlike the observed ones) averaged over the runs."""
    xy = shapes[0, ..., :2].copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a point no run predicted stays NaN
        xy[~mask] = np.nanmean(shapes[:, ~mask, :2], 0)
    return xy


def combined_evaluation(results: list, rule: str = DEFAULT_RULE) -> dict:
    """The combination of evaluation.reconstruct_sequence results of the same sequence (each a
    dict with ``pred`` (F, P, 3), normalised): the first result with its depth replaced by the
    combined one, plus ``ensemble`` (the Combined). evaluation.score scores it like any run."""
    import torch

    if not results:
        raise EnsembleError("combine: give at least one reconstruction")
    first = results[0]
    for other in results[1:]:
        if other["pred"].shape != first["pred"].shape or not torch.equal(other["W"], first["W"]):
            raise EnsembleError("reconstructions of different tracks cannot be combined (their normalised 2-D "
                                "observations differ)")
    shapes, mask = np.stack([r["pred"].double().numpy() for r in results]), first["mask"].bool().numpy()
    combined = combine(shapes[..., 2], mask, rule)
    pred = first["pred"].clone()
    pred[..., 2] = torch.from_numpy(combined.depth).to(pred.dtype)
    pred[..., :2] = torch.from_numpy(_unobserved_xy_averaged(shapes, mask)).to(pred.dtype)
    return {**first, "pred": pred, "ensemble": combined}


def combined_export(reconstructions: list, rule: str = DEFAULT_RULE) -> dict:
    """The combination of exported reconstructions (reconstruct.py's .npz contents, input units)
    of the same tracks: ``S`` with each point's depth combined, ``W``, ``mask``, ``scale`` and
    ``centroid`` as they were, and ``member_signs`` (N, F), ``members`` (F,), ``disagreement``
    (F,), ``ensemble_rule``."""
    if not reconstructions:
        raise EnsembleError("combine: give at least one reconstruction")
    first = reconstructions[0]
    for i, other in enumerate(reconstructions[1:], 1):
        same = (other["S"].shape == first["S"].shape and np.array_equal(other["mask"], first["mask"])
                and np.array_equal(other["W"], first["W"], equal_nan=True))
        if not same:
            raise EnsembleError(f"reconstruction {i + 1} is not of the same tracks as the first (its W or mask differ): "
                                "only reconstructions of one sequence can be combined")
    shapes = np.stack([r["S"] for r in reconstructions])
    combined = combine(shapes[..., 2], first["mask"], rule)
    S = first["S"].copy()
    S[..., 2] = combined.depth
    S[..., :2] = _unobserved_xy_averaged(shapes, first["mask"].astype(bool))
    return {"S": S, "W": first["W"], "mask": first["mask"], "scale": first["scale"], "centroid": first["centroid"],
            "member_signs": combined.signs, "members": combined.members, "disagreement": combined.disagreement,
            "ensemble_rule": np.array(rule)}
