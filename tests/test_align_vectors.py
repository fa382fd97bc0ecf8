"""align_vectors: scipy (plain and primary-vector cases) and roma parity, one pair and parallel
pairs, masks, NaN isolation, broadcasting, dtypes, reflections, gradients, errors."""
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import procrustes
from procrustes.testing import check_gradients, orthonormality_error, random_rotations
from procrustes.vectors import VectorAlignment, align_vectors

F64 = torch.float64
INF = float("inf")


def scipy_align(a, b, w=None):
    """scipy's rotation of OUR problem (a onto b): its argument order is the other way round."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "not uniquely or poorly defined"
        rot, rssd = Rotation.align_vectors(b.numpy(), a.numpy(), weights=None if w is None else w.numpy())
    return torch.from_numpy(rot.as_matrix()), float(rssd)


def problem(seed, P, noise, B=(), dtype=F64):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(*B, P, 3, dtype=F64, generator=g)
    R = random_rotations(B, generator=g)
    b = a @ R.mT + noise * torch.randn(*B, P, 3, dtype=F64, generator=g)
    w = torch.rand(*B, P, dtype=F64, generator=g) + 0.1
    return a.to(dtype), b.to(dtype), w.to(dtype), R


def assert_same_rssd(rssd, ref, a, b, w):
    """rssd agreement on the squares: scipy takes the square root of a difference of sums
    (sqrt of rounding, ~6e-8, for an exact fit), we sum the squared residuals."""
    w = torch.ones(a.shape[:-1], dtype=a.dtype) if w is None else torch.where(torch.isinf(w), 0.0, w)
    scale = (w * (a.square().sum(-1) + b.square().sum(-1))).sum().item()
    assert abs(rssd.item() ** 2 - ref**2) <= 1e-13 * (1 + scale), (rssd.item(), ref)


def constrained_reference(a, b, w, k):
    """The primary-pair rotation by the textbook route, independently of the library: any
    rotation R0 taking n_a to n_b (two reflections), then the turn about n_b maximising
    sum_p w_p b_p . R_theta R0 a_p, theta = atan2(S, C) (docs/rotations.md, section 2)."""
    a, b, w = a.numpy(), b.numpy(), w.numpy()
    n_a, n_b = a[k] / np.linalg.norm(a[k]), b[k] / np.linalg.norm(b[k])
    eye = np.eye(3)
    u = n_a - n_b
    if np.linalg.norm(u) == 0:
        R0 = eye
    else:
        u = u / np.linalg.norm(u)
        v = np.cross(n_b, eye[np.argmin(np.abs(n_b))])
        v = v / np.linalg.norm(v)
        R0 = (eye - 2 * np.outer(v, v)) @ (eye - 2 * np.outer(u, u))
    C = S = 0.0
    for p in range(len(a)):
        if p == k:
            continue
        c = R0 @ a[p]
        C += w[p] * (b[p] @ c - (n_b @ b[p]) * (n_b @ c))
        S += w[p] * n_b @ np.cross(c, b[p])
    theta = np.arctan2(S, C)
    K = np.array([[0, -n_b[2], n_b[1]], [n_b[2], 0, -n_b[0]], [-n_b[1], n_b[0], 0]])
    R_theta = np.cos(theta) * eye + np.sin(theta) * K + (1 - np.cos(theta)) * np.outer(n_b, n_b)
    return torch.from_numpy(R_theta @ R0)


def is_rotation(R, tol=1e-12):
    return bool(orthonormality_error(R).max() < tol and ((torch.linalg.det(R) - 1).abs() < tol).all())


cases = st.tuples(st.integers(0, 2**31 - 1), st.integers(2, 8), st.sampled_from([0.0, 0.1, 1.0, 5.0]), st.booleans())


@given(cases)
def test_matches_scipy(case):
    seed, P, noise, use_weights = case
    a, b, w, _ = problem(seed, P, noise)
    w = w if use_weights else None
    out = align_vectors(a, b, w)
    assert isinstance(out, VectorAlignment)
    R_ref, rssd_ref = scipy_align(a, b, w)
    # Two or more random pairs determine the rotation; the worst draws are mildly conditioned.
    torch.testing.assert_close(out.rotation, R_ref, atol=1e-9, rtol=0)
    assert_same_rssd(out.rssd, rssd_ref, a, b, w)
    # scipy's own argument order gives the transpose.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        other = Rotation.align_vectors(a.numpy(), b.numpy(), weights=None if w is None else w.numpy())[0]
    torch.testing.assert_close(out.rotation.mT, torch.from_numpy(other.as_matrix()), atol=1e-9, rtol=0)


primary_cases = st.tuples(st.integers(0, 2**31 - 1), st.integers(1, 7), st.sampled_from([0.0, 0.3, 2.0]),
                          st.booleans())


@given(primary_cases)
def test_primary_vector_matches_scipy(case):
    seed, P, noise, antiparallel = case
    a, b, w, _ = problem(seed, P, noise)
    k = seed % P
    if antiparallel:  # the primary pair points opposite ways: a half turn is needed
        b[k] = -a[k] * 1.7
    w[k] = INF
    out = align_vectors(a, b, w)
    assert is_rotation(out.rotation)
    # The primary directions are aligned exactly, whatever the other pairs say.
    n_a, n_b = a[k] / a[k].norm(), b[k] / b[k].norm()
    torch.testing.assert_close(out.rotation @ n_a, n_b, atol=1e-13, rtol=0)
    if P >= 2:  # with secondary pairs the rotation about the axis is determined
        torch.testing.assert_close(out.rotation, constrained_reference(a, b, w, k), atol=1e-9, rtol=0)
        if not antiparallel:
            # scipy 1.17 misses the primary when b_k = -c a_k with c != 1 (and loses digits when
            # nearly antiparallel); test_scipy_antiparallel_primary shows it.
            R_ref, rssd_ref = scipy_align(a, b, w)
            torch.testing.assert_close(out.rotation, R_ref, atol=1e-9, rtol=0)
            assert_same_rssd(out.rssd, rssd_ref, a, b, w)
    else:  # scipy's rssd leaves the primary pair out: 0 here even for different lengths
        assert out.rssd.item() == 0.0


def test_scipy_antiparallel_primary():
    # Exactly opposite primary vectors of equal length: scipy's half-turn branch agrees with us.
    a, b, w, _ = problem(21, 4, 0.3)
    b[0], w[0] = -a[0], INF
    out = align_vectors(a, b, w)
    torch.testing.assert_close(out.rotation, scipy_align(a, b, w)[0], atol=1e-12, rtol=0)
    # Of different lengths, where a_0 x b_0 rounds to exactly 0, scipy 1.17.1's rotation can miss
    # the primary (by 0.07 for a = N(0, 1) draws of numpy's default_rng(0), b_0 = -1.7 a_0);
    # ours maps a_0's direction onto b_0's and is the constrained optimum.
    b[0] = -1.7 * a[0]
    out = align_vectors(a, b, w)
    n_a, n_b = a[0] / a[0].norm(), b[0] / b[0].norm()
    torch.testing.assert_close(out.rotation @ n_a, n_b, atol=1e-14, rtol=0)
    torch.testing.assert_close(out.rotation, constrained_reference(a, b, w, 0), atol=1e-12, rtol=0)


def test_scipy_docstring_examples():
    # scipy's two primary-vector examples, in our argument order (its b onto its a).
    a = torch.tensor([[0.0, 1, 0], [0, 1, 1]], dtype=F64)
    w = torch.tensor([INF, 1.0], dtype=F64)
    expected = torch.tensor([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=F64)
    for b in (torch.tensor([[1.0, 0, 0], [1, 1, 0]], dtype=F64), torch.tensor([[1.0, 0, 0], [1, 2, 0]], dtype=F64)):
        out = align_vectors(b, a, w)
        torch.testing.assert_close(out.rotation, expected, atol=1e-15, rtol=0)
        torch.testing.assert_close(out.rotation, scipy_align(b, a, w)[0], atol=1e-15, rtol=0)
    # The plain example: rssd 0.1 * sqrt(2).
    a = torch.tensor([[0.0, 1, 0], [0, 1, 1], [0, 1, 1]], dtype=F64)
    b = torch.tensor([[1.0, 0, 0], [1, 1.1, 0], [1, 0.9, 0]], dtype=F64)
    out = align_vectors(b, a)
    torch.testing.assert_close(out.rotation, expected, atol=1e-15, rtol=0)
    assert abs(out.rssd.item() - 0.1 * 2**0.5) < 1e-15


def test_matches_roma():
    roma = pytest.importorskip("roma")
    # roma.rigid_vectors_registration(x, y) maps x onto y, as we do.
    a, b, w, _ = problem(1, 6, 0.5, B=(20,))
    torch.testing.assert_close(align_vectors(a, b, w).rotation, roma.rigid_vectors_registration(a, b, w),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(align_vectors(a, b).rotation, roma.rigid_vectors_registration(a, b),
                               atol=1e-12, rtol=0)


def test_exact_recovery_and_rssd_zero_gradient():
    a, _, w, R = problem(2, 5, 0.0, B=(4,))
    b = (a @ R.mT).requires_grad_()
    out = align_vectors(a, b, w)
    torch.testing.assert_close(out.rotation, R, atol=1e-14, rtol=0)
    assert out.rssd.max() < 1e-14
    (g,) = torch.autograd.grad(out.rssd.sum(), b)  # sqrt at 0: the derivative is taken as 0
    assert torch.isfinite(g).all()


vectors = st.tuples(*[st.floats(-10, 10, allow_nan=False, width=64)] * 3).filter(
    lambda v: sum(c * c for c in v) > 1e-4
)


@given(st.lists(st.tuples(vectors, vectors), min_size=1, max_size=6))
def test_one_pair_is_aligned_exactly(pairs):
    # One pair leaves the turn about b free: any valid rotation, but it must align the pair.
    a = torch.tensor([p[0] for p in pairs], dtype=F64)[:, None, :].requires_grad_()
    b = torch.tensor([p[1] for p in pairs], dtype=F64)[:, None, :].requires_grad_()
    out = align_vectors(a, b)
    # special_procrustes of a rank-one M with zero entries (e.g. a = (0, 0, 1), b = (0, 1, 6e-5))
    # is orthonormal to about 1e-10 only, not to rounding; well within the library's 1e-6.
    assert is_rotation(out.rotation, tol=1e-9)
    n_a = a[:, 0] / a[:, 0].norm(dim=-1, keepdim=True)
    n_b = b[:, 0] / b[:, 0].norm(dim=-1, keepdim=True)
    torch.testing.assert_close((out.rotation @ n_a[..., None])[..., 0], n_b, atol=1e-9, rtol=0)
    torch.testing.assert_close(out.rssd, (a[:, 0].norm(dim=-1) - b[:, 0].norm(dim=-1)).abs(), atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(align_vectors(a, b).rotation, out.rotation, atol=0, rtol=0)  # deterministic
    ga, gb = torch.autograd.grad(out.rotation.sum() + out.rssd.sum(), (a, b))
    assert torch.isfinite(ga).all() and torch.isfinite(gb).all()


def test_special_single_pairs_and_parallel_sets():
    e = torch.eye(3, dtype=F64)
    a = torch.stack((e[0], e[0], e[0], torch.tensor([1.0, 2, 3], dtype=F64)))[:, None]
    b = torch.stack((e[0], -e[0], e[1] * 3, -torch.tensor([1.0, 2, 3], dtype=F64)))[:, None]
    out = align_vectors(a, b)
    assert is_rotation(out.rotation)
    n_b = b[:, 0] / b[:, 0].norm(dim=-1, keepdim=True)
    n_a = a[:, 0] / a[:, 0].norm(dim=-1, keepdim=True)
    torch.testing.assert_close((out.rotation @ n_a[..., None])[..., 0], n_b, atol=1e-15, rtol=0)
    # Parallel pairs (all a along n, all b along m) are the one-pair problem again.
    n, m = torch.tensor([1.0, -2, 0.5], dtype=F64), torch.tensor([0.3, 0.1, -1.0], dtype=F64)
    c = torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=F64)[:, None]
    out = align_vectors(c * n, c * m)
    assert is_rotation(out.rotation)
    torch.testing.assert_close(out.rotation @ (n / n.norm()), m / m.norm(), atol=1e-14, rtol=0)


def test_two_non_parallel_pairs_determine_the_rotation():
    R = random_rotations(50, seed=3)
    a = torch.randn(50, 2, 3, dtype=F64, generator=torch.Generator().manual_seed(4))
    out = align_vectors(a, a @ R.mT)
    torch.testing.assert_close(out.rotation, R, atol=1e-12, rtol=0)


def test_zero_weights_are_masks_even_with_nan():
    a, b, w, _ = problem(5, 7, 0.4, B=(3,))
    w[:, [1, 4]] = 0.0
    garbage_a, garbage_b = a.clone(), b.clone()
    garbage_a[0, 1], garbage_b[0, 4] = float("nan"), float("inf")
    garbage_a[1, 4], garbage_b[2, 1] = -float("inf"), float("nan")
    keep = [0, 2, 3, 5, 6]
    deleted = align_vectors(a[:, keep], b[:, keep], w[:, keep])
    for prim in (False, True):
        ww = w.clone()
        if prim:
            ww[:, 2] = INF
            deleted = align_vectors(a[:, keep], b[:, keep], ww[:, keep])
        A, B, W = (t.clone().requires_grad_() for t in (garbage_a, garbage_b, ww))
        out = align_vectors(A, B, W)
        torch.testing.assert_close(out.rotation, deleted.rotation, atol=1e-14, rtol=0)
        torch.testing.assert_close(out.rssd, deleted.rssd, atol=1e-14, rtol=0)
        ga, gb, gw = torch.autograd.grad(out.rotation.sum() + out.rssd.sum(), (A, B, W))
        for g in (ga, gb, gw):
            assert torch.isfinite(g).all()
        assert (ga[:, [1, 4]] == 0).all() and (gb[:, [1, 4]] == 0).all() and (gw[:, [1, 4]] == 0).all()
        if prim:
            assert (gw[:, 2] == 0).all()  # the infinite weight is not a variable either


def test_all_weights_zero_is_the_identity():
    a, b, _, _ = problem(6, 4, 0.1)
    A, B = a.clone().requires_grad_(), b.clone().requires_grad_()
    W = torch.zeros(4, dtype=F64, requires_grad=True)
    out = align_vectors(A, B, W)
    assert torch.equal(out.rotation, torch.eye(3, dtype=F64)) and out.rssd.item() == 0.0
    grads = torch.autograd.grad(out.rotation.sum() + out.rssd, (A, B, W))
    assert all((g == 0).all() for g in grads)


def test_nan_isolation_between_items_and_mixed_primary_batches():
    a, b, w, _ = problem(7, 5, 0.3, B=(4,))
    w[0, 3] = INF  # item 0 has a primary pair, item 2 another, items 1 and 3 none
    w[2, 0] = INF
    a_bad = a.clone()
    a_bad[3, 2, 1] = float("nan")
    out = align_vectors(a_bad, b, w)
    assert torch.isnan(out.rotation[3]).all() and torch.isnan(out.rssd[3])
    for i in range(3):
        solo = align_vectors(a[i], b[i], w[i])
        torch.testing.assert_close(out.rotation[i], solo.rotation, atol=1e-15, rtol=0)
        torch.testing.assert_close(out.rssd[i], solo.rssd, atol=1e-15, rtol=0)
    A = a_bad.clone().requires_grad_()
    r = align_vectors(A, b, w)
    (g,) = torch.autograd.grad(r.rotation[:3].sum() + r.rssd[:3].sum(), A)
    assert torch.isfinite(g[:3]).all()  # item 3 is NaN: its own gradient may be NaN (docs/api.md)


def test_broadcasting_batch_dims():
    a, b, w, _ = problem(8, 4, 0.2, B=(2, 3))
    out = align_vectors(a[0, 0], b, w[:1, :1])
    assert out.rotation.shape == (2, 3, 3, 3) and out.rssd.shape == (2, 3)
    ref = align_vectors(a[0, 0].expand(2, 3, 4, 3), b, w[:1, :1].expand(2, 3, 4))
    torch.testing.assert_close(out.rotation, ref.rotation, atol=0, rtol=0)
    torch.testing.assert_close(out.rssd, ref.rssd, atol=0, rtol=0)
    flat = align_vectors(a.reshape(6, 4, 3), b.reshape(6, 4, 3), w.reshape(6, 4))
    torch.testing.assert_close(align_vectors(a, b, w).rotation.reshape(6, 3, 3), flat.rotation, atol=0, rtol=0)
    assert align_vectors(torch.zeros(0, 2, 3), torch.zeros(0, 2, 3)).rotation.shape == (0, 3, 3)


def test_float32_and_half_precision():
    a, b, w, _ = problem(9, 10, 0.5, B=(200,))
    ref = align_vectors(a, b, w)
    out = align_vectors(a.float(), b.float(), w.float())
    assert out.rotation.dtype == torch.float32 and out.rssd.dtype == torch.float32
    assert (out.rotation.double() - ref.rotation).abs().max() < 2e-6
    assert ((out.rssd.double() - ref.rssd).abs() / ref.rssd).max() < 1e-5
    assert align_vectors(a.half(), b.half()).rotation.dtype == torch.float16
    assert align_vectors(a.float(), b, w).rotation.dtype == F64  # mixed dtypes promote


def test_allow_reflection():
    a, _, w, R = problem(10, 5, 0.0, B=(6,))
    b = -(a @ R.mT)  # a reflection of a rotation: det(best orthogonal) = -1
    out = align_vectors(a, b, w, allow_reflection=True)
    torch.testing.assert_close(out.rotation, -R, atol=1e-12, rtol=0)
    assert out.rssd.max() < 1e-12
    rot = align_vectors(a, b, w)
    assert is_rotation(rot.rotation) and (rot.rssd > out.rssd + 0.1).all()
    # With a primary pair the reflection keeps that pair's directions aligned.
    w[:, 0] = INF
    out = align_vectors(a, b, w, allow_reflection=True)
    n_a, n_b = a[:, 0] / a[:, 0].norm(dim=-1, keepdim=True), b[:, 0] / b[:, 0].norm(dim=-1, keepdim=True)
    torch.testing.assert_close((out.rotation @ n_a[..., None])[..., 0], n_b, atol=1e-13, rtol=0)
    torch.testing.assert_close(out.rotation, -R, atol=1e-12, rtol=0)


@pytest.mark.parametrize("mode", ["unweighted", "weighted", "primary"])
def test_gradcheck_and_gradgradcheck(mode):
    a, b, w, _ = problem(11, 4, 0.5, B=(2,))
    if mode == "unweighted":
        check_gradients(lambda a, b: tuple(align_vectors(a, b)),
                        (a.requires_grad_(), b.requires_grad_()), fast_mode=False)
        return

    def fn(a, b, w):
        if mode == "primary":
            w = torch.cat((w[:, :1], torch.full_like(w[:, :1], INF), w[:, 2:]), -1)
        return tuple(align_vectors(a, b, w))

    check_gradients(fn, (a.requires_grad_(), b.requires_grad_(), w.requires_grad_()), fast_mode=False)


@pytest.mark.parametrize("primary", [False, True])
def test_forward_mode_matches_finite_differences(primary):
    a, b, w, _ = problem(12, 5, 0.5, B=(3,))
    if primary:
        w[:, 1] = INF
    g = torch.Generator().manual_seed(13)
    va, vb = torch.randn(a.shape, dtype=F64, generator=g), torch.randn(b.shape, dtype=F64, generator=g)

    def fn(a, b):
        return tuple(align_vectors(a, b, w))

    _, (tR, ts) = torch.func.jvp(fn, (a, b), (va, vb))
    eps = 1e-6
    plus, minus = fn(a + eps * va, b + eps * vb), fn(a - eps * va, b - eps * vb)
    torch.testing.assert_close(tR, (plus[0] - minus[0]) / (2 * eps), atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(ts, (plus[1] - minus[1]) / (2 * eps), atol=1e-7, rtol=1e-6)


def test_vmap_without_weights():
    a, b, _, _ = problem(14, 4, 0.3, B=(5,))
    R = torch.func.vmap(lambda x, y: align_vectors(x, y).rotation)(a, b)
    torch.testing.assert_close(R, align_vectors(a, b).rotation, atol=1e-15, rtol=0)


def test_two_dimensions_match_roma():
    roma = pytest.importorskip("roma")
    g = torch.Generator().manual_seed(15)
    a = torch.randn(10, 4, 2, dtype=F64, generator=g)
    b = torch.randn(10, 4, 2, dtype=F64, generator=g)
    w = torch.rand(10, 4, dtype=F64, generator=g)
    out = align_vectors(a, b, w)
    torch.testing.assert_close(out.rotation, roma.rigid_vectors_registration(a, b, w), atol=1e-12, rtol=0)
    w[:, 0] = INF  # a primary pair fixes a 2-D rotation completely
    out = align_vectors(a, b, w)
    torch.testing.assert_close(out.rotation @ (a[:, 0] / a[:, 0].norm(dim=-1, keepdim=True))[..., None],
                               (b[:, 0] / b[:, 0].norm(dim=-1, keepdim=True))[..., None], atol=1e-13, rtol=0)


def test_bad_input():
    a = torch.randn(4, 3, dtype=F64)
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., P, D\).*got \(3,\)"):
        align_vectors(a[0], a[0])
    with pytest.raises(ValueError, match=r"same number of vectors P and dimension D.*P=4.*P=3"):
        align_vectors(a, a[:3])
    with pytest.raises(ValueError, match=r"same number of vectors P and dimension D"):
        align_vectors(a, a[:, :2])
    with pytest.raises(ValueError, match=r"at least 1 vector pair.*P=0"):
        align_vectors(a[:0], a[:0])
    with pytest.raises(ValueError, match=r"weights must have shape \(\.\.\., P\) with P=4; got \(3,\)"):
        align_vectors(a, a, torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match=r"batch \(leading\) dimensions do not broadcast"):
        align_vectors(a.expand(2, 4, 3), a.expand(3, 4, 3))
    with pytest.raises(ValueError, match=r"non-negative"):
        align_vectors(a, a, torch.tensor([1.0, -0.5, 1.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match=r"non-negative"):
        align_vectors(a, a, torch.tensor([1.0, -INF, 1.0, 1.0], dtype=F64))
    with pytest.raises(ValueError, match=r"at most one weight per item may be infinite"):
        align_vectors(a, a, torch.tensor([INF, 1.0, INF, 1.0], dtype=F64))
    z = a.clone()
    z[2] = 0.0
    with pytest.raises(ValueError, match=r"primary pair .* nonzero vectors"):
        align_vectors(z, a, torch.tensor([1.0, 1.0, INF, 1.0], dtype=F64))
    align_vectors(z, a, torch.tensor([1.0, 1.0, 1.0, INF], dtype=F64))  # a zero secondary is fine
    with pytest.raises(TypeError, match=r"align_vectors: b must be a floating-point tensor"):
        align_vectors(a, a.long())
    with pytest.raises(TypeError, match=r"weights must be a floating-point tensor"):
        align_vectors(a, a, torch.ones(4, dtype=torch.int32))
    with pytest.raises(TypeError, match=r"a must be a torch.Tensor; got ndarray"):
        align_vectors(np.zeros((4, 3)), a)
