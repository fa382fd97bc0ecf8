"""Every op of every module in procrustes.ops, from its own sample inputs: opcheck (schema,
fake kernel, autograd registration), parity of the serving kernel with the op's pure-PyTorch
reference kernel, and float64 gradcheck/gradgradcheck through the differentiable ops. A new op
module listed in procrustes.ops.OP_MODULES is covered without edits here."""
import re

import pytest
import torch

from procrustes import _library
from procrustes.ops import OP_MODULES

CASES = [
    pytest.param(module, name, index, id=f"{name}-{index}")
    for module in OP_MODULES
    for index, (name, _) in enumerate(module.samples())
]


def _sample(module, index):
    name, args = module.samples()[index]
    return getattr(torch.ops.procrustes, name).default, args


def _with_grad(args):
    return tuple(a.detach().requires_grad_() if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                 for a in args)


@pytest.mark.parametrize("module, name, index", CASES)
def test_opcheck(module, name, index):
    op, args = _sample(module, index)
    torch.library.opcheck(op, args)
    if name not in getattr(module, "NOT_DIFFERENTIABLE", ()):  # no autograd formula by design
        torch.library.opcheck(op, _with_grad(args))


def test_gpa_op_refuses_backward():
    from procrustes.ops import gpa

    op, args = _sample(gpa, 0)
    out = op(*_with_grad(args))
    with pytest.raises(RuntimeError, match="not differentiable itself"):
        out[0].sum().backward()


@pytest.mark.parametrize("module, name, index", CASES)
def test_serving_kernel_matches_the_reference_kernel(module, name, index):
    op, args = _sample(module, index)
    served = op(*args)
    reference = _library._FALLBACKS[name](*args)
    served = served if isinstance(served, tuple) else (served,)
    reference = reference if isinstance(reference, tuple) else (reference,)
    for k in module.COMPARED_OUTPUTS[name]:
        torch.testing.assert_close(served[k], reference[k], atol=1e-9, rtol=1e-9, msg=f"{name} output {k}")


# The forward ops with an autograd formula. A backward op is only meaningful with the R and
# factors of its own forward, so its derivative is checked here as the forward's second one.
DIFFERENTIABLE = [case for case in CASES if case.values[1] != "gpa" and not case.values[1].endswith("_backward")]


@pytest.mark.parametrize("module, name, index", DIFFERENTIABLE)
def test_gradients_float64(module, name, index):
    op, args = _sample(module, index)
    detached = getattr(module, "DETACHED_ARGUMENTS", {}).get(name, ())
    positions = [i for i, a in enumerate(args)
                 if isinstance(a, torch.Tensor) and a.is_floating_point() and i not in detached]

    def fn(*xs):
        full = list(args)
        for i, x in zip(positions, xs):
            full[i] = x
        out = op(*full)
        out = out if isinstance(out, tuple) else (out,)
        return tuple(out[k] for k in module.COMPARED_OUTPUTS[name])

    inputs = tuple(args[i].detach().requires_grad_() for i in positions)
    assert torch.autograd.gradcheck(fn, inputs, fast_mode=True)
    assert torch.autograd.gradgradcheck(fn, inputs, fast_mode=True)


BAD_CALLS = {
    "kabsch: Y must have shape (4, 6, 3); got (4, 5, 3)":
        lambda X, Y, w, S: torch.ops.procrustes.kabsch(X, Y[:, :5], None, False, False),
    "kabsch: weights must have the dtype of X (float64); got float32":
        lambda X, Y, w, S: torch.ops.procrustes.kabsch(X, Y, w.float(), False, False),
    "kabsch: weights must be non-negative; got a negative weight":
        lambda X, Y, w, S: torch.ops.procrustes.kabsch(X, Y, -w, False, False),
    "kabsch_backward: factors must have shape (4, 7, 3); got (4, 4, 3)":
        lambda X, Y, w, S: torch.ops.procrustes.kabsch_backward(
            X[:, :3], X[:, 0], X[:, 0, 0], X, Y, None, X[:, :3], X[:, 0, 0], X[:, :4], False, False),
    "gpa_step: weights must be non-negative; got a negative weight":
        lambda X, Y, w, S: torch.ops.procrustes.gpa_step(S, -torch.ones(S.shape[:3], dtype=S.dtype), S[:, 0]),
    "gpa_step: mean must have shape (2, 6, 3); got (2, 5, 3)":
        lambda X, Y, w, S: torch.ops.procrustes.gpa_step(S, None, S[:, 0, :5]),
    "gpa: max_iter must be >= 1; got 0":
        lambda X, Y, w, S: torch.ops.procrustes.gpa(S, None, 1e-8, 0, False, True, False),
    "special_procrustes: M must have shape (B, 3, 3); got (4, 6, 3)":
        lambda X, Y, w, S: torch.ops.procrustes.special_procrustes(X, False),
    "special_procrustes: M must be float32 or float64":
        lambda X, Y, w, S: torch.ops.procrustes.special_procrustes(X[:, :3].int(), False),
}


@pytest.mark.parametrize("message", list(BAD_CALLS))
def test_direct_op_calls_get_the_contract_error(message):
    """The C++ argument contract (csrc/ops/checks.h) guards direct torch.ops calls, which skip
    the Python API's validation; the reference kernels need not say the same, so cpp only."""
    if _library.kernel_sources()[(message.split(":")[0], "CPU")] != "cpp":
        pytest.skip("the contract checks are the compiled kernels'")
    g = torch.Generator().manual_seed(0)
    X, Y = torch.randn(4, 6, 3, dtype=torch.float64, generator=g), torch.randn(4, 6, 3, dtype=torch.float64, generator=g)
    w = torch.rand(4, 6, dtype=torch.float64, generator=g)
    S = torch.randn(2, 3, 6, 3, dtype=torch.float64, generator=g)
    with pytest.raises(ValueError, match=re.escape(message)):
        BAD_CALLS[message](X, Y, w, S)
