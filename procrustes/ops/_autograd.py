"""Helpers shared by the ops' autograd registrations.

First-order gradients call each op's compiled backward op. The backward ops are differentiable
too: their own backward re-derives the first-order gradient from a smooth PyTorch composite of
the op's inputs and differentiates it (``differentiate``), so ``gradgradcheck`` passes without
ever differentiating a generic SVD. Derivations: docs/derivations.md.
"""
from __future__ import annotations

import torch


def or_zeros(grad, like):
    """Autograd passes None for outputs that did not influence the loss."""
    return torch.zeros_like(like) if grad is None else grad


def differentiate(fn, inputs, grad_outputs):
    """Vector-Jacobian product of ``fn`` at ``inputs``.

    When a higher-order graph is being built (grad mode on inside a backward), inputs that
    already require grad are differentiated in place so the result stays connected to them.
    Returns one gradient per input (None where unused)."""
    create_graph = torch.is_grad_enabled()
    with torch.enable_grad():
        leaves = [x if (create_graph and x.requires_grad) else x.detach().requires_grad_(True) for x in inputs]
        outputs = fn(*leaves)
        pairs = [(o, g) for o, g in zip(outputs, grad_outputs) if g is not None and o.requires_grad]
        if not pairs:
            return [None] * len(inputs)
        outs, grads = zip(*pairs)
        return torch.autograd.grad(outs, leaves, grads, allow_unused=True, create_graph=create_graph)


def first_order_grads(outputs, inputs, grad_outputs):
    """First-order VJP with a graph, so it can be differentiated again; zeros where unused."""
    pairs = [(o, g) for o, g in zip(outputs, grad_outputs) if o.requires_grad]
    outs, grads = zip(*pairs)
    result = torch.autograd.grad(outs, inputs, grads, allow_unused=True, create_graph=True)
    return tuple(torch.zeros_like(x) if r is None else r for x, r in zip(inputs, result))


def contiguous_outputs(outputs):
    """Compiled kernels return contiguous tensors, so the reference kernels do too."""
    return tuple(o.contiguous() for o in outputs)
