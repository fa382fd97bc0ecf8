"""Reading any supported sequence file by its suffix, including a user's own 2-D tracks.

Formats (missing points: a mask entry of 0/false, or NaN in x or y; see data/sequence.py):

- ``.npz``: ``W`` (F, P, 2), optional ``mask`` (F, P) and ground truth ``S`` (F, P, 3)
- ``.csv``: a header with ``frame,point,x,y`` (an optional ``visible`` column, 0/1); one row
  per observed point, frames and points numbered from 0; absent rows and empty or NaN x/y are
  missing points
- ``.json``: the C3DPO keypoint format (data/c3dpo_json.py), one sequence
- ``.mat``: Akhter et al.'s MoCap files (data/akhter.py)
- ``.bvh``: CMU mocap with seeded synthetic cameras (data/mocap.py), every 4th frame
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..resources import sequence_path
from .akhter import load_akhter_mat
from .c3dpo_json import load_c3dpo_json
from .mocap import mocap_sequence
from .npz import load_npz
from .sequence import DataError, Sequence, guard_loader

FORMATS = (".npz", ".csv", ".json", ".mat", ".bvh")
CSV_COLUMNS = ("frame", "point", "x", "y")


@guard_loader
def load_tracks_csv(path) -> Sequence:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        columns = [c.strip() for c in reader.fieldnames or []]
        if not set(CSV_COLUMNS) <= set(columns):
            raise DataError(f"{path}: the header must name the columns {', '.join(CSV_COLUMNS)} (got {columns})")
        reader.fieldnames = columns
        rows = list(reader)
    if not rows:
        raise DataError(f"{path}: no rows after the header")
    try:
        frame = np.array([int(r["frame"]) for r in rows])
        point = np.array([int(r["point"]) for r in rows])
        xy = np.array([[float(r["x"] or "nan"), float(r["y"] or "nan")] for r in rows])
        visible = np.array([float(r.get("visible") or 1) for r in rows])
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: frame and point must be integers and x, y numbers ({exc})") from None
    if frame.min() < 0 or point.min() < 0:
        raise DataError(f"{path}: frame and point numbers must be >= 0")
    F, P = frame.max() + 1, point.max() + 1
    if F * P > 10**8:
        raise DataError(f"{path}: {F} frames x {P} points is implausibly large")
    W = np.full((F, P, 2), np.nan)
    W[frame, point] = xy
    mask = np.zeros((F, P), bool)
    mask[frame, point] = visible > 0
    return Sequence(path.stem, W, mask)


def save_tracks_csv(path, W: np.ndarray, mask: np.ndarray) -> None:
    """The inverse of load_tracks_csv: one row per observed point."""
    lines = ["frame,point,x,y"]
    for f, p in zip(*np.nonzero(mask)):
        lines.append(f"{f},{p},{float(W[f, p, 0])!r},{float(W[f, p, 1])!r}")
    Path(path).write_text("\n".join(lines) + "\n")


def load_sequence(reference) -> Sequence:
    """One sequence from a file or a bundled name (resources.py), by the file's suffix."""
    p = sequence_path(reference)
    suffix = p.suffix.lower()
    if suffix == ".bvh":
        return mocap_sequence(p, every=4)
    if suffix == ".mat":
        return load_akhter_mat(p)
    if suffix == ".npz":
        return load_npz(p)
    if suffix == ".csv":
        return load_tracks_csv(p)
    if suffix == ".json":
        sequences = load_c3dpo_json(p)
        if len(sequences) > 1:
            raise DataError(f"{p}: holds {len(sequences)} sequences ({', '.join(s.name for s in sequences[:5])}...); "
                            "give one sequence per file")
        return sequences[0]
    raise DataError(f"{reference}: unknown sequence format {p.suffix!r} (expected {', '.join(FORMATS)})")
