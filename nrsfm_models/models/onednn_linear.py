"""nn.Linear layers whose float32 CPU products run in oneDNN (``TrainConfig.linear_backend``).

Why: torch's x86 wheels multiply float32 matrices with MKL, and on this project's AMD EPYC
machine MKL runs the network's shapes (512 x 256 x 256 and the like) at under half the rate of
oneDNN, the other matrix library inside the same torch (benchmarks/training_gemm.py). The
products are nearly all of a training step's arithmetic and over half of its time.

What changes is rounding only: each product is the same float32 product, summed in another
order. A run is therefore repeatable bit for bit with either backend on one machine, but the two
backends' runs drift apart step by step, as two CPUs' runs do.

The route covers float32 tensors on the CPU when torch was built with oneDNN; anything else
(float64, CUDA, CPU autocast) takes nn.Linear's own path, so gradcheck in float64 sees plain
nn.Linear. The backward is not differentiable again: a double backward through the route
raises, where nn.Linear's would have run.
"""
from __future__ import annotations

import functools

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from ..errors import ConfigError


LINEAR_BACKENDS = ("aten", "onednn")


@functools.lru_cache(maxsize=None)
def onednn_available() -> bool:
    """Whether this torch has oneDNN and its ``_linear_pointwise`` op computes what the route
    needs. The op is private to torch, so its meaning is checked once against F.linear, in each
    form the route calls it in, rather than trusted from its name."""
    if not (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")):
        return False
    generator = torch.Generator().manual_seed(0)
    a, b, bias = (torch.randn(shape, generator=generator) for shape in ((7, 5), (3, 5), (3,)))
    try:
        cases = [(_product(a, b, bias), nn.functional.linear(a, b, bias)),
                 (_product(a.t(), a.t()), a.t() @ a),  # both factors transposed views, as in dL/dW
                 (_product(b.t().contiguous(), b.t()), b.t() @ b)]  # a transposed weight, as in dL/dx
    except RuntimeError:
        return False
    return all(ours.shape == ref.shape and torch.allclose(ours, ref, rtol=1e-5, atol=1e-5) for ours, ref in cases)


def _product(a: torch.Tensor, b_t: torch.Tensor, bias=None) -> torch.Tensor:
    """a @ b_t.T (+ bias) of two float32 matrices, computed by oneDNN. Its linear primitive
    takes the weight as out x in, so the second factor comes transposed, and reads it as a
    strided view; the op makes the first factor contiguous (a copy when it is a transpose, as
    in dL/dW). It is the op torch.compile's CPU backend calls: ordinary tensors in and out,
    where ``mkldnn_linear`` would convert each to oneDNN's own tensors and back (a fifth of a
    product's time at the network's shapes)."""
    return torch.ops.mkldnn._linear_pointwise(a, b_t, bias, "none", [], "")


class _LinearFunction(torch.autograd.Function):
    """y = x W^T + b for x (N, in); its three products (y, dL/dx = g W, dL/dW = g^T x) in oneDNN."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return _product(x, weight, bias)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad_x = _product(grad, weight.t()) if ctx.needs_input_grad[0] else None
        grad_weight = _product(grad.t(), x.t()) if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


class OneDnnLinear(nn.Linear):
    """nn.Linear, with the same parameters and state dict, whose float32 CPU products run in oneDNN."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # under autocast nn.Linear would cast to bfloat16; the route must not skip that cast
        routed = (x.device.type == "cpu" and x.dtype == torch.float32 and self.weight.dtype == torch.float32
                  and x.shape[-1] == self.in_features and x.numel() > 0 and not torch.is_autocast_enabled("cpu"))
        if not routed:
            return super().forward(x)
        y = _LinearFunction.apply(x.reshape(-1, self.in_features), self.weight, self.bias)
        return y.reshape(*x.shape[:-1], self.out_features)


def backend_here(requested: str) -> str:
    """The backend a run asking for ``requested`` trains with on this torch: "onednn" becomes
    "aten" where oneDNN is missing (training.py warns; experiments.py compares saved runs by it)."""
    return "aten" if requested == "onednn" and not onednn_available() else requested


def route_linear_layers_through_onednn(module: nn.Module) -> nn.Module:
    """Every plain nn.Linear inside ``module`` becomes a OneDnnLinear, in place: the same
    parameters, already initialised, so the weights a seed draws do not depend on the backend."""
    if not onednn_available():
        raise ConfigError("linear_backend 'onednn' needs torch built with oneDNN (here "
                          "torch.backends.mkldnn.is_available() is False, or it lacks torch.ops.mkldnn._linear_pointwise); "
                          "use linear_backend 'aten'")
    for layer in module.modules():
        if type(layer) is nn.Linear:
            layer.__class__ = OneDnnLinear
    return module
