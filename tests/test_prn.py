"""The PRN gradient: dense (as published) and VJP forms against each other, against the
implicit mode and against finite differences."""
import pytest
import torch

import procrustes
from procrustes import prn
from test_gpa import TIGHT, _central_differences, _nuclear, sequences


def _pairwise(aligned):
    pts = aligned.flatten(-3, -2)
    return torch.cdist(pts, pts).sum()


@pytest.mark.parametrize("loss", [_nuclear, _pairwise], ids=["nuclear", "pairwise"])
def test_dense_vjp_and_implicit_agree(loss):
    """Same derivative: PRN's sum-of-omegas gauge and the implicit mode's omega_1 = 0 gauge
    agree on losses invariant to a global rotation."""
    S = sequences(30, B=2, F=6, P=7)
    grads = {}
    for mode in ("implicit", "prn", "prn_vjp"):
        x = S.clone().requires_grad_()
        (grads[mode],) = torch.autograd.grad(loss(procrustes.gpa(x, backward=mode, **TIGHT).aligned), x)
    for mode in ("prn", "prn_vjp"):
        assert (grads[mode] - grads["implicit"]).norm() <= 1e-8 * grads["implicit"].norm()


def test_prn_matches_finite_differences():
    S = sequences(31, B=1, F=5, P=6)
    x = S.clone().requires_grad_()
    (grad,) = torch.autograd.grad(_nuclear(procrustes.gpa(x, backward="prn", **TIGHT).aligned), x)
    idx, fd = _central_differences(lambda s: _nuclear(procrustes.gpa(s, **TIGHT).aligned), S)
    assert (grad.reshape(-1)[idx] - fd).norm() <= 1e-6 * fd.norm()


def test_dense_jacobian_shape_and_vjp_identity():
    S = sequences(32, B=1, F=4, P=5)
    result = procrustes.gpa(S, **TIGHT)
    a, R = result.aligned[0], result.rotations[0]
    J = prn.prn_dense_jacobian(a, R)
    assert J.shape == (3 * 5 * 4, 3 * 5 * 4)
    v = torch.randn(1, 4, 5, 3, dtype=torch.float64)
    torch.testing.assert_close((v.reshape(1, -1) @ J).reshape(1, 4, 5, 3), prn.prn_vjp(result.aligned, result.rotations, v),
                               atol=1e-10, rtol=1e-10)
    A, B = prn.prn_matrices(a)
    assert A.shape == (3 * 4 + 3, 3 * 4) and B.shape == (3 * 4 + 3, 3 * 5 * 4)


def test_layer_with_prn_float32_batch():
    S = sequences(33, B=3, F=8, P=9).float().reshape(3, 8, 9, 3)
    for mode in ("prn", "prn_vjp"):
        x = S.clone().requires_grad_()
        layer = procrustes.GPALayer(backward=mode)
        (g,) = torch.autograd.grad(_nuclear(layer(x)), x)
        assert g.dtype == torch.float32 and torch.isfinite(g).all()


def test_prn_outputs_other_than_aligned_are_constants():
    x = sequences(34, B=1, F=4, P=5).requires_grad_()
    result = procrustes.gpa(x, backward="prn")
    assert result.aligned.requires_grad and not result.rotations.requires_grad and not result.mean.requires_grad


def test_prn_rejects_weights_and_scale():
    S = sequences(35, B=1, F=4, P=5)
    with pytest.raises(ValueError, match="PRN.*neither weights nor scale"):
        procrustes.gpa(S, torch.ones(1, 4, 5, dtype=torch.float64), backward="prn")
    with pytest.raises(ValueError, match="PRN.*neither weights nor scale"):
        procrustes.GPALayer(backward="prn_vjp", scale=True)
