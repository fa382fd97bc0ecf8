"""Differentiable batched Procrustes geometry for PyTorch.

Ops run as C++ kernels registered under ``torch.ops.procrustes`` (pure-PyTorch reference
kernels where the extension provides none; see :func:`backend`).
"""
from ._library import ExtensionWarning, backend, extension_error
from . import ops  # noqa: F401  (defines the ops before the public functions use them)
from .gpa import GPALayer, GPAResult, gpa
from .kabsch import KabschResult, align_points, kabsch
from .polar import special_procrustes
from .quaternion import quaternion_to_rotation, rotation_to_quaternion
from .vectors import VectorAlignment, align_vectors

__all__ = [
    "ExtensionWarning",
    "GPALayer",
    "GPAResult",
    "KabschResult",
    "VectorAlignment",
    "align_points",
    "align_vectors",
    "backend",
    "extension_error",
    "gpa",
    "kabsch",
    "quaternion_to_rotation",
    "rotation_to_quaternion",
    "special_procrustes",
]
__version__ = "0.1.0"
