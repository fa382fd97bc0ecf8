"""One observed sequence: 2-D tracks, optional 3-D ground truth and visibility, points as rows."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


from ..arrays import fingerprint
from ..errors import UserError


class DataError(UserError, ValueError):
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
        """Checks the shapes, and makes missing points one convention for every loader: a point
        is observed where the mask says so and its x and y are finite; an unobserved point gets
        mask False, and a non-finite one W = 0, so NaN never reaches the model or the metrics."""
        self.W = np.asarray(self.W)
        if self.W.ndim != 3 or self.W.shape[-1] != 2 or not np.issubdtype(self.W.dtype, np.number):
            raise DataError(f"{self.name}: W must be a numeric (F, P, 2) array; got {self.W.dtype} {self.W.shape}")
        F, P = self.W.shape[:2]
        if F < 1 or P < 1:
            raise DataError(f"{self.name}: W has no frames or no points; got shape {self.W.shape}")
        self.mask = np.asarray(self.mask)
        if self.mask.shape != (F, P):
            raise DataError(f"{self.name}: mask must have shape (F, P) = ({F}, {P}); got {self.mask.shape}")
        if not (np.issubdtype(self.mask.dtype, np.number) or self.mask.dtype == bool):
            raise DataError(f"{self.name}: mask must be boolean or numeric; got {self.mask.dtype}")
        self.S = _checked_truth(self.name, "S", self.S, (F, P, 3))
        self.cameras = _checked_truth(self.name, "cameras", self.cameras, (F, 2, 3))
        # the world-frame truth and Akhter et al.'s reconstruction are scored like S (evaluation.
        # reference_scores, the CLI's world-frame line), so they need S's checks
        extras = dict(self.extras)
        for key in SHAPE_EXTRAS:
            if extras.get(key) is not None:
                extras[key] = _read_only(_checked_truth(self.name, f"extras['{key}']", extras[key], (F, P, 3)))
        self.extras = CheckedExtras(extras)
        W = self.W.astype(np.float64)
        self.mask = np.nan_to_num(self.mask.astype(np.float64), nan=0.0) > 0
        finite = np.isfinite(W).all(-1)
        self.mask &= finite
        self.W = np.where(finite[..., None], W, 0.0)
        if not self.mask.any():
            raise DataError(f"{self.name}: no observed point (every point is masked or NaN)")
        # The checks above hold only for the arrays they saw: a NaN written into W later would
        # reach the model and spoil its frame without a word. So the arrays are private,
        # read-only copies, and a changed sequence is a new one (dataclasses.replace checks it).
        self.W, self.mask = _read_only(self.W), _read_only(self.mask)
        self.S = None if self.S is None else _read_only(self.S)
        self.cameras = None if self.cameras is None else _read_only(self.cameras)
        object.__setattr__(self, "_checked", True)

    def __setstate__(self, state):
        # pickle and copy.deepcopy rebuild the arrays writeable (before protocol 5)
        self.__dict__.update(state)
        checked = [state.get(name) for name in CHECKED_ARRAYS]
        checked += [state.get("extras", {}).get(key) for key in SHAPE_EXTRAS]
        for array in checked:
            if isinstance(array, np.ndarray):
                _read_only(array)

    def __setattr__(self, name, value):
        if name in CHECKED_ARRAYS + ("extras",) and getattr(self, "_checked", False):
            raise AttributeError(f"{self.name}: Sequence.{name} was checked when the sequence was made; make a new "
                                 f"one instead, e.g. dataclasses.replace(sequence, {name}=...), which checks it again")
        super().__setattr__(name, value)

    @property
    def n_frames(self) -> int:
        return self.W.shape[0]

    @property
    def n_points(self) -> int:
        return self.W.shape[1]

    def tracks_fingerprint(self) -> str:
        """A digest of what training sees (W and mask, after the checks above): a run records
        the one it trained on, so that a changed file or loader is never mistaken for the same
        data (experiments.finished_run)."""
        return fingerprint(self.W.astype(np.float64), self.mask.astype(np.bool_))


CHECKED_ARRAYS = ("W", "mask", "S", "cameras")
SHAPE_EXTRAS = ("S_world", "S_akhter_recon")  # (F, P, 3) arrays that some loaders add to extras


class CheckedExtras(dict):
    """A sequence's extras: free-form metadata, except the checked arrays of SHAPE_EXTRAS, which
    cannot be replaced once the sequence has checked them (a NaN put there later would reach the
    world-frame scores unchecked)."""

    def _refuse(self, key):
        if key in SHAPE_EXTRAS:
            raise TypeError(f"extras['{key}'] was checked when the sequence was made; make a new sequence instead, "
                            f"e.g. dataclasses.replace(sequence, extras={{**sequence.extras, '{key}': ...}})")

    def __setitem__(self, key, value):
        self._refuse(key)
        super().__setitem__(key, value)

    def __delitem__(self, key):
        self._refuse(key)
        super().__delitem__(key)

    def update(self, *args, **kwargs):
        items = dict(*args, **kwargs)  # once: an iterator given twice would be empty the second time
        for key in items:
            self._refuse(key)
        super().update(items)

    def __ior__(self, other):
        # dict's own |= does not go through update
        self.update(other)
        return self

    def setdefault(self, key, default=None):
        self._refuse(key)
        return super().setdefault(key, default)

    def pop(self, key, *default):
        self._refuse(key)
        return super().pop(key, *default)

    def popitem(self):
        if any(key in SHAPE_EXTRAS for key in self):
            raise TypeError("popitem could remove a checked extras array; delete other keys by name")
        return super().popitem()

    def clear(self):
        for key in self:
            self._refuse(key)
        super().clear()

    def __reduce__(self):
        # unpickling fills a dict subclass through __setitem__, which would refuse the checked keys
        return (CheckedExtras, (dict(self),))


def _checked_truth(name: str, field_name: str, array, shape: tuple) -> Optional[np.ndarray]:
    """A private copy of the ground truth ``S`` or ``cameras``, or None. Unlike W, whose
    NaN points become unobserved, the truth has no mask: every metric scores every point of
    every frame, so one NaN would make a whole sequence's error NaN, with no word of why."""
    if array is None:
        return None
    array = np.array(array)
    if array.shape != shape:
        raise DataError(f"{name}: {field_name} must have shape {shape}; got {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise DataError(f"{name}: {field_name} must be a real numeric array; got {array.dtype}")
    bad = ~np.isfinite(array).reshape(shape[0], -1).all(-1)
    if bad.any():
        frames = np.flatnonzero(bad)
        shown = ", ".join(map(str, frames[:5])) + (", ..." if len(frames) > 5 else "")
        raise DataError(f"{name}: {field_name} (ground truth) is NaN or infinite in {len(frames)} of {shape[0]} "
                        f"frames (frames {shown}, counted from 0); the metrics need it complete. Leave {field_name} out to "
                        "train and reconstruct without scores")
    return array


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def guard_loader(load):
    """Every failure of a loader on a malformed file becomes a DataError naming the file: the
    parsers underneath (zip, pickle-free npz, scipy.io, json, csv, float()) raise a dozen types."""
    import functools

    @functools.wraps(load)
    def guarded(path, *args, **kwargs):
        try:
            return load(path, *args, **kwargs)
        except DataError:
            raise
        except (MemoryError, KeyboardInterrupt):
            raise
        except Exception as exc:
            text = (str(exc).strip().splitlines() or [""])[0][:200]
            raise DataError(f"{path}: malformed file ({type(exc).__name__}: {text})") from exc

    return guarded
