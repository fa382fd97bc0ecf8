"""Atomic file writes: a temporary file beside the target, flushed, then renamed over it.

A crash, a kill or a full disk mid-write leaves the previous file intact and no partial
target; a failed write removes its temporary file and raises OutputError naming the path."""
from __future__ import annotations

import io
import json
import os
from pathlib import Path

from .errors import OutputError


def write_bytes(path, data: bytes) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from exc


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode())


def write_json(path, value) -> None:
    write_text(path, json.dumps(value, indent=2) + "\n")


def save_torch(path, obj) -> None:
    """torch.save into memory first, so a full disk is an OSError from our own write (torch's
    own file writer reports it as a cryptic inline_container.cc RuntimeError)."""
    import torch

    buffer = io.BytesIO()
    torch.save(obj, buffer)
    write_bytes(path, buffer.getvalue())


def save_npz(path, **arrays) -> None:
    import numpy as np

    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    write_bytes(path, buffer.getvalue())
