"""Refusing a second derivative that a backward cannot give.

A custom ``autograd.Function`` whose backward is not itself differentiable would, under
``create_graph=True``, either break on an in-place update or hand back a silently wrong second
derivative. :func:`refuse_double_backward` computes nothing: it ties the (no-grad) first-order
gradient to a node whose own backward raises a clear ``RuntimeError``, so the first derivative
stays usable with ``create_graph=True`` and only differentiating it again fails.
"""
from __future__ import annotations

from typing import Optional

import torch


class _RefuseDoubleBackward(torch.autograd.Function):
    @staticmethod
    def forward(ctx, mode: str, grad, *anchors):
        ctx.mode = mode
        return grad.view_as(grad)

    @staticmethod
    def backward(ctx, *unused):
        from .gpa_modes import names_with  # lazy: gpa_modes imports the modules that call us

        supported = ", ".join(names_with("double_backward"))
        raise RuntimeError(
            f"gpa: backward={ctx.mode!r} does not support double backward: its gradient is not itself "
            f"differentiable (a second derivative through it would be wrong). Modes that support double "
            f"backward: {supported or 'none'} (see procrustes.gpa_modes and docs/gpa.md)."
        )


def refuse_double_backward(grad: Optional[torch.Tensor], mode: str, *anchors) -> Optional[torch.Tensor]:
    """``grad`` unchanged, except that where a graph is being built (``create_graph=True``) and
    any anchor (the Function's inputs and incoming gradients) requires grad, differentiating the
    result raises. Call from a backward that computed ``grad`` under ``torch.no_grad()``."""
    if grad is None or not torch.is_grad_enabled():
        return grad
    anchors = tuple(a for a in anchors if isinstance(a, torch.Tensor) and a.requires_grad)
    if not anchors:
        return grad
    return _RefuseDoubleBackward.apply(mode, grad, *anchors)
