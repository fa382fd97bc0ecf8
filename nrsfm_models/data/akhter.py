"""Akhter et al. (NIPS 2008 / TPAMI 2011) MoCap `.mat` files: W (2F x P), S (3F x P), Rs (2F x 3)
with interleaved rows (rows 2f-1, 2f: x, y of frame f; rows 3f-2..3f: X, Y, Z)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .sequence import DataError, Sequence, guard_loader


def _interleaved(rows: np.ndarray, dims: int, name: str, path: Path) -> np.ndarray:
    if rows.ndim != 2 or rows.shape[0] % dims:
        raise DataError(f"{path}: {name} must have {dims}F rows; got shape {rows.shape}")
    F, P = rows.shape[0] // dims, rows.shape[1]
    return rows.reshape(F, dims, P).transpose(0, 2, 1).astype(np.float64)


@guard_loader
def akhter_edges(mat: dict, n_points: int):
    """The file's bones: ``list`` (E, 2), 1-based point numbers (MATLAB), as 0-based pairs."""
    pairs = mat.get("list")
    if pairs is None or pairs.ndim != 2 or pairs.shape[1] != 2 or not pairs.size:
        return None
    pairs = pairs.astype(np.int64) - 1
    if pairs.min() < 0 or pairs.max() >= n_points:
        return None  # not bone pairs of these points: drawing falls back to a spanning tree
    return [tuple(map(int, e)) for e in pairs]


@guard_loader
def load_akhter_mat(path) -> Sequence:
    """Loads W, S (world frame), the cameras Rs, and returns S in the camera frame of W:
    S_cam = [r1; r2; r1 x r2] S, so S_cam[..., :2] = W. (dance has no Rs: its W is rows Y, Z of S.)"""
    from scipy.io import loadmat

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        mat = loadmat(path)
    except Exception as exc:  # scipy raises several types for corrupt files
        raise DataError(f"{path}: not a readable MATLAB file ({exc})") from exc
    for key in ("W", "S"):
        if key not in mat:
            raise DataError(f"{path}: variable {key!r} missing (found {sorted(k for k in mat if not k.startswith('__'))})")
    W = _interleaved(mat["W"], 2, "W", path)
    S_world = _interleaved(mat["S"], 3, "S", path)
    if W.shape[:2] != S_world.shape[:2]:
        raise DataError(f"{path}: W has {W.shape[:2]} (frames, points) but S has {S_world.shape[:2]}")
    F = W.shape[0]
    if "Rs" in mat:
        if mat["Rs"].size != F * 6:
            raise DataError(f"{path}: Rs must have 2F x 3 = {2 * F} x 3 entries; got shape {mat['Rs'].shape}")
        R = mat["Rs"].astype(np.float64).reshape(F, 2, 3)
    else:  # dance: a fixed camera looking along X
        R = np.broadcast_to(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), (F, 2, 3)).copy()
    R3 = np.concatenate([R, np.cross(R[:, 0], R[:, 1])[:, None]], axis=1)
    S_cam = np.einsum("fij,fpj->fpi", R3, S_world)
    extras = {"S_world": S_world}
    edges = akhter_edges(mat, W.shape[1])
    if edges is not None:
        extras["edges"] = edges
    if "Shat" in mat:
        extras["S_akhter_recon"] = _interleaved(mat["Shat"], 3, "Shat", path)
    return Sequence(path.stem, W, np.ones(W.shape[:2], bool), S_cam, R, extras)
