"""The C3DPO keypoint JSON format, so that users who hold the Human3.6M files can train on them.

The file holds ``{"data": [entry, ...]}`` (or a bare list) with, per frame, ``kp_loc`` (2 x P),
``kp_vis`` (P), optionally ``kp_loc_3d`` (3 x P), and for Human3.6M ``h36m_info`` (subject,
action, camera, frame...). Entries with the same ``h36m_info`` apart from the frame form one
sequence, ordered by frame; without ``h36m_info`` the whole file is one sequence.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from .sequence import DataError, Sequence, guard_loader

FRAME_KEYS = ("frame", "frame_id", "frame_idx")


def _sequence_key(info) -> tuple:
    if not isinstance(info, dict):
        return ()
    return tuple(sorted((k, str(v)) for k, v in info.items() if k not in FRAME_KEYS))


def _frame_of(info, default: int) -> float:
    if isinstance(info, dict):
        for k in FRAME_KEYS:
            if k in info:
                return float(info[k])
    return float(default)


@guard_loader
def load_c3dpo_json(path, n_points: Optional[int] = None) -> list:
    """A list of :class:`Sequence`, one per (subject, action, camera...) group."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    entries = raw.get("data", raw) if isinstance(raw, dict) else raw
    if not isinstance(entries, list) or not entries:
        raise DataError(f"{path}: expected a non-empty list of entries (or {{'data': [...]}})")
    groups = {}
    for n, e in enumerate(entries):
        if not isinstance(e, dict) or "kp_loc" not in e or "kp_vis" not in e:
            raise DataError(f"{path}: entry {n} lacks 'kp_loc' or 'kp_vis'")
        kp = np.asarray(e["kp_loc"], dtype=np.float64)
        vis = np.asarray(e["kp_vis"], dtype=np.float64)
        P = n_points or kp.shape[-1]
        if kp.shape != (2, P) or vis.shape != (P,):
            raise DataError(f"{path}: entry {n}: expected kp_loc (2, {P}) and kp_vis ({P},); got {kp.shape} and {vis.shape}")
        kp3 = np.asarray(e["kp_loc_3d"], dtype=np.float64) if "kp_loc_3d" in e else None
        if kp3 is not None and kp3.shape != (3, P):
            raise DataError(f"{path}: entry {n}: expected kp_loc_3d (3, {P}); got {kp3.shape}")
        info = e.get("h36m_info")
        groups.setdefault(_sequence_key(info), []).append((_frame_of(info, n), kp.T, vis > 0, None if kp3 is None else kp3.T))
    sequences = []
    for key, frames in groups.items():
        frames.sort(key=lambda f: f[0])
        W = np.stack([f[1] for f in frames])
        mask = np.stack([f[2] for f in frames])
        S = np.stack([f[3] for f in frames]) if all(f[3] is not None for f in frames) else None
        name = "_".join(v for _, v in key) or path.stem
        sequences.append(Sequence(name, W, mask, S, extras={"h36m_info": dict(key)}))
    return sequences
