"""Differentiable batched Procrustes geometry for PyTorch.

Ops run as C++ kernels registered under ``torch.ops.procrustes`` (pure-PyTorch reference
kernels when the extension is not built; see :func:`backend`).
"""
from ._backend import backend, extension_error
from .gpa import GPALayer, GPAResult, gpa
from .kabsch import KabschResult, align_points, kabsch
from .polar import special_procrustes

__all__ = [
    "GPALayer",
    "GPAResult",
    "KabschResult",
    "align_points",
    "backend",
    "extension_error",
    "gpa",
    "kabsch",
    "special_procrustes",
]
__version__ = "0.1.0"
