"""The oneDNN route of the network's linear layers (models/onednn_linear.py) against nn.Linear,
its plain-PyTorch reference."""
from dataclasses import replace

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from nrsfm_models.config import TrainConfig
from nrsfm_models.errors import ConfigError
from nrsfm_models.models import NRSfMNet
from nrsfm_models.experiments import finished_run
from nrsfm_models.models import onednn_linear
from nrsfm_models.models.onednn_linear import OneDnnLinear, onednn_available, route_linear_layers_through_onednn
from nrsfm_models.training import load_run, train

from helpers import needs_onednn


def _pair(in_features, out_features, bias, seed=0):
    torch.manual_seed(seed)
    plain = nn.Linear(in_features, out_features, bias=bias)
    routed = route_linear_layers_through_onednn(nn.Sequential(nn.Linear(in_features, out_features, bias=bias)))[0]
    routed.load_state_dict(plain.state_dict())
    return plain, routed


def _made_by_the_route(y: torch.Tensor) -> bool:
    """Whether y came out of the route's autograd Function (under the reshapes back to x's shape)."""
    node = y.grad_fn
    while node is not None and type(node).__name__.startswith(("View", "Reshape", "UnsafeView")):
        node = node.next_functions[0][0]
    return node is not None and type(node).__name__ == "_LinearFunctionBackward"


def _forward_backward(layer, x, grad):
    x = x.detach().clone().requires_grad_()
    y = layer(x)
    y.backward(grad)
    grads = [x.grad] + [p.grad for p in layer.parameters()]
    for p in layer.parameters():
        p.grad = None
    return [y.detach()] + grads


@needs_onednn
@settings(max_examples=25, deadline=None)
@given(rows=st.lists(st.integers(1, 9), min_size=1, max_size=3), in_features=st.integers(1, 70),
       out_features=st.integers(1, 70), bias=st.booleans(), seed=st.integers(0, 2**16))
def test_the_route_computes_nn_linear_to_float32_rounding(rows, in_features, out_features, bias, seed):
    plain, routed = _pair(in_features, out_features, bias, seed)
    assert type(routed) is OneDnnLinear
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(*rows, in_features, generator=generator)
    grad = torch.randn(*rows, out_features, generator=generator)
    # a transposed (non-contiguous) input takes the same route
    x_t = torch.randn(in_features, *rows, generator=generator).movedim(0, -1)
    assert _made_by_the_route(routed(x)) and not _made_by_the_route(plain(x))
    for inp in (x, x_t):
        for ours, reference in zip(_forward_backward(routed, inp, grad), _forward_backward(plain, inp, grad)):
            assert ours.shape == reference.shape
            torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-5 * (1 + reference.abs().max().item()))


@needs_onednn
def test_only_what_needs_a_gradient_gets_one(monkeypatch):
    plain, routed = _pair(6, 4, True)
    products = []
    real_product = onednn_linear._product
    monkeypatch.setattr(onednn_linear, "_product", lambda *args: products.append(args) or real_product(*args))
    routed.weight.requires_grad_(False)
    plain.weight.requires_grad_(False)
    x = torch.randn(3, 6)  # the input needs none either: only the bias learns
    routed(x).sum().backward()
    plain(x).sum().backward()
    assert len(products) == 1  # the forward only: neither dL/dx nor dL/dW is computed
    assert routed.weight.grad is None
    torch.testing.assert_close(routed.bias.grad, plain.bias.grad)
    products.clear()
    routed(x.requires_grad_()).sum().backward()
    assert len(products) == 2  # the forward and dL/dx, not dL/dW


@needs_onednn
def test_the_route_repeats_bit_for_bit():
    _, routed = _pair(256, 128, True)
    x, grad = torch.randn(512, 256), torch.randn(512, 128)
    first, second = _forward_backward(routed, x, grad), _forward_backward(routed, x, grad)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


