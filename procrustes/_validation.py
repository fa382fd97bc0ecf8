"""Argument checks shared by the public functions: clear errors that name the argument and
say what was expected and what was given."""
from __future__ import annotations

import torch

FLOATING_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_HALF_DTYPES = (torch.float16, torch.bfloat16)


def check_floating_tensor(x, name: str, fn: str) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{fn}: {name} must be a torch.Tensor; got {type(x).__name__}")
    if x.dtype not in FLOATING_DTYPES:
        raise TypeError(
            f"{fn}: {name} must be a floating-point tensor (float16, bfloat16, float32 or float64); got {x.dtype}"
        )


def check_weights_tensor(w, fn: str, name: str = "weights") -> None:
    """Weights are floating-point, or a boolean mask (True = keep, False = a zero weight)."""
    if isinstance(w, torch.Tensor) and w.dtype == torch.bool:
        return
    if isinstance(w, torch.Tensor) and w.dtype not in FLOATING_DTYPES:
        raise TypeError(f"{fn}: {name} must be a floating-point tensor or a boolean mask; got {w.dtype}")
    check_floating_tensor(w, name, fn)


def weights_as_values(w, like: torch.Tensor):
    """A boolean mask as 0/1 weights in ``like``'s dtype; other weights unchanged (None too)."""
    if w is not None and w.dtype == torch.bool:
        return w.to(like.dtype)
    return w


def check_non_negative_weights(w, fn: str) -> None:
    """The compiled kernels refuse a negative weight as they read it; the torch paths (points of
    dimension other than 2 and 3) check here, with the kernels' message."""
    if w is not None and bool((w < 0).any()):
        raise ValueError(f"{fn}: weights must be non-negative; got a negative weight")


def check_same_device(fn: str, **tensors) -> None:
    items = [(n, t) for n, t in tensors.items() if t is not None]
    first_name, first = items[0]
    for name, t in items[1:]:
        if t.device != first.device:
            raise ValueError(
                f"{fn}: all inputs must be on one device; {first_name} is on {first.device} but {name} is on {t.device}"
            )


def compute_dtypes(*tensors):
    """(dtype the kernels run in, dtype returned to the caller). Half precision computes in
    float32: a 3x3 SVD in half precision is meaningless, and the kernels accumulate in double
    anyway."""
    out = tensors[0].dtype
    for t in tensors[1:]:
        if t is not None:
            out = torch.promote_types(out, t.dtype)
    return (torch.float32 if out in _HALF_DTYPES else out), out


def broadcast_batch_shapes(fn: str, **shapes) -> torch.Size:
    try:
        return torch.broadcast_shapes(*shapes.values())
    except RuntimeError:
        described = ", ".join(f"{name} {tuple(shape)}" for name, shape in shapes.items())
        raise ValueError(f"{fn}: the batch (leading) dimensions do not broadcast: {described}") from None
