"""Training checkpoints that resume bit-for-bit: model, optimiser, the batch generator and the
global RNG, the step and the elapsed time. Everything is a tensor, a number or a plain
container, so ``torch.load(weights_only=True)`` reads it (no pickled code runs on load)."""
from __future__ import annotations

from pathlib import Path

import torch

from . import atomic
from .errors import CheckpointError, MissingCheckpoint


def save_checkpoint(path, *, step: int, model, optimizer, generator: torch.Generator, elapsed: float, config: dict) -> None:
    state = {"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "generator": generator.get_state(), "torch_rng": torch.get_rng_state(), "elapsed": elapsed,
             "config": config}
    atomic.save_torch(path, state)  # a crash or a full disk never leaves a half-written checkpoint


def load_checkpoint(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise MissingCheckpoint(f"no checkpoint at {path}: nothing to resume")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable checkpoint ({_first_line(exc)})") from exc


def restore(state: dict, *, model, optimizer, generator: torch.Generator) -> None:
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    generator.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])


def load_weights(path) -> dict:
    """A model's state dict from ``model.pt`` or from a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise MissingCheckpoint(f"no model weights at {path}")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:
        raise CheckpointError(f"{path} is not a readable weights file ({_first_line(exc)})") from exc
    return state["model"] if "model" in state and "optimizer" in state else state


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]
