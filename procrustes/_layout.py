"""Python mirror of csrc/core/layout.h: the saved state ("factors") each forward op hands to
its backward, as named rows of a (..., rows, width) tensor (width 3, but 2 for gpa_step's
2-D factors).

The fake kernels take their shapes from here and the reference kernels pack and unpack with
it; tests/test_layout.py checks these rows against the C++ header and against real kernel
output, so the two definitions cannot drift.
"""
from __future__ import annotations

from typing import Dict, NamedTuple, Tuple, Union

import torch

# The factors are float64 whatever the op's dtype (csrc/ops/buffers.h says why).
FACTOR_DTYPE = torch.float64

Field = Union[slice, int, Tuple[int, int]]  # rows, one row (a vector), or one (row, column) scalar


class Layout(NamedTuple):
    name: str  # the C++ struct
    rows: int
    fields: Dict[str, Field]
    width: int = 3  # columns per row

    def get(self, factors: torch.Tensor, field: str) -> torch.Tensor:
        where = self.fields[field]
        if isinstance(where, tuple):
            return factors[..., where[0], where[1]]
        return factors[..., where, :]

    def pack(self, **values: torch.Tensor) -> torch.Tensor:
        """Factors from every field (missing scalar columns are zero)."""
        missing = set(self.fields) - set(values)
        if missing:
            raise ValueError(f"{self.name}: missing fields {sorted(missing)}")
        return torch.stack([self._row(row, values) for row in range(self.rows)], dim=-2)

    def _row(self, row, values):
        scalars = [None] * self.width
        for field, where in self.fields.items():
            value = values[field]
            if isinstance(where, slice) and where.start <= row < where.stop:
                return value[..., row - where.start, :]
            if isinstance(where, int) and where == row:
                return value
            if isinstance(where, tuple) and where[0] == row:
                scalars[where[1]] = value
        ref = next(v for v in scalars if v is not None)
        return torch.stack([torch.zeros_like(ref) if v is None else v for v in scalars], dim=-1)


POLAR = Layout("PolarFactors", 4, {"V": slice(0, 3), "sigma_p": 3})
KABSCH = Layout(
    "KabschFactors",
    7,
    {"V": slice(0, 3), "sigma_p": 3, "x_mean": 4, "y_mean": 5, "weight_sum": (6, 0), "x_var": (6, 1),
     "masked": (6, 2)},
)
# "masked": 1 where the item (point set, frame) holds a zero weight, else 0; the C++ backward
# then runs its masked point loop (csrc/core/points.h).
STEP = Layout("StepFactors", 6, {"V": slice(0, 3), "sigma_p": 3, "centroid": 4, "weight_sum": (5, 0),
                                 "masked": (5, 1)})

# gpa_step for D = 2, (4, 2) per frame: the covariance C (rows 0-1; the backward recomputes the
# closed-form rotation and its damped derivative from it, csrc/core/kabsch2d.h), the centroid,
# and (W, masked).
STEP2D = Layout("Step2dFactors", 4, {"C": slice(0, 2), "centroid": 2, "weight_sum": (3, 0), "masked": (3, 1)},
                width=2)

LAYOUTS = (POLAR, KABSCH, STEP, STEP2D)


def step_layout(D: int) -> Layout:
    """gpa_step's factors for points of dimension D (2 or 3)."""
    return STEP2D if D == 2 else STEP


def polar_part(factors: torch.Tensor) -> torch.Tensor:
    """The PolarFactors rows that KABSCH and STEP begin with (V; sigma')."""
    return factors[..., : POLAR.rows, :]
