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


# ---------------------------------------------------------------------------------------------
# registration: reverse mode on the raw op, a forward-mode guard, and a batching rule
# ---------------------------------------------------------------------------------------------
def _has_tangent(args) -> bool:
    from torch.autograd.forward_ad import unpack_dual

    return any(isinstance(a, torch.Tensor) and unpack_dual(a).tangent is not None for a in args)


def register_op_autograd(qualname: str, backward, setup_context, public: str) -> None:
    """``register_autograd``, plus a refusal of forward-mode AD on the raw op.

    The Function torch generates from ``register_autograd`` has no JVP: a dual tensor or
    ``torch.func.jvp`` through ``torch.ops.procrustes.<op>`` would silently give a zero (or no)
    tangent. The guard raises instead and names the public function, which supports every mode
    (procrustes/ops/_functional.py). It wraps torch's generated kernel through a private torch
    module; where that is missing, only the plain ``register_autograd`` is made."""
    try:
        from torch._library.autograd import Info, make_autograd_impl
    except ImportError:  # pragma: no cover - a torch without the private module
        torch.library.register_autograd(qualname, backward, setup_context=setup_context)
        return
    namespace, name = qualname.split("::")
    op = getattr(getattr(torch.ops, namespace), name).default
    generated = make_autograd_impl(op, Info(backward, setup_context))

    def kernel(keyset, *args):
        if _has_tangent(args):
            raise NotImplementedError(
                f"{qualname} has no forward-mode derivative of its own (dual tensors, torch.func.jvp, jacfwd); "
                f"call {public}, which supports forward mode, every torch.func transform and reverse mode"
            )
        return generated(keyset, *args)

    _GUARDS.impl(name, kernel, "Autograd", with_keyset=True)


_GUARDS = torch.library.Library("procrustes", "IMPL")


def register_batching_rule(qualname: str) -> None:
    """vmap rule for an op whose every tensor argument and result has the batch as its leading
    dim (all of ours): the vmapped dim is folded into that batch, so vmap costs one kernel call."""
    namespace, name = qualname.split("::")
    op = getattr(getattr(torch.ops, namespace), name).default

    def rule(info, in_dims, *args):
        V = info.batch_size
        moved = [a.movedim(d, 0) if d is not None else a for a, d in zip(args, in_dims)]
        B = next(m.shape[1] if d is not None else m.shape[0]
                 for m, d in zip(moved, in_dims) if isinstance(m, torch.Tensor))
        flat = [
            (m.reshape(V * B, *m.shape[2:]) if d is not None else m.expand(V, *m.shape).reshape(V * B, *m.shape[1:]))
            if isinstance(m, torch.Tensor) and m.numel() > 0 else m
            for m, d in zip(moved, in_dims)
        ]
        out = op(*flat)
        single = isinstance(out, torch.Tensor)
        outs = (out,) if single else tuple(out)
        results, dims = [], []
        for o in outs:
            if o.dim() >= 1 and o.shape[0] == V * B and o.numel() > 0:
                results.append(o.reshape(V, B, *o.shape[1:]))
                dims.append(0)
            else:  # an empty placeholder (the gradient slot of an absent optional input)
                results.append(o)
                dims.append(None)
        return (results[0], dims[0]) if single else (tuple(results), tuple(dims))

    torch.library.register_vmap(qualname, rule)


def register_op_pair(forward: str, backward: str, first_order, second_order, public: str) -> None:
    """An op and its backward op: each one's reverse mode (``(backward_fn, setup_context)``
    pairs) with the forward-mode guard, and both batching rules."""
    for name, (fn, setup) in ((forward, first_order), (backward, second_order)):
        register_op_autograd(f"procrustes::{name}", fn, setup, public)
        register_batching_rule(f"procrustes::{name}")
