"""NumPy to torch without sharing read-only memory.

A :class:`~nrsfm_models.data.Sequence` keeps its arrays read-only, so that nothing changes them
after its checks. ``torch.as_tensor`` would share such an array's memory and warn that the
tensor must never be written; a copy of a read-only array costs little and keeps the warning
away from every caller.
"""
from __future__ import annotations

import numpy as np
import torch


def as_tensor(x, dtype=None) -> torch.Tensor:
    """``torch.as_tensor(x, dtype)``, copying a read-only NumPy array first."""
    if isinstance(x, np.ndarray) and not x.flags.writeable:
        return torch.tensor(x, dtype=dtype)
    return torch.as_tensor(x, dtype=dtype)
