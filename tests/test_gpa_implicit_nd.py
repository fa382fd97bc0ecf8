"""The implicit GPA backward for points of any dimension (procrustes/gpa_implicit_nd.py,
docs/derivations.md section 7): gradcheck and finite differences of the converged forward,
the unrolled derivative converging to it, the 3-D mode's gradients when run on 3-D points,
weights and masks, center=False, NaN isolation, unconverged items and the refusals."""
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck

import procrustes
from procrustes import gpa_implicit as gi
from procrustes import gpa_implicit_nd as nd
from procrustes.polar_nd import skew_basis

F64 = torch.float64
TIGHT = dict(tol=1e-26, max_iter=3000)
OUTPUTS = ("aligned", "rotations", "translations", "mean")


def rotations(shape, D, gen):
    """Haar-random rotations in SO(D) (QR of a Gaussian with the signs fixed, then det +1)."""
    Q, Rq = torch.linalg.qr(torch.randn(*shape, D, D, dtype=F64, generator=gen))
    Q = Q * torch.diagonal(Rq, dim1=-2, dim2=-1).sign()[..., None, :]
    flip = torch.ones(D, dtype=F64)
    flip[0] = -1.0
    return torch.where(torch.linalg.det(Q)[..., None, None] < 0, Q * flip, Q)


def sequences(B, F, P, D, seed, *, deformation=0.3, weights="none"):
    """(S, w): B sequences of F deformed, rotated and translated copies of a random D-dim shape;
    w None, positive, or 0/1 masks with a quarter of the points missing (at least D + 1 kept)."""
    gen = torch.Generator().manual_seed(seed)
    shape = torch.randn(B, 1, P, D, dtype=F64, generator=gen)
    X = shape + deformation * torch.randn(B, F, P, D, dtype=F64, generator=gen)
    S = X @ rotations((B, F), D, gen).mT + torch.randn(B, F, 1, D, dtype=F64, generator=gen)
    w = None
    if weights == "positive":
        w = 0.1 + torch.rand(B, F, P, dtype=F64, generator=gen)
    elif weights == "zeros":
        score = torch.rand(B, F, P, dtype=F64, generator=gen)
        keep = score >= 0.25
        keep.scatter_(-1, score.topk(min(D + 1, P), dim=-1).indices, True)
        w = keep.to(F64)
    return S.contiguous(), w


def cotangents(shape, seed, keep=None):
    """Random cotangents of the four outputs; with ``keep``, zero at the masked aligned points."""
    B, F, P, D = shape
    gen = torch.Generator().manual_seed(seed)
    G = [torch.randn(*s, dtype=F64, generator=gen) for s in ((B, F, P, D), (B, F, D, D), (B, F, D), (B, P, D))]
    if keep is not None:
        G[0] = G[0] * keep[..., None]
    return G


def linear_loss(G):
    return lambda r: sum((getattr(r, name) * g).sum() for name, g in zip(OUTPUTS, G))


def implicit_grad(S, w, loss, **options):
    x = S.clone().requires_grad_()
    (grad,) = torch.autograd.grad(loss(procrustes.gpa(x, w, backward="implicit", **{**TIGHT, **options})), x)
    return grad


def central_differences(S, w, loss, indices, eps=1e-6, **options):
    flat = S.reshape(-1)
    out = []
    for k in indices:
        e = torch.zeros_like(flat)
        e[k] = eps
        f = lambda s: loss(procrustes.gpa(s.view_as(S), w, **{**TIGHT, **options}))  # noqa: E731
        out.append((f(flat + e) - f(flat - e)) / (2 * eps))
    return torch.stack(out)


