"""Deterministic visibility masks that hide points of a complete sequence, for measuring what
missing points cost (protocol.missing_point_rules) and for tests.

Two patterns, because real occlusion comes in both: points that drop out independently here
and there (a tracker losing a marker for a frame), and groups of points that stay hidden for
long stretches (a limb behind the body), which leave few or no points seen in every frame.
"""
from __future__ import annotations

import numpy as np

from .sequence import Sequence

OCCLUSIONS = ("random10", "block")


def occlusion_mask(n_frames: int, n_points: int, pattern: str, seed: int = 0) -> np.ndarray:
    """(F, P) bool, True where a point stays visible. ``"random10"``: each point of each frame
    hidden with probability 0.1 (seeded); ``"block"``: the first quarter of the points hidden
    over the middle half of the frames, the second quarter over the first half (nothing with
    fewer than four points)."""
    if pattern == "random10":
        return np.random.default_rng(seed).random((n_frames, n_points)) >= 0.1
    if pattern == "block":
        visible = np.ones((n_frames, n_points), dtype=bool)
        quarter = n_points // 4
        visible[n_frames // 4: 3 * n_frames // 4, :quarter] = False
        visible[: n_frames // 2, quarter: 2 * quarter] = False
        return visible
    raise ValueError(f"occlusion_mask: pattern must be one of {', '.join(OCCLUSIONS)}; got {pattern!r}")


def occluded(sequence: Sequence, pattern: str, seed: int = 0) -> Sequence:
    """``sequence`` with the points ``pattern`` hides marked unobserved (their x, y set to 0);
    points it already missed stay missing. The ground truth is kept whole."""
    visible = occlusion_mask(*sequence.mask.shape, pattern, seed) & sequence.mask
    W = np.where(visible[..., None], sequence.W, 0.0)
    return Sequence(f"{sequence.name}[{pattern}]", W, visible, sequence.S, sequence.cameras, dict(sequence.extras))
