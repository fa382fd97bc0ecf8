"""The ops as ``torch.autograd.Function`` s that every autodiff mode and ``torch.func`` transform
understands: the route the public functions take.

``torch.library.register_autograd`` gives an op reverse mode only, and its generated Function
works under none of the ``torch.func`` transforms. Each op therefore also gets a pair of
Functions built here by :func:`differentiable_op`:

* the *forward* Function runs the compiled op; its ``backward`` is the backward Function, its
  ``jvp`` the tangent of the op's smooth composite (or a formula the op supplies);
* the *backward* Function runs the compiled backward op; its own ``backward`` and ``jvp``
  differentiate the first-order VJP of the smooth composite with ``torch.func``, so second and
  higher derivatives, in any mix of modes (``hessian`` = ``jacfwd(jacrev)``), exist.

The composites bottom out in the polar factor, whose JVP and VJP are one self-adjoint formula
(docs/derivations.md, section 5), so the tower of derivatives never meets a generic SVD.
``generate_vmap_rule`` lets ``vmap`` run both Functions over the ops' batching rules
(``_autograd.register_batching_rule``). Everything inside is computed in float64 (the
factors' dtype), as the compiled backward kernels do, and returned in the input's dtype.
"""
from __future__ import annotations

import torch

from .. import _layout


def _wide(t):
    return None if t is None else t.to(_layout.FACTOR_DTYPE)


def linearized(fn, primals, directions):
    """J(primals) @ directions for ``fn``, from two reverse passes (the VJP is linear in its
    cotangent, so differentiating it gives back J). Not ``torch.func.jvp``: a JVP of ours may run
    inside a dual level (dual tensors, gradgradcheck's forward-over-reverse), where PyTorch
    refuses a nested forward-mode level."""
    def as_tuple(*args):
        out = fn(*args)
        return tuple(out) if isinstance(out, (tuple, list)) else (out,)

    out, pull = torch.func.vjp(as_tuple, *primals)
    _, pull_back = torch.func.vjp(lambda *u: pull(u), *(torch.zeros_like(o) for o in out))
    return pull_back(tuple(directions))


def refuse_forward_over_forward(name: str) -> None:
    """A JVP nested in another forward-mode transform (``jacfwd(jacfwd(f))``, ``jvp`` of ``jvp``)
    would treat the saved outputs as constants of the outer level: a silently wrong second
    derivative. Refuse it; ``torch.func.hessian`` (forward over reverse) and ``jacrev(jacrev)`` work."""
    try:
        from torch._functorch.pyfunctorch import retrieve_all_functorch_interpreters
        from torch._C._functorch import TransformType
    except ImportError:  # pragma: no cover - a torch without the private module
        return
    levels = sum(1 for i in retrieve_all_functorch_interpreters() if i.key() == TransformType.Jvp)
    if levels > 1:
        raise NotImplementedError(
            f"procrustes.{name}: forward-mode over forward-mode AD (jacfwd(jacfwd(f)), jvp of jvp) is not "
            f"supported; use torch.func.hessian (forward over reverse) or jacrev(jacrev(f))"
        )


def _zeros_where_none(tangents, like):
    return tuple(torch.zeros_like(x) if d is None else d for d, x in zip(tangents, like))


class _OpSpec:
    """What :func:`differentiable_op` needs to know about one op.

    The forward op takes ``n_tensors`` tensors (optional ones may be None), then static
    arguments; it returns ``n_outputs`` tensors, the first ``n_differentiable`` of them
    differentiable and the rest internal state. The backward op takes (the gradients of the
    differentiable outputs, the tensor inputs, the forward outputs at ``saved_outputs``, the
    statics) and returns one gradient per tensor input that is not ``detached`` (empty for a
    None input). ``composite(*tensors, *statics)`` is the op's smooth form in torch ops.
    ``jvp(tangents, tensors, saved, statics)`` and ``first_order(grads, tensors, statics)``
    replace the composite's derivatives where an op has closed forms;
    ``backward_jvp(tangents, inputs, statics)`` (the backward op's inputs and their tangents)
    must then replace the backward's JVP with plain torch ops: a JVP that calls the op's own
    Functions again runs at the same forward level and never returns.
    """

    def __init__(self, forward_op, backward_op, composite, n_tensors, n_outputs, n_differentiable,
                 saved_outputs, detached=(), jvp=None, first_order=None, backward_jvp=None):
        self.forward_op, self.backward_op, self.composite = forward_op, backward_op, composite
        self.n_tensors, self.n_outputs, self.n_differentiable = n_tensors, n_outputs, n_differentiable
        self.saved_outputs, self.detached = tuple(saved_outputs), tuple(detached)
        self.grad_slots = tuple(i for i in range(n_tensors) if i not in self.detached)
        self.custom_jvp, self.custom_first_order, self.custom_backward_jvp = jvp, first_order, backward_jvp

    def varying(self, tensors):
        """Indices of the tensor inputs that are differentiated (present and not detached)."""
        return [i for i in self.grad_slots if tensors[i] is not None]

    def _with(self, tensors, varying, moving):
        full = [_wide(t) for t in tensors]
        for i, m in zip(varying, moving):
            full[i] = m
        return full

    def smooth(self, tensors, statics, varying):
        """The composite as a function of the varying inputs only, in float64."""
        return lambda *moving: tuple(self.composite(*self._with(tensors, varying, moving), *statics))

    def first_order(self, n_grads, tensors, statics):
        """The first-order VJP as a smooth function of (grads, varying inputs), in float64."""
        varying = self.varying(tensors)
        if self.custom_first_order is not None:
            def custom(*args):
                full = self._with(tensors, varying, args[n_grads:])
                return tuple(self.custom_first_order(args[:n_grads], full, statics))
            return custom, varying
        fn = self.smooth(tensors, statics, varying)

        def vjp(*args):
            _, pull = torch.func.vjp(fn, *args[n_grads:])
            return tuple(pull(tuple(args[:n_grads])))
        return vjp, varying


