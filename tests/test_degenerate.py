"""Named degenerate families: each must give a valid rotation and finite gradients.

A generic SVD backward divides by sigma_i^2 - sigma_j^2 and is NaN on most of these; the
library's backward divides by damped sigma'_i + sigma'_j (docs/derivations.md)."""
import pytest
import torch

import procrustes
from procrustes.testing import MATRIX_FAMILIES, POINT_FAMILIES, orthonormality_error

# The families (inputs and the rank / determinant each guarantees) are defined in
# procrustes.testing and checked against those promises in test_testing_helpers.py.


def _check_rotation(R, allow_reflection=False):
    assert torch.isfinite(R).all()
    assert orthonormality_error(R).max() < 1e-6
    det = torch.linalg.det(R.double())
    assert (det.abs() - 1).abs().max() < 1e-6
    if not allow_reflection:
        assert (det - 1).abs().max() < 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("allow_reflection", [False, True])
@pytest.mark.parametrize("name", sorted(MATRIX_FAMILIES))
def test_special_procrustes_family(name, allow_reflection, dtype):
    M = MATRIX_FAMILIES[name](dtype).requires_grad_()
    R = procrustes.special_procrustes(M, allow_reflection=allow_reflection)
    _check_rotation(R, allow_reflection)
    G = torch.randn(3, 3, dtype=dtype, generator=torch.Generator().manual_seed(1))
    (grad,) = torch.autograd.grad(R, M, G, create_graph=True)
    assert torch.isfinite(grad).all()
    (gg,) = torch.autograd.grad(grad.square().sum(), M)
    assert torch.isfinite(gg).all()


def test_zero_matrix_maps_to_identity_with_zero_gradient():
    M = torch.zeros(3, 3, dtype=torch.float64, requires_grad=True)
    R = procrustes.special_procrustes(M)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64))
    (grad,) = torch.autograd.grad(R.sum(), M)
    assert (grad == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [False, True])
@pytest.mark.parametrize("allow_reflection", [False, True])
@pytest.mark.parametrize("name", sorted(POINT_FAMILIES))
def test_kabsch_family(name, scale, allow_reflection, dtype):
    X, Y, w = POINT_FAMILIES[name](dtype)  # w: None, or one_point_weighted's one-hot weights
    X, Y = X.clone().requires_grad_(), Y.clone().requires_grad_()
    if w is not None:
        w.requires_grad_()
    R, t, s = procrustes.kabsch(X, Y, w, scale=scale, allow_reflection=allow_reflection)
    _check_rotation(R, allow_reflection)
    assert torch.isfinite(t).all() and torch.isfinite(s).all()
    loss = (R * torch.arange(9.0, dtype=dtype).reshape(3, 3)).sum() + t.sum() + s.sum()
    inputs = (X, Y) if w is None else (X, Y, w)
    grads = torch.autograd.grad(loss, inputs, create_graph=True)
    for g in grads:
        assert torch.isfinite(g).all()
    second = torch.autograd.grad(sum(g.square().sum() for g in grads), inputs, allow_unused=True)
    for g in second:
        assert g is None or torch.isfinite(g).all()


def test_identical_sets_recover_identity():
    X, Y, _ = POINT_FAMILIES["identical_cube"]()
    R, t, s = procrustes.kabsch(X, Y, scale=True)
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(t, torch.zeros(3, dtype=torch.float64), atol=1e-12, rtol=0)
    torch.testing.assert_close(s, torch.tensor(1.0, dtype=torch.float64))


def test_mirror_image_gets_best_proper_rotation_or_the_reflection():
    X, Y, _ = POINT_FAMILIES["mirror_image"]()
    proper = procrustes.kabsch(X, Y).rotation
    reflect = procrustes.kabsch(X, Y, allow_reflection=True).rotation
    torch.testing.assert_close(reflect, torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)))
    # proper: flips the axis with the smallest extent (x, extent 1) together with z
    torch.testing.assert_close(proper, torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=torch.float64)))
