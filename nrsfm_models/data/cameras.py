"""Synthetic orthographic cameras for 3-D-only mocap (BVH), as the NRSfM literature does.

``mode="random"``: an independent uniformly random rotation per frame (the hardest case: no
temporal camera smoothness). ``mode="trajectory"``: a camera circling the subject about the
vertical (Y) axis at ``degrees_per_frame``, with a fixed elevation, starting at a random
azimuth. Both are seeded, so the same seed gives the same cameras.
"""
from __future__ import annotations

import numpy as np


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def orthographic_cameras(n_frames: int, *, mode: str = "trajectory", seed: int = 0, degrees_per_frame: float = 1.0,
                         elevation_degrees: float = 15.0) -> np.ndarray:
    """Rotations (F, 3, 3) taking world points to camera coordinates; the orthographic camera
    is their first two rows, and S_cam = R S the ground truth in the camera frame."""
    rng = np.random.default_rng(seed)
    if mode == "random":
        return _random_rotations(n_frames, rng)
    if mode != "trajectory":
        raise ValueError(f"orthographic_cameras: mode must be 'random' or 'trajectory'; got {mode!r}")
    azimuth = np.deg2rad(rng.uniform(0, 360) + degrees_per_frame * np.arange(n_frames))
    elev = np.deg2rad(elevation_degrees)
    c, s = np.cos(azimuth), np.sin(azimuth)
    yaw = np.stack([np.stack([c, np.zeros_like(c), s], -1), np.stack([np.zeros_like(c), np.ones_like(c), np.zeros_like(c)], -1),
                    np.stack([-s, np.zeros_like(c), c], -1)], -2)
    pitch = np.array([[1, 0, 0], [0, np.cos(elev), -np.sin(elev)], [0, np.sin(elev), np.cos(elev)]])
    return pitch[None] @ yaw
