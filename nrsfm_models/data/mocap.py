"""3-D-only motion capture (BVH) made into an NRSfM sequence with synthetic orthographic cameras."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .bvh import bone_edges, load_bvh
from .cameras import orthographic_cameras
from .sequence import Sequence


def mocap_sequence(path, *, camera_mode: str = "trajectory", seed: int = 0, every: int = 1, **camera_kwargs) -> Sequence:
    """Joint positions from the BVH (every ``every``-th frame, centred per frame), viewed by
    seeded synthetic cameras: S_cam = R S, W = S_cam[..., :2] (documented in cameras.py)."""
    positions, names, skeleton = load_bvh(path)
    positions = positions[::every]
    positions = positions - positions.mean(axis=1, keepdims=True)
    R = orthographic_cameras(len(positions), mode=camera_mode, seed=seed, **camera_kwargs)
    S_cam = np.einsum("fij,fpj->fpi", R, positions)
    return Sequence(Path(path).stem, S_cam[..., :2].copy(), np.ones(positions.shape[:2], bool), S_cam, R[:, :2],
                    {"joint_names": names, "S_world": positions, "edges": bone_edges(skeleton, names)})
