"""A plain `.npz` sequence: W (F, P, 2), optional S (F, P, 3) and mask (F, P)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import atomic
from .sequence import DataError, Sequence, guard_loader


@guard_loader
def load_npz(path, *, camera_frame: bool = True) -> Sequence:
    """Loads W, S and mask (NaN in W: a missing point, as a 0 in the mask), and ``edges``
    (E, 2) 0-based bone pairs for drawing, where present. With ``camera_frame`` and an ``S_cam`` entry (the bundled Akhter
    copies), S is taken in the camera frame of W and the world-frame S is kept in
    ``extras["S_world"]``, beside Akhter et al.'s ``S_akhter_recon`` where the file has it."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise DataError(f"{path}: not a readable .npz file ({exc})") from exc
    if "W" not in data:
        raise DataError(f"{path}: entry 'W' missing (found {sorted(data.files)})")
    W = data["W"].astype(np.float64)
    mask = data["mask"] if "mask" in data else np.ones(W.shape[:2], bool)
    S = None
    if camera_frame and "S_cam" in data:
        S = data["S_cam"].astype(np.float64)
    elif "S" in data:
        S = data["S"].astype(np.float64)
    cameras = data["R"].astype(np.float64) if "R" in data and data["R"].shape == (W.shape[0], 2, 3) else None
    extras = {}
    if "S_cam" in data and "S" in data:
        extras["S_world"] = data["S"].astype(np.float64)
    if "edges" in data:
        extras["edges"] = [tuple(map(int, e)) for e in np.asarray(data["edges"]).reshape(-1, 2)]
    if "S_akhter_recon" in data:  # Akhter et al.'s own reconstruction, world frame
        extras["S_akhter_recon"] = data["S_akhter_recon"].astype(np.float64)
    return Sequence(path.stem, W, mask, S, cameras, extras)


def save_npz(sequence: Sequence, path) -> None:
    """Writes W, mask and, where known, S to ``path`` (compressed, atomically: a reader never
    sees half a file). No ``S`` entry without ground truth: np.savez would pickle None, which
    load_npz (allow_pickle=False) cannot read back."""
    arrays = {"W": sequence.W, "mask": sequence.mask} | ({} if sequence.S is None else {"S": sequence.S})
    atomic.save_npz(path, **arrays)


def save_npz_if_changed(sequence: Sequence, path) -> None:
    """Writes ``sequence`` (W, mask, and S where known) to ``path``, atomically, unless the file
    already holds exactly that. Generated data is always regenerated (it takes a tenth of a
    second), so a file left by an older loader or camera never stands in for today's; leaving an
    identical file alone keeps the runs trained on it reusable (experiments.finished_run checks
    their tracks)."""
    path = Path(path)
    if path.is_file():
        try:
            old = load_npz(path)
        except DataError:
            old = None  # a torn or foreign file: replaced below
        if old is not None and old.tracks_fingerprint() == sequence.tracks_fingerprint() and _same_truth(old.S, sequence.S):
            return
    save_npz(sequence, path)


def _same_truth(a, b) -> bool:
    return a is None and b is None if a is None or b is None else np.array_equal(a, b)
