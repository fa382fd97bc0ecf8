"""Loads the C++ kernels, or registers the pure-PyTorch reference kernels in their place.

Either way the ops live at ``torch.ops.procrustes.*`` with the same schemas, and the autograd
and fake (meta) registrations in ``_registration`` apply to both. Set
``PROCRUSTES_REQUIRE_EXT=1`` to make a missing or broken extension an error instead of a
silent fallback (CI does).
"""
from __future__ import annotations

import os

import torch

from . import _schemas

_REQUIRE_ENV = "PROCRUSTES_REQUIRE_EXT"
_extension_error: Exception | None = None
_fallback_library = None

try:
    from . import _C  # noqa: F401  (loading the library runs its TORCH_LIBRARY registrations)

    _BACKEND = "cpp"
except ImportError as exc:  # the extension was not built, or was built against another torch
    if os.environ.get(_REQUIRE_ENV, "") == "1":
        raise ImportError(
            f"{_REQUIRE_ENV}=1 but the C++ extension procrustes._C could not be loaded: {exc}. "
            "Build it with `pip install --no-build-isolation -e .` (or `make build`)."
        ) from exc
    _extension_error = exc
    _BACKEND = "reference"


def _register_reference_kernels() -> None:
    from . import reference, reference_gpa

    global _fallback_library
    lib = torch.library.Library(_schemas.NAMESPACE, "DEF")
    kernels = {
        "special_procrustes": reference.special_procrustes_kernel,
        "special_procrustes_backward": reference.special_procrustes_backward_kernel,
        "kabsch": reference.kabsch_kernel,
        "kabsch_backward": reference.kabsch_backward_kernel,
        "gpa": reference_gpa.gpa_kernel,
        "gpa_step": reference_gpa.gpa_step_kernel,
        "gpa_step_backward": reference_gpa.gpa_step_backward_kernel,
    }
    for name, schema in _schemas.SCHEMAS.items():
        lib.define(schema)
        for key in ("CPU", "CUDA"):
            lib.impl(name, kernels[name], key)
    _fallback_library = lib  # keep the registrations alive


if _BACKEND == "reference":
    _register_reference_kernels()


def backend() -> str:
    """Which kernels serve ``torch.ops.procrustes``: ``"cpp"`` (the compiled extension) or
    ``"reference"`` (the pure-PyTorch fallback, used when the extension is not built)."""
    return _BACKEND


def extension_error() -> Exception | None:
    """Why the extension failed to load, or None when it loaded."""
    return _extension_error
