"""One observed sequence: 2-D tracks, optional 3-D ground truth and visibility, points as rows."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


class DataError(ValueError):
    """A data file that is missing, corrupt or not what the loader expects."""


@dataclass
class Sequence:
    """W (F, P, 2) observations, S (F, P, 3) ground truth in the camera frame of W when known
    (orthographic: W = S[..., :2] up to the camera), mask (F, P) visibility."""

    name: str
    W: np.ndarray
    mask: np.ndarray
    S: Optional[np.ndarray] = None
    cameras: Optional[np.ndarray] = None  # (F, 2, 3) orthographic camera rows, if known
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        F, P = self.W.shape[:2]
        if self.W.shape != (F, P, 2):
            raise DataError(f"{self.name}: W must have shape (F, P, 2); got {self.W.shape}")
        if self.mask.shape != (F, P):
            raise DataError(f"{self.name}: mask must have shape (F, P) = ({F}, {P}); got {self.mask.shape}")
        if self.S is not None and self.S.shape != (F, P, 3):
            raise DataError(f"{self.name}: S must have shape (F, P, 3) = ({F}, {P}, 3); got {self.S.shape}")
        self.mask = self.mask.astype(bool)

    @property
    def n_frames(self) -> int:
        return self.W.shape[0]

    @property
    def n_points(self) -> int:
        return self.W.shape[1]
