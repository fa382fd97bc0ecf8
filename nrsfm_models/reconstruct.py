"""``nrsfm reconstruct``: a user's 2-D tracks in, their 3-D reconstruction out, in the input's
own units.

The model works in normalised windows (each frame centred on its visible 2-D centroid, each
window divided by the RMS of its visible points: data/windows.py). The export undoes both:
S = x * scale + (cx, cy, 0), so S[..., :2] is the input W at every observed point, and S is in
the camera frame of the input (orthographic: image x, y and depth z, depth centred on the
frame's centroid; its sign is NRSfM's unavoidable ambiguity).

The output ``.npz`` holds (F frames, P points):

- ``S`` (F, P, 3) the reconstruction, camera frame, input units (NaN in frames with no observed point)
- ``W`` (F, P, 2) the input tracks, NaN where missing; ``mask`` (F, P) observed points
- ``rotations`` (F, 3, 3) the model's per-frame camera rotations R: its own reconstruction
  (centred) is S_canonical R^T, whose depth S then has scaled by ``depth_factors``
- ``reprojection_error`` (F,) mean distance, input units, between each observed point and the
  model's own reprojection of it
- ``scale`` (F,), ``centroid`` (F, 2) the normalisation that was undone
- ``frame_signs`` (F,) the depth sign each frame was given after the window chain, and
  ``frame_sign_rule`` the rule that gave them (``factorisation``: from BMM on the same tracks,
  with points missing by default with the missing ones at the model's reprojection,
  reference_signs.MISSING; ``mean_shape``: from the sequence's GPA mean, where
  BMM cannot run; ``none``); ``frame_sign_correlation`` (F,) where BMM gave them, each frame's
  depth correlation with BMM's before its sign was set (near 0: BMM barely tells the two signs
  apart there, and the frame took the sign that agrees with the previous frame's,
  reference_signs.UNSURE; NaN otherwise); ``frame_signs_summary``
  the one line ``nrsfm reconstruct`` prints about them
- ``depth_factors`` (F,) the factor each frame's centred depth was scaled by to BMM's depth
  magnitude, and ``depth_spread_rule`` the rule applied (``sequence``, ``frame`` or ``none``:
  depth_spread.py); ``bmm_depth_ratio`` BMM's depth magnitude over the model's for the whole
  sequence, whatever the rule (NaN where BMM gave no reference): far from 1 on a sequence seen
  over a wide camera arc, the model's depth magnitude is suspect
- ``source``, ``model`` the input file and the run folder that made it
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import atomic
from .data import Sequence
from .errors import ConfigError

KEYS = ("S", "W", "mask", "rotations", "reprojection_error", "scale", "centroid", "frame_signs", "frame_sign_rule",
        "frame_sign_correlation", "frame_signs_summary", "depth_factors", "depth_spread_rule",
        "bmm_depth_ratio")


def reconstruct_tracks(model, sequence: Sequence, window: int, device="cpu", dilation: int = 1,
                       frame_signs: str = None, depth_spread: str = None) -> dict:
    """The reconstruction of every frame of ``sequence`` in its own units (module docstring);
    ``frame_signs`` the per-frame sign rule and ``depth_spread`` the rule for each frame's depth
    magnitude (evaluation.reconstruct_sequence; default its), described in one line by
    ``frame_signs_summary``."""
    from .evaluation import (DEFAULT_DEPTH_SPREAD, DEFAULT_FRAME_SIGNS, frame_signs_summary, reconstruct_sequence,
                             reprojection)

    frame_signs = frame_signs or DEFAULT_FRAME_SIGNS
    r = reconstruct_sequence(model, sequence, window, device, dilation=dilation, frame_signs=frame_signs,
                             depth_spread=depth_spread or DEFAULT_DEPTH_SPREAD)
    mask = sequence.mask
    counts = mask.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        centroid = (sequence.W * mask[..., None]).sum(1) / counts[:, None]  # NaN where nothing is seen
    scale = r["scale"].double().numpy()
    offset = np.concatenate([centroid, np.zeros((len(centroid), 1))], 1)
    S = r["pred"].double().numpy() * scale[:, None, None] + offset[:, None]
    S[mask] = np.concatenate([sequence.W[mask], S[mask][:, 2:]], 1)  # exact input xy, no float32 round trip
    W = np.where(mask[..., None], sequence.W, np.nan)
    rotations = r["rotation"].double().numpy() if "rotation" in r else np.full((len(S), 3, 3), np.nan)
    reference = r["frame_sign_reference"]
    correlation = np.full(len(S), np.nan) if reference is None else reference.correlation.double().numpy()
    return {"S": S, "W": W, "mask": mask, "rotations": rotations,
            "reprojection_error": reprojection(r).numpy() * scale, "scale": scale, "centroid": centroid,
            "frame_signs": r["frame_signs"].numpy(), "frame_sign_rule": np.array(r["frame_sign_rule"]),
            "frame_sign_correlation": correlation, "frame_signs_summary": np.array(frame_signs_summary(r, frame_signs)),
            "depth_factors": r["depth_factors"].numpy(), "depth_spread_rule": np.array(r["depth_spread_rule"]),
            "bmm_depth_ratio": np.array(r["bmm_depth_ratio"])}


def save_reconstruction(path, result: dict, source: str, model: str) -> None:
    path = Path(path)
    if path.suffix != ".npz":
        raise ConfigError(f"--out must name an .npz file (got {path})")
    atomic.save_npz(path, **{k: result[k] for k in KEYS}, source=np.array(str(source)), model=np.array(str(model)))


def load_reconstruction(path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def auto_window(cfg, n_frames: int):
    """A config whose windows fit a short sequence: window at most the frame count."""
    from dataclasses import replace

    if n_frames >= cfg.window:
        return cfg
    return replace(cfg, window=n_frames, stride=max(1, min(cfg.stride, n_frames // 4)))


def missing_points_warning(cfg, sequence: Sequence):
    """A warning (str) where ``sequence`` has missing points but the run of ``cfg`` never saw
    one: every sequence it was trained on was complete, and it was trained without
    ``hide_points``. Its input then lies outside what it learned, and its frames go wrong
    silently (docs/results.md, "Where points are missing", measures it). None otherwise, and
    where a training sequence cannot be read back (moved or deleted since): then nothing is
    known about it."""
    from .errors import UserError
    from .training import load_sequence

    hidden = float((~sequence.mask).mean())
    if hidden == 0.0 or cfg.hide_points > 0:
        return None
    for path in cfg.sequence_paths():
        try:
            if not load_sequence(path).mask.all():
                return None
        except (OSError, UserError):
            return None
    return (f"warning: {hidden:.1%} of this sequence's points are missing, but the model was trained on tracks with "
            "every point observed: its reconstruction of frames with missing points can be far off. Train on these "
            "tracks instead (nrsfm reconstruct without --model), or with --set hide_points=0.1.")


def scored(result: dict, sequence_with_truth: Sequence) -> dict:
    """Errors of an exported reconstruction against ground truth S (F, P, 3), both in the
    input's units, over the observed points: the mean per-point 3-D distance after centring each
    frame, with depth's sign chosen per sequence (NRSfM's ambiguity), and relative to the
    ground truth's mean per-point norm."""
    gt, S, mask = sequence_with_truth.S, result["S"], result["mask"]
    frames = mask.any(1)
    gt, S, m = gt[frames], S[frames], mask[frames][..., None].astype(float)
    centre = lambda x: x - (x * m).sum(1, keepdims=True) / m.sum(1, keepdims=True)
    gt_c, best = centre(gt), None
    for sign in (1, -1):
        err = np.linalg.norm((centre(S * np.array([1, 1, sign])) - gt_c), axis=-1)[m[..., 0] > 0].mean()
        best = err if best is None else min(best, err)
    size = np.linalg.norm(gt_c, axis=-1)[m[..., 0] > 0].mean()
    return {"mean_point_error": float(best), "relative_error": float(best / size)}