@needs_onednn
def test_float64_takes_nn_linears_own_path_so_gradcheck_and_gradgradcheck_hold():
    plain, routed = _pair(5, 3, True)
    routed.double()
    plain.double()
    x = torch.randn(4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.equal(routed(x), plain(x))
    assert torch.autograd.gradcheck(routed, (x,))
    assert torch.autograd.gradgradcheck(routed, (x,))


@needs_onednn
def test_a_double_backward_through_the_route_raises_instead_of_running_wrong():
    _, routed = _pair(5, 3, True)
    x = torch.randn(4, 5, requires_grad=True)
    (g,) = torch.autograd.grad(routed(x).square().sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        g.sum().backward()


@needs_onednn
def test_the_network_with_either_backend_starts_from_the_same_weights():
    torch.manual_seed(3)
    aten = NRSfMNet(11, width=64)
    torch.manual_seed(3)
    routed = NRSfMNet(11, width=64, linear_backend="onednn")
    a, b = aten.state_dict(), routed.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    linear = [m for m in routed.modules() if isinstance(m, nn.Linear)]
    assert linear and all(type(m) is OneDnnLinear for m in linear)
    assert not any(type(m) is OneDnnLinear for m in aten.modules())
    W, mask = torch.randn(2, 8, 11, 2), torch.ones(2, 8, 11)
    aten.eval(), routed.eval()
    with torch.no_grad():
        torch.testing.assert_close(routed(W, mask)["camera_shape"], aten(W, mask)["camera_shape"], rtol=1e-4, atol=1e-5)


def test_the_backend_is_checked_by_name():
    with pytest.raises(ConfigError, match=r"linear_backend must be one of \('aten', 'onednn'\) \(got 'mkl'\)"):
        TrainConfig(linear_backend="mkl")
    with pytest.raises(ValueError, match=r"NRSfMNet: linear_backend must be one of \('aten', 'onednn'\); got 'mkl'"):
        NRSfMNet(5, width=16, linear_backend="mkl")


def test_without_onednn_a_run_trains_and_evaluates_as_aten_and_says_so(tmp_path, monkeypatch):
    cfg = TrainConfig(sequence="akhter_yoga", steps=2, batch=2, width=16, plots=False, out_dir=str(tmp_path / "run"))
    assert cfg.linear_backend == "onednn"  # the default: a torch without oneDNN must still train it
    if onednn_available():
        train(cfg, progress=False)
    monkeypatch.setattr(onednn_linear, "onednn_available", lambda: False)
    with pytest.raises(ConfigError, match="needs torch built with oneDNN.*use linear_backend 'aten'"):
        NRSfMNet(5, width=16, linear_backend="onednn")  # asked for by name, the layer itself refuses
    with pytest.warns(UserWarning, match="linear_backend 'onednn', which this torch lacks; training with 'aten'"):
        train(replace(cfg, out_dir=str(tmp_path / "here")), progress=False)
    saved, model = load_run(tmp_path / "here")
    assert saved.linear_backend == "aten"  # the record says what it trained with
    assert not any(type(m) is OneDnnLinear for m in model.modules())
    # and a fixed experiment asking for the default again reads that run back instead of retraining it
    assert finished_run(replace(cfg, out_dir=str(tmp_path / "here"))) is not None
    assert finished_run(replace(cfg, out_dir=str(tmp_path / "here"), seed=1)) is None
    if (tmp_path / "run").is_dir():  # trained above with oneDNN
        with pytest.warns(UserWarning, match="linear_backend 'onednn', which this torch lacks; evaluating with 'aten'"):
            saved, model = load_run(tmp_path / "run")
        assert saved.linear_backend == "onednn"  # the run's record is unchanged
        assert not any(type(m) is OneDnnLinear for m in model.modules())


@needs_onednn
def test_under_cpu_autocast_the_layer_casts_as_nn_linear_does():
    plain, routed = _pair(6, 4, True)
    x = torch.randn(3, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ours, reference = routed(x), plain(x)
    assert ours.dtype == reference.dtype == torch.bfloat16 and not _made_by_the_route(ours)
    assert torch.equal(ours, reference)
