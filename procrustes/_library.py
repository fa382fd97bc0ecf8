"""The ``torch.ops.procrustes`` library: schemas, the compiled kernels, and their fallback.

Every op's schema is defined once, by its module in ``procrustes.ops``. The compiled extension
``procrustes._C`` only registers kernels (the dispatcher accepts kernels registered before their
schema). Where it provides none for a device (no extension, or a build without CUDA), the op's
pure-PyTorch reference kernel is registered instead, under the same name and schema, so the
autograd and fake registrations apply to both.

When the extension cannot be loaded, ``import procrustes`` warns once with the reason
(missing, built for another torch, corrupt) and falls back; ``PROCRUSTES_REQUIRE_EXT=1`` makes
that an ImportError instead (CI sets it).
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import struct
import sys
import warnings
from typing import Callable, Dict, Optional, Tuple

import torch

NAMESPACE = "procrustes"
REQUIRE_ENV = "PROCRUSTES_REQUIRE_EXT"
DISPATCH_KEYS = ("CPU", "CUDA")
BUILD_HINT = "build it with `pip install --no-build-isolation -e .` (or `make build`)"


class ExtensionWarning(UserWarning):
    """The compiled kernels could not be loaded; the pure-PyTorch reference kernels serve the ops."""


_library = torch.library.Library(NAMESPACE, "DEF")
SCHEMAS: Dict[str, str] = {}
_FALLBACKS: Dict[str, Callable] = {}
_KERNEL_SOURCES: Dict[Tuple[str, str], str] = {}


def define(schema: str, fallback: Callable) -> str:
    """Defines ``procrustes::<name>`` from ``schema`` and records its reference kernel; returns the name."""
    name = schema.split("(", 1)[0]
    _library.define(schema)
    SCHEMAS[name] = schema
    _FALLBACKS[name] = fallback
    return name


# ---------------------------------------------------------------------------------------------
# loading the extension
# ---------------------------------------------------------------------------------------------
def _elf_problem(path: str) -> Optional[str]:
    """Why the file at ``path`` cannot be a complete ELF shared library, or None.

    A truncated library (an interrupted build or copy) passes dlopen's header check but
    faults when the loader touches a page past the end of the file, killing the interpreter
    with SIGBUS. Checking that every segment and the section table lie inside the file turns
    that into an ordinary error."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            header = f.read(64)
            if len(header) < 64 or header[:4] != b"\x7fELF":
                return "not an ELF shared library"
            if header[4] != 2:
                return "not a 64-bit ELF file"
            endian = "<" if header[5] == 1 else ">"
            phoff, shoff = struct.unpack_from(endian + "QQ", header, 32)
            phentsize, phnum, shentsize, shnum = struct.unpack_from(endian + "HHHH", header, 54)
            if shoff + shentsize * shnum > size or phoff + phentsize * phnum > size:
                return f"truncated: its headers point past the end of the file ({size} bytes)"
            f.seek(phoff)
            table = f.read(phentsize * phnum)
        for k in range(phnum):
            offset, _, _, filesz = struct.unpack_from(endian + "QQQQ", table, k * phentsize + 8)
            if offset + filesz > size:
                return f"truncated: a segment ends at byte {offset + filesz}, the file has {size}"
    except OSError as exc:
        return f"unreadable ({exc})"
    return None


def _load_extension() -> Optional[str]:
    """Imports procrustes._C; returns None on success, else the reason it could not be loaded."""
    # Only this package's own folder: an editable install's finder would otherwise resolve
    # procrustes._C to another checkout's build.
    folder = os.path.dirname(os.path.abspath(__file__))
    spec = importlib.machinery.PathFinder.find_spec(f"{__package__}._C", [folder])
    if spec is None or spec.origin is None:
        return f"missing: there is no compiled procrustes._C in {folder}; {BUILD_HINT}"
    problem = _elf_problem(spec.origin)
    if problem is not None:
        return f"corrupt: {spec.origin} is {problem}; rebuild it ({BUILD_HINT})"
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sys.modules[spec.name] = module
    except (ImportError, OSError) as exc:
        text = str(exc)
        if "undefined symbol" in text or "version" in text.lower():
            return (
                f"ABI mismatch: {spec.origin} does not fit the installed torch {torch.__version__} ({text}); "
                f"reinstall torch-procrustes for this torch, or {BUILD_HINT}"
            )
        return f"load error: {spec.origin}: {text}"
    return None


_extension_error = _load_extension()
if _extension_error is not None:
    if os.environ.get(REQUIRE_ENV, "") == "1":
        raise ImportError(f"{REQUIRE_ENV}=1 but the C++ extension procrustes._C could not be loaded: {_extension_error}")
    warnings.warn(
        f"procrustes: using the pure-PyTorch reference kernels (much slower) because the compiled "
        f"extension could not be loaded: {_extension_error}",
        ExtensionWarning,
        stacklevel=2,
    )


def install_fallbacks() -> None:
    """Registers the reference kernel of every op for every key without a compiled kernel."""
    for name, kernel in _FALLBACKS.items():
        for key in DISPATCH_KEYS:
            if (name, key) in _KERNEL_SOURCES:
                continue
            if torch._C._dispatch_has_kernel_for_dispatch_key(f"{NAMESPACE}::{name}", key):
                _KERNEL_SOURCES[(name, key)] = "cpp"
            else:
                _library.impl(name, kernel, key)
                _KERNEL_SOURCES[(name, key)] = "reference"


def backend(device: str = "cpu") -> str:
    """Which kernels serve ``torch.ops.procrustes`` on ``device`` ("cpu" or "cuda"): ``"cpp"``
    (the compiled extension) or ``"reference"`` (the pure-PyTorch fallback)."""
    key = torch.device(device).type.upper()
    if key not in DISPATCH_KEYS:
        raise ValueError(f"backend: device must be 'cpu' or 'cuda'; got {device!r}")
    sources = {source for (name, k), source in _KERNEL_SOURCES.items() if k == key}
    return "cpp" if sources == {"cpp"} else "reference"


def serves_compiled(name: str, device: torch.device) -> bool:
    """Whether the compiled extension's kernel serves op ``name`` on ``device`` (not the
    reference kernel, and not a device type without any kernel, such as MPS)."""
    return _KERNEL_SOURCES.get((name, device.type.upper())) == "cpp"


def kernel_sources() -> Dict[Tuple[str, str], str]:
    """``{(op, "CPU" | "CUDA"): "cpp" | "reference"}`` for every op."""
    return dict(_KERNEL_SOURCES)


def extension_error() -> Optional[str]:
    """Why the compiled extension could not be loaded, or None when it loaded."""
    return _extension_error
