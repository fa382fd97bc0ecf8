"""CMU-style BVH motion capture: hierarchy parsing and forward kinematics to joint positions.

Convention (as the bundled conversion, nrsfm_models/bundled/README.md): a joint's local rotation is the
product of its rotation channels in file order (e.g. Z, Y, X: R = Rz Ry Rx, angles in degrees);
global R_child = R_parent R_local; position = position_parent + R_parent (offset) for joints,
and the root adds its translation channels.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence as Seq

import numpy as np

from .sequence import DataError, guard_loader


CHANNELS = tuple(f"{a}{kind}" for kind in ("position", "rotation") for a in "XYZ")


@dataclass
class BvhSkeleton:
    names: list  # joints (end sites included, named "<parent>_end")
    parents: np.ndarray  # (J,) index of the parent, -1 for the root
    offsets: np.ndarray  # (J, 3)
    channels: list  # per joint: list of channel names (empty for end sites)
    is_end_site: np.ndarray  # (J,) bool
    frame_time: float


def _axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    a = np.deg2rad(degrees)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "Y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    elif axis == "Z":
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    else:  # unreachable from a parsed file: _parse rejects other channel names
        raise ValueError(f"rotation axis must be X, Y or Z; got {axis!r}")
    return np.stack([np.stack(r, -1) for r in rows], -2)


def _parse(text: str, path: Path):
    tokens = text.split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise DataError(f"{path}: not a BVH file (no HIERARCHY header)")
    names, parents, offsets, channels, end = [], [], [], [], []
    stack, i = [], 1
    while i < len(tokens) and tokens[i] != "MOTION":
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            end.append(False)
            i += 2
        elif t == "End":
            names.append(names[stack[-1]] + "_end")
            parents.append(stack[-1])
            end.append(True)
            channels.append([])
            i += 2
        elif t == "{":
            stack.append(len(names) - 1)
            i += 1
        elif t == "}":
            stack.pop()
            i += 1
        elif t == "OFFSET":
            offsets.append([float(v) for v in tokens[i + 1 : i + 4]])
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1])
            names_ = tokens[i + 2 : i + 2 + n]
            bad = [c for c in names_ if c not in CHANNELS]
            if bad or len(names_) != n:
                raise DataError(f"{path}: bad CHANNELS {names_} (each one of {', '.join(CHANNELS)})")
            channels.append(names_)
            i += 2 + n
        else:
            raise DataError(f"{path}: unexpected token {t!r} in the hierarchy")
    if i >= len(tokens):
        raise DataError(f"{path}: no MOTION section")
    if len(tokens) < i + 6 or tokens[i + 1] != "Frames:" or tokens[i + 3:i + 5] != ["Frame", "Time:"]:
        raise DataError(f"{path}: the MOTION section must start 'Frames: N' 'Frame Time: T'")
    if len(offsets) != len(names) or len(channels) != len(names) or stack:
        raise DataError(f"{path}: malformed hierarchy (unbalanced braces, or a joint without OFFSET/CHANNELS)")
    n_frames = int(tokens[i + 2])
    frame_time = float(tokens[i + 5])
    values = np.array(tokens[i + 6 :], dtype=np.float64)
    n_channels = sum(len(c) for c in channels)
    if values.size != n_frames * n_channels:
        raise DataError(f"{path}: {values.size} motion values, expected {n_frames} frames x {n_channels} channels")
    skeleton = BvhSkeleton(names, np.array(parents), np.array(offsets), channels, np.array(end), frame_time)
    return skeleton, values.reshape(n_frames, n_channels)


def forward_kinematics(skeleton: BvhSkeleton, motion: np.ndarray) -> np.ndarray:
    """Positions (F, J, 3) of every joint and end site."""
    F, J = motion.shape[0], len(skeleton.names)
    pos = np.zeros((F, J, 3))
    rot = np.zeros((F, J, 3, 3))
    col = 0
    for j in range(J):
        local = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
        translation = np.zeros((F, 3))
        for name in skeleton.channels[j]:
            values = motion[:, col]
            col += 1
            if name.endswith("rotation"):
                local = local @ _axis_rotation(name[0].upper(), values)
            else:
                translation[:, "XYZ".index(name[0].upper())] = values
        p = skeleton.parents[j]
        if p < 0:
            pos[:, j] = skeleton.offsets[j] + translation
            rot[:, j] = local
        else:
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", rot[:, p], skeleton.offsets[j] + translation)
            rot[:, j] = rot[:, p] @ local
    return pos


@guard_loader
def load_bvh(path, joints: Optional[Seq[str]] = None, *, end_sites: bool = False):
    """(positions (F, J', 3), joint names, skeleton). ``joints`` picks a subset by name (in the
    given order); by default all joints, without end sites unless ``end_sites``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    skeleton, motion = _parse(path.read_text(), path)
    positions = forward_kinematics(skeleton, motion)
    if joints is None:
        keep = [j for j in range(len(skeleton.names)) if end_sites or not skeleton.is_end_site[j]]
    else:
        index = {n: j for j, n in enumerate(skeleton.names)}
        unknown = [n for n in joints if n not in index]
        if unknown:
            raise DataError(f"{path}: unknown joints {unknown}; available: {skeleton.names}")
        keep = [index[n] for n in joints]
    return positions[:, keep], [skeleton.names[j] for j in keep], skeleton


def bone_edges(skeleton: BvhSkeleton, names: Seq[str]) -> list:
    """Bones among a subset of joints, as index pairs into ``names``: each joint is linked to its
    nearest ancestor that is also in the subset."""
    position = {n: i for i, n in enumerate(names)}
    index = {n: j for j, n in enumerate(skeleton.names)}
    edges = []
    for child in names:
        j = skeleton.parents[index[child]]
        while j >= 0 and skeleton.names[j] not in position:
            j = skeleton.parents[j]
        if j >= 0:
            edges.append((position[skeleton.names[j]], position[child]))
    return edges