@pytest.mark.parametrize("D", [2, 4])
@pytest.mark.parametrize("weights", ["none", "zeros"])
@pytest.mark.parametrize("center", [True, False])
def test_gradcheck_of_all_four_outputs(D, weights, center):
    S, w = sequences(1, 4, 6, D, seed=10 * D + (weights == "zeros") + 2 * center, weights=weights)

    def outputs(s):
        r = procrustes.gpa(s, w, center=center, backward="implicit", **TIGHT)
        return tuple(getattr(r, name) for name in OUTPUTS)

    assert gradcheck(outputs, (S.clone().requires_grad_(),), fast_mode=True, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("D, F, P, weights, center", [
    (2, 6, 5, "none", True), (2, 5, 7, "positive", False), (2, 1, 4, "none", True), (2, 2, 3, "zeros", True),
    (4, 4, 6, "none", True), (4, 3, 7, "positive", True), (5, 3, 7, "none", False),
])
def test_matches_finite_differences_of_the_converged_forward(D, F, P, weights, center):
    """Any loss of the four outputs, not only rotation-invariant ones: the solve is in the output
    gauge (frame 1 never rotated)."""
    S, w = sequences(2, F, P, D, seed=D * F * P, weights=weights)
    loss = linear_loss(cotangents(S.shape, seed=F + P))
    grad = implicit_grad(S, w, loss, center=center).reshape(-1)
    indices = list(range(0, grad.numel(), max(1, grad.numel() // 24)))
    fd = central_differences(S, w, loss, indices, center=center)
    assert (grad[indices] - fd).abs().max() <= 1e-6 * grad.norm()


@pytest.mark.parametrize("D, iterations", [(2, 150), (4, 400)])
@pytest.mark.parametrize("center", [True, False])
def test_the_unrolled_derivative_converges_to_it(D, iterations, center):
    S, w = sequences(2, 5, 6, D, seed=3 * D + center, weights="positive")
    loss = linear_loss(cotangents(S.shape, seed=D))
    implicit = implicit_grad(S, w, loss, center=center)
    x = S.clone().requires_grad_()
    (unrolled,) = torch.autograd.grad(
        loss(procrustes.gpa(x, w, center=center, backward="unroll", tol=0.0, max_iter=iterations)), x)
    assert (unrolled - implicit).abs().max() <= 1e-7 * implicit.abs().max()


@pytest.mark.parametrize("weights", ["none", "positive", "zeros"])
@pytest.mark.parametrize("center", [True, False])
def test_three_dimensional_points_give_the_3d_modes_gradient(weights, center):
    """The general code run on 3-D points is the 3-D mode in another basis of so(3): the same
    dL/dS as gpa_implicit's dense solve, for every output's cotangent."""
    S, w = sequences(3, 7, 6, 3, seed=11 + center, weights=weights)
    r = procrustes.gpa(S, w, center=center, **TIGHT)
    keep = None if w is None else w != 0
    G = cotangents(S.shape, seed=5, keep=keep)
    fixed = (w, r.aligned, r.rotations, r.translations, r.mean, *G)
    ours = nd.torch_backward(*fixed, center)
    theirs = gi.torch_backward(*fixed, center, "dense")
    assert (ours - theirs).abs().max() <= 1e-12 * theirs.abs().max()
    for k, name in enumerate(OUTPUTS):  # each output's cotangent alone
        only = [g if j == k else None for j, g in enumerate(G)]
        fixed = (w, r.aligned, r.rotations, r.translations, r.mean, *only)
        torch.testing.assert_close(nd.torch_backward(*fixed, center), gi.torch_backward(*fixed, center, "dense"),
                                   rtol=1e-11, atol=1e-12)


def test_the_system_is_the_3d_one_in_another_basis():
    """-A^T in the orthonormal skew basis is half the 3-D system in the cross-product basis,
    conjugated by the signed permutation between the bases (so the same shift, relatively)."""
    S, w = sequences(1, 5, 6, 3, seed=4, weights="positive")
    r = procrustes.gpa(S, w, **TIGHT)
    inv_W = 1 / w.sum(-2)
    ours = nd.negated_gauge_reduced_system(r.aligned, r.mean, w, inv_W, skew_basis(3, F64, S.device))
    theirs = gi.negated_gauge_reduced_system(r.aligned, r.mean, w, inv_W)
    # E_alpha = T[alpha] . [e]x / sqrt(2): the coordinates of each basis matrix's axial vector.
    E = skew_basis(3, F64, S.device)
    T = torch.stack([torch.stack((e[2, 1], e[0, 2], e[1, 0])) for e in E]) * 2 ** 0.5
    Q = torch.block_diag(*[T] * 4)
    torch.testing.assert_close(ours[0], 0.5 * Q @ theirs[0] @ Q.mT, rtol=1e-12, atol=1e-13)
    assert torch.linalg.eigvalsh(ours[0]).min() > 0  # positive definite at the fixed point


@pytest.mark.parametrize("D", [2, 4])
def test_masked_points_get_zero_gradient_even_when_nan(D):
    S, w = sequences(2, 5, 7, D, seed=20 + D, weights="zeros")
    keep = w != 0
    loss = linear_loss(cotangents(S.shape, seed=1, keep=keep))
    garbage = torch.where(keep[..., None], S, torch.full_like(S, 1e6))
    nan = torch.where(keep[..., None], S, torch.full_like(S, float("nan")))
    g_garbage, g_nan = implicit_grad(garbage, w, loss), implicit_grad(nan, w, loss)
    assert torch.isfinite(g_nan).all() and (g_nan[~keep] == 0).all()
    torch.testing.assert_close(g_nan, g_garbage, rtol=0, atol=0)
    indices = torch.nonzero(keep[..., None].expand_as(S).reshape(-1))[::9, 0].tolist()
    fd = central_differences(garbage, w, loss, indices)
    assert (g_garbage.reshape(-1)[indices] - fd).abs().max() <= 1e-6 * g_garbage.norm()


@pytest.mark.parametrize("D", [2, 4])
def test_used_masked_outputs_get_the_pose_gradient(D):
    """A loss that reads masked points' aligned outputs (finite coordinates) differentiates them
    as aligned = R x + t: checked against finite differences, masked coordinates included."""
    S, w = sequences(1, 4, 6, D, seed=30 + D, weights="zeros")
    keep = w != 0
    loss = linear_loss(cotangents(S.shape, seed=2))
    grad = implicit_grad(S, w, loss).reshape(-1)
    masked = torch.nonzero((~keep)[..., None].expand_as(S).reshape(-1))[:, 0].tolist()
    assert (grad[masked] != 0).all()
    indices = masked[:6] + [0, 5]
    fd = central_differences(S, w, loss, indices)
    assert (grad[indices] - fd).abs().max() <= 1e-6 * grad.norm()


@pytest.mark.parametrize("D", [2, 4])
def test_nan_in_one_sequence_reaches_no_other(D):
    S, _ = sequences(3, 6, 5, D, seed=40 + D)
    S[1, 2, 3, 0] = float("nan")
    G = cotangents(S.shape, seed=3)
    loss = lambda r: linear_loss([g[[0, 2]] for g in G])(r._replace(  # noqa: E731
        **{name: getattr(r, name)[[0, 2]] for name in OUTPUTS}))
    grad = implicit_grad(S, None, loss)
    clean = implicit_grad(S[[0, 2]], None, linear_loss([g[[0, 2]] for g in G]))
    torch.testing.assert_close(grad[[0, 2]], clean, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("D", [2, 4])
def test_unconverged_sequences_are_differentiated_where_they_stopped(D):
    """As in 3-D, an unconverged sequence gets the formula at the state it stopped in (finite),
    and changes no other sequence's gradient."""
    S, _ = sequences(2, 5, 6, D, seed=50 + D, deformation=1.0)
    G = cotangents(S.shape, seed=4)
    x = S.clone().requires_grad_()
    r = procrustes.gpa(x, backward="implicit", tol=1e-26, max_iter=2)
    assert not r.converged.any()
    (grad,) = torch.autograd.grad(linear_loss(G)(r), x)
    assert torch.isfinite(grad).all()
    fixed = (None, r.aligned.detach(), r.rotations.detach(), r.translations.detach(), r.mean.detach(), *G)
    if D == 2:  # the backward runs the compiled op there (csrc/core/gpa_implicit2d.h), where it is built
        torch.testing.assert_close(grad, gi.backward_vjp(*fixed, True), rtol=0, atol=0)
    torch.testing.assert_close(grad, nd.torch_backward(*fixed, True), rtol=0 if D != 2 else 1e-12,
                               atol=0 if D != 2 else 1e-14)
    alone = nd.torch_backward(None, *(t[:1] for t in fixed[1:5]), *(g[:1] for g in G), True)
    torch.testing.assert_close(grad[:1], alone, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("D", [2, 4])
@pytest.mark.parametrize("frame", ["zero", "collinear"])
def test_degenerate_frames_have_finite_gradients(D, frame):
    """An all-zero frame (any D) or a collinear one (D >= 3) leaves rotations undetermined: the
    shift gives the damped, finite gradient. A collinear frame in 2-D still fixes its rotation,
    so there the gradient is the exact one."""
    S, _ = sequences(1, 5, 6, D, seed=60 + D)
    direction = torch.zeros(D, dtype=F64)
    direction[:2] = torch.tensor([0.6, 0.8])
    S[0, 2] = 0.0 if frame == "zero" else torch.linspace(-1, 1, 6, dtype=F64)[:, None] * direction + 0.3
    loss = linear_loss(cotangents(S.shape, seed=6))
    grad = implicit_grad(S, None, loss)
    assert torch.isfinite(grad).all()
    if D == 2 and frame == "collinear":
        indices = list(range(0, grad.numel(), 3))
        fd = central_differences(S, None, loss, indices)
        assert (grad.reshape(-1)[indices] - fd).abs().max() <= 1e-6 * grad.norm()


def test_float32_and_magnitudes():
    """float32 gets the float64 gradient (rounded); coordinates of any float64 magnitude the
    unit-scale one (aligned is homogeneous of degree 1 in S, so its VJP is scale-free)."""
    S, w = sequences(2, 5, 6, 2, seed=70, weights="positive")
    G = cotangents(S.shape, seed=7)
    loss = lambda r: (r.aligned * G[0]).sum() + (r.rotations * G[1]).sum()  # noqa: E731
    reference = implicit_grad(S, w, loss)
    single = implicit_grad(S.float(), w.float(), loss, tol=1e-12)
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), reference, rtol=1e-4, atol=1e-4)
    for c in (1e-150, 1e150):  # R is scale-free: its VJP scales by 1/c
        x = (S * c).requires_grad_()
        r = procrustes.gpa(x, w, backward="implicit", **TIGHT)
        (grad,) = torch.autograd.grad((r.aligned * G[0]).sum() + c * (r.rotations * G[1]).sum(), x)
        torch.testing.assert_close(grad, reference, rtol=1e-9, atol=1e-9)


def test_refusals():
    S, w = sequences(1, 4, 5, 2, seed=80, weights="positive")
    x = S.clone().requires_grad_()
    (grad,) = torch.autograd.grad(procrustes.gpa(x, backward="implicit").aligned.pow(3).sum(), x,
                                  create_graph=True)
    with pytest.raises(RuntimeError, match="'implicit' does not support double backward"):
        grad.square().sum().backward()
    with pytest.raises(ValueError, match="'implicit'.*supports scale=False only"):
        procrustes.gpa(x, backward="implicit", scale=True)
    with pytest.raises(ValueError, match="gives weights no gradient"):
        procrustes.gpa(x, w.clone().requires_grad_(), backward="implicit")
    for backward in ("prn", "prn_vjp"):
        with pytest.raises(NotImplementedError, match=f"backward='{backward}' is derived for 3-D points only; "
                                                      "for D=2 use one of one_step, unroll, implicit"):
            procrustes.gpa(x, backward=backward)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([2, 2, 4]), st.integers(2, 7), st.integers(0, 4),
       st.sampled_from(["none", "positive", "zeros"]), st.booleans())
def test_directional_derivative_of_random_sequences(seed, D, F, extra_points, weights, center):
    """For random sequences the implicit gradient's projection on a random direction is the
    central difference of the converged forward along it."""
    S, w = sequences(1, F, D + 1 + extra_points, D, seed=seed, deformation=0.5, weights=weights)
    loss = linear_loss(cotangents(S.shape, seed=seed + 1))
    grad = implicit_grad(S, w, loss, center=center)
    direction = torch.randn(S.shape, dtype=F64, generator=torch.Generator().manual_seed(seed + 2))
    eps = 1e-6
    f = lambda s: loss(procrustes.gpa(s, w, center=center, **TIGHT))  # noqa: E731
    fd = (f(S + eps * direction) - f(S - eps * direction)) / (2 * eps)
    assert abs((grad * direction).sum() - fd) <= 1e-6 * grad.norm() * direction.norm()
