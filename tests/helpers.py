"""The tests' builders and measures live in the library, in ``procrustes.testing``; this module
re-exports them for the test files that import ``helpers``, beside the 2-D sequence builder the
2-D kernel tests share and the loader of scripts/ that the records' tests share."""
import dataclasses
import importlib.util
import math
from pathlib import Path

import pytest
import torch

from procrustes.testing import (  # noqa: F401
    MATRIX_FAMILIES,
    POINT_FAMILIES,
    check_gradients,
    devices,
    generator,
    gpa_sequences,
    kabsch_objective,
    orthonormality_error,
    point_pairs,
    random_rotations,
    rotation_angle,
    well_conditioned,
)


def rotations_2d(n, gen):
    """n uniform random 2-D rotations (n, 2, 2), float64, drawn from the torch.Generator gen."""
    theta = 2 * math.pi * torch.rand(n, dtype=torch.float64, generator=gen)
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def planar_sequences(seed, B, F, P, deformation=0.2):
    """B sequences (B, F, P, 2) of F frames: a random shape, deformed per frame, under its own
    rotation and translation (float64)."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(B, 1, P, 2, dtype=torch.float64, generator=g)
    S = base + deformation * torch.randn(B, F, P, 2, dtype=torch.float64, generator=g)
    R = rotations_2d(B * F, g).reshape(B, F, 2, 2)
    return S @ R.mT + torch.randn(B, F, 1, 2, dtype=torch.float64, generator=g)


def with_points_hidden(sequence, index):
    """``sequence`` with the points at ``index`` (into its (F, P) mask) unobserved: a new
    Sequence, since a checked one is read-only."""
    mask = sequence.mask.copy()
    mask[index] = False
    return dataclasses.replace(sequence, mask=mask)


def _onednn_available() -> bool:
    try:  # the packaging check runs the procrustes tests where nrsfm_models may be absent
        from nrsfm_models.models.onednn_linear import onednn_available
    except ImportError:
        return False
    return onednn_available()


# linear_backend "onednn" (nrsfm_models/models/onednn_linear.py) needs torch built with oneDNN
needs_onednn = pytest.mark.skipif(not _onednn_available(), reason="torch built without oneDNN")


def load_script(name: str):
    """The module of scripts/<name>.py: the scripts are records behind docs/results.md, run as
    files rather than installed, so their tests load them by path."""
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