def differentiable_op(spec: _OpSpec, name: str):
    """(Forward, Backward, call): the op's two ``autograd.Function`` classes (see the module
    docstring) and the function the library calls the op through."""
    n_t, n_d, slots = spec.n_tensors, spec.n_differentiable, spec.grad_slots

    class Backward(torch.autograd.Function):
        generate_vmap_rule = True

        @staticmethod
        def forward(*args):
            return spec.backward_op(*args)

        @staticmethod
        def setup_context(ctx, inputs, output):
            ctx.statics = inputs[n_d + n_t + len(spec.saved_outputs):]
            # The same tensors for both modes: vmap's generated rule tracks one saved list.
            tensors = inputs[: len(inputs) - len(ctx.statics)]
            ctx.save_for_backward(*tensors)
            ctx.save_for_forward(*tensors)

        @staticmethod
        def _first_order(ctx):
            """(grads, tensors, the first-order VJP as a smooth function, its varying inputs, its
            float64 primals) at this node's saved inputs."""
            saved = ctx.saved_tensors
            grads, tensors = saved[:n_d], saved[n_d:n_d + n_t]
            fn, varying = spec.first_order(n_d, tensors, ctx.statics)
            primals = tuple(_wide(g) for g in grads) + tuple(_wide(tensors[i]) for i in varying)
            return grads, tensors, fn, varying, primals

        @staticmethod
        def backward(ctx, *gg):
            grads, tensors, fn, varying, primals = Backward._first_order(ctx)
            _, pull = torch.func.vjp(fn, *primals)
            out = pull(tuple(_wide(gg[slots.index(i)]) for i in varying))
            d_tensors = [None] * n_t
            for i, o in zip(varying, out[n_d:]):
                d_tensors[i] = o.to(tensors[i].dtype)
            d_grads = (o.to(g.dtype) for o, g in zip(out[:n_d], grads))
            return (*d_grads, *d_tensors, *([None] * (len(spec.saved_outputs) + len(ctx.statics))))

        @staticmethod
        def jvp(ctx, *tangents):
            if spec.custom_backward_jvp is not None:
                saved = ctx.saved_tensors
                return spec.custom_backward_jvp(tangents[: len(saved)], saved, ctx.statics)
            grads, tensors, fn, varying, primals = Backward._first_order(ctx)
            dirs = tuple(tangents[:n_d]) + tuple(tangents[n_d + i] for i in varying)
            dirs = tuple(_wide(d) for d in _zeros_where_none(dirs, primals))
            out = linearized(fn, primals, dirs)
            by_input = dict(zip(varying, out))
            # A None input's slot is the empty tensor the compiled backward returns for it.
            result = tuple(by_input[i].to(tensors[i].dtype) if i in by_input else grads[0].new_empty(0)
                           for i in slots)
            return result if len(result) > 1 else result[0]

    class Forward(torch.autograd.Function):
        generate_vmap_rule = True

        @staticmethod
        def forward(*args):
            return spec.forward_op(*args)

        @staticmethod
        def setup_context(ctx, inputs, output):
            tensors, ctx.statics = inputs[:n_t], inputs[n_t:]
            ctx.mark_non_differentiable(*output[n_d:])
            # Not materialised: a zero gradient for the (large, float64) factors would cost a
            # memset as big as the op's own work.
            ctx.set_materialize_grads(False)
            ctx.save_for_backward(*tensors, *(output[i] for i in spec.saved_outputs))
            ctx.save_for_forward(*tensors, *(output[i] for i in spec.saved_outputs))
            ctx.output_shapes = tuple((o.shape, o.dtype, o.device) for o in output[:n_d])

        @staticmethod
        def backward(ctx, *grad_outputs):
            saved = ctx.saved_tensors
            tensors = saved[:n_t]
            grads = tuple(torch.zeros(shape, dtype=dtype, device=device) if g is None else g
                          for g, (shape, dtype, device) in zip(grad_outputs[:n_d], ctx.output_shapes))
            result = Backward.apply(*grads, *saved, *ctx.statics)
            result = result if isinstance(result, tuple) else (result,)
            per_input = [None] * n_t
            for i, r in zip(slots, result):
                per_input[i] = None if tensors[i] is None else r
            return (*per_input, *([None] * len(ctx.statics)))

        @staticmethod
        def jvp(ctx, *tangents):
            saved = ctx.saved_tensors
            tensors, outs = saved[:n_t], saved[n_t:]
            refuse_forward_over_forward(name)
            if spec.custom_jvp is not None:
                out = spec.custom_jvp(tangents[:n_t], tensors, outs, ctx.statics)
            else:
                varying = spec.varying(tensors)
                fn = spec.smooth(tensors, ctx.statics, varying)
                primals = tuple(_wide(tensors[i]) for i in varying)
                dirs = tuple(_wide(d) for d in _zeros_where_none([tangents[i] for i in varying], primals))
                out = linearized(fn, primals, dirs)
            dtype = next(t.dtype for t in tensors if t is not None)
            return (*(o.to(dtype) for o in out), *([None] * (spec.n_outputs - n_d)))

    Forward.__name__ = Forward.__qualname__ = f"{name}_function"
    Backward.__name__ = Backward.__qualname__ = f"{name}_backward_function"

    def call(*args):
        # torch.compile traces no custom JVP: it gets the raw op, whose reverse mode is
        # registered with torch.library (the same kernels and formulas).
        if torch.compiler.is_compiling():
            return spec.forward_op(*args)
        return Forward.apply(*args)

    call.__name__ = name
    return Forward, Backward, call
