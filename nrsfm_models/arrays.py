"""NumPy to torch without sharing read-only memory, and one digest of arrays' contents.

A :class:`~nrsfm_models.data.Sequence` keeps its arrays read-only, so that nothing changes them
after its checks. ``torch.as_tensor`` would share such an array's memory and warn that the
tensor must never be written; a copy of a read-only array costs little and keeps the warning
away from every caller.
"""
from __future__ import annotations

import hashlib

import numpy as np
import torch


def as_tensor(x, dtype=None) -> torch.Tensor:
    """``torch.as_tensor(x, dtype)``, copying a read-only NumPy array first."""
    if isinstance(x, np.ndarray) and not x.flags.writeable:
        return torch.tensor(x, dtype=dtype)
    return torch.as_tensor(x, dtype=dtype)


def fingerprint(*arrays: np.ndarray) -> str:
    """A SHA-256 hex digest of the arrays' shapes and contents, in order: the same arrays of the
    same dtype always give the same digest. Runs record it for the tracks they trained on
    (Sequence.tracks_fingerprint), so its scheme must not change, or every saved run reads as
    trained on other tracks."""
    digest = hashlib.sha256()
    for array in arrays:
        digest.update(str(array.shape).encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()
