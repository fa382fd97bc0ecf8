"""rotation_to_quaternion / quaternion_to_rotation: scipy and roma parity, conventions, the
canonical sign, 180-degree and near-identity rotations, dtypes, batches, gradients, errors."""
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from procrustes.quaternion import quaternion_to_rotation, rotation_to_quaternion
from procrustes.testing import check_gradients, random_rotations

F64 = torch.float64


def scipy_quat(R, **kw):
    return torch.from_numpy(Rotation.from_matrix(R.numpy()).as_quat(**kw))


def axis_angle_quaternion(axis, angle):
    """(x, y, z, w) of the rotation by angle about axis, straight from the definition."""
    axis = axis / axis.norm(dim=-1, keepdim=True)
    half = angle / 2
    return torch.cat((torch.sin(half)[..., None] * axis, torch.cos(half)[..., None]), -1)


def assert_same_up_to_sign(q, p, atol):
    err = torch.minimum((q - p).abs().amax(-1), (q + p).abs().amax(-1))
    assert err.max() <= atol, err.max()


@pytest.mark.parametrize("canonical", [True, False])
@pytest.mark.parametrize("scalar_first", [False, True])
def test_matches_scipy_as_quat(canonical, scalar_first):
    R = torch.from_numpy(Rotation.random(3000, random_state=7).as_matrix())
    q = rotation_to_quaternion(R, canonical=canonical, scalar_first=scalar_first)
    ref = scipy_quat(R, canonical=canonical, scalar_first=scalar_first)
    # The same branch and sign as scipy's, not only the same rotation.
    torch.testing.assert_close(q, ref, atol=1e-15, rtol=0)


@pytest.mark.parametrize("scalar_first", [False, True])
def test_quaternion_to_rotation_matches_scipy_from_quat(scalar_first):
    q = torch.randn(500, 4, dtype=F64, generator=torch.Generator().manual_seed(3)) * 3
    R = quaternion_to_rotation(q, scalar_first=scalar_first)
    ref = torch.from_numpy(Rotation.from_quat(q.numpy(), scalar_first=scalar_first).as_matrix())
    torch.testing.assert_close(R, ref, atol=2e-15, rtol=0)


def test_matches_roma():
    roma = pytest.importorskip("roma")
    # roma is scalar last (XYZW) too, not canonicalised; it picks the same largest branch.
    R = random_rotations(2000, seed=11)
    ours = rotation_to_quaternion(R, canonical=False)
    theirs = roma.rotmat_to_unitquat(R)
    assert_same_up_to_sign(ours, theirs, 1e-15)
    canonical = rotation_to_quaternion(R)
    torch.testing.assert_close(canonical, torch.where(theirs[..., 3:] < 0, -theirs, theirs), atol=1e-15, rtol=0)
    q = torch.randn(500, 4, dtype=F64, generator=torch.Generator().manual_seed(4))
    q = q / q.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(quaternion_to_rotation(q), roma.unitquat_to_rotmat(q), atol=2e-15, rtol=0)


def test_convention_by_hand():
    # 90 degrees about z maps x onto y: q = (0, 0, sin 45, cos 45), scalar last.
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    s = math.sqrt(0.5)
    torch.testing.assert_close(rotation_to_quaternion(R), torch.tensor([0, 0, s, s], dtype=F64))
    torch.testing.assert_close(rotation_to_quaternion(R, scalar_first=True), torch.tensor([s, 0, 0, s], dtype=F64))
    torch.testing.assert_close(quaternion_to_rotation(torch.tensor([0, 0, s, s], dtype=F64)), R)
    torch.testing.assert_close(quaternion_to_rotation(torch.tensor([s, 0, 0, s], dtype=F64), scalar_first=True), R)
    torch.testing.assert_close(rotation_to_quaternion(torch.eye(3, dtype=F64)), torch.tensor([0, 0, 0, 1.0], dtype=F64))


def test_180_degree_rotations():
    axes = torch.cat((
        torch.eye(3, dtype=F64), -torch.eye(3, dtype=F64),
        torch.tensor([[1, -1, 0], [0, 1, -1], [1, 0, -1], [1, 1, 1], [-1, 2, 0.5]], dtype=F64),
        torch.randn(300, 3, dtype=F64, generator=torch.Generator().manual_seed(5)),
    ))
    n = axes / axes.norm(dim=-1, keepdim=True)
    R = 2 * n[:, :, None] * n[:, None, :] - torch.eye(3, dtype=F64)  # exactly symmetric
    q = rotation_to_quaternion(R)
    assert_same_up_to_sign(q, torch.cat((n, torch.zeros_like(n[:, :1])), -1), 4e-16)
    assert (q[:, 3] == 0).all()
    first_nonzero = q[:, :3].gather(-1, (q[:, :3] != 0).to(torch.uint8).argmax(-1, keepdim=True))
    assert (first_nonzero > 0).all()
    torch.testing.assert_close(q, scipy_quat(R, canonical=True), atol=1e-15, rtol=0)
    torch.testing.assert_close(quaternion_to_rotation(q), R, atol=1e-15, rtol=0)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-4, math.pi - 1e-4, math.pi - 1e-8])
def test_near_identity_and_near_half_turn(angle):
    axes = torch.randn(200, 3, dtype=F64, generator=torch.Generator().manual_seed(6))
    exact = axis_angle_quaternion(axes, torch.full((200,), angle, dtype=F64))
    R = quaternion_to_rotation(exact)
    q = rotation_to_quaternion(R)
    # Absolute accuracy at rounding level whatever the angle (the matrix holds no more).
    torch.testing.assert_close(q, exact, atol=4e-16, rtol=0)
    torch.testing.assert_close(q, scipy_quat(R, canonical=True), atol=1e-15, rtol=0)


quaternions = st.tuples(*[st.floats(-1, 1, allow_nan=False, width=64)] * 4).filter(
    lambda t: sum(c * c for c in t) > 1e-2
)


@given(st.lists(quaternions, min_size=1, max_size=8))
def test_round_trip(qs):
    q = torch.tensor(qs, dtype=F64)
    unit = q / q.norm(dim=-1, keepdim=True)
    R = quaternion_to_rotation(q)
    assert (R.mT @ R - torch.eye(3, dtype=F64)).abs().max() < 1e-14
    assert (torch.linalg.det(R) - 1).abs().max() < 1e-14
    back = rotation_to_quaternion(R)
    assert_same_up_to_sign(back, unit, 1e-14)
    assert (back[:, 3] >= 0).all()
    clear = unit[:, 3].abs() > 1e-12  # where w is exactly representable as nonzero the sign is w's
    torch.testing.assert_close(back[clear], (unit * torch.sign(unit[:, 3:]))[clear], atol=1e-14, rtol=0)
    torch.testing.assert_close(quaternion_to_rotation(back), R, atol=1e-14, rtol=0)
    torch.testing.assert_close(quaternion_to_rotation(-q), R, atol=1e-15, rtol=0)


def test_canonical_sign_rule_where_w_is_zero():
    # Exact half turns given as quaternions; scipy's rule: w > 0, else the first nonzero of x, y, z > 0.
    raw = torch.tensor([[0, -1, 1, 0], [0, 0, -1, 0], [-1, 1, 0, 0], [0, 1, -1, 0], [1, 0, 0, 0]], dtype=F64)
    R = quaternion_to_rotation(raw)
    expected = torch.from_numpy(Rotation.from_quat(raw.numpy()).as_quat(canonical=True))
    torch.testing.assert_close(rotation_to_quaternion(R), expected, atol=1e-15, rtol=0)
    torch.testing.assert_close(rotation_to_quaternion(R, scalar_first=True), expected[:, [3, 0, 1, 2]],
                               atol=1e-15, rtol=0)


def test_batch_dims_and_empty_batch():
    R = random_rotations((2, 3, 5), seed=8)
    q = rotation_to_quaternion(R)
    assert q.shape == (2, 3, 5, 4)
    torch.testing.assert_close(q.reshape(-1, 4), rotation_to_quaternion(R.reshape(-1, 3, 3)), atol=0, rtol=0)
    assert quaternion_to_rotation(q).shape == (2, 3, 5, 3, 3)
    assert rotation_to_quaternion(torch.empty(0, 3, 3)).shape == (0, 4)
    assert quaternion_to_rotation(torch.empty(4, 0, 4)).shape == (4, 0, 3, 3)
    assert rotation_to_quaternion(R[0, 0, 0]).shape == (4,)


def test_float32_and_half_precision():
    R = random_rotations(3000, seed=9)
    q64 = rotation_to_quaternion(R)
    q32 = rotation_to_quaternion(R.float())
    assert q32.dtype == torch.float32
    assert (q32.double() - q64).abs().max() < 5e-7
    Rq = quaternion_to_rotation(q64.float())
    assert Rq.dtype == torch.float32 and (Rq.double() - R).abs().max() < 1e-6
    for dt in (torch.float16, torch.bfloat16):
        assert rotation_to_quaternion(R[:4].to(dt)).dtype == dt
        assert quaternion_to_rotation(q64[:4].to(dt)).dtype == dt


def test_nan_isolation():
    R = random_rotations(4, seed=10)
    R_bad = R.clone()
    R_bad[1, 0, 2] = float("nan")
    q = rotation_to_quaternion(R_bad)
    assert torch.isnan(q[1]).all()
    torch.testing.assert_close(q[[0, 2, 3]], rotation_to_quaternion(R[[0, 2, 3]]), atol=0, rtol=0)
    qs = q.clone()
    qs[1] = 0.0  # a zero quaternion is no rotation: NaN, in that item only
    out = quaternion_to_rotation(qs)
    assert torch.isnan(out[1]).all() and torch.isfinite(out[[0, 2, 3]]).all()


def branch_rotations():
    """Rotations well inside each of the four branches (x, y, z, w largest), with |w| far from 0
    so that neither the branch nor the canonical sign changes within gradcheck's steps."""
    base = torch.tensor([[0.8, 0.3, -0.2, 0.4], [-0.25, 0.85, 0.3, -0.35], [0.3, -0.2, -0.8, 0.45],
                         [0.3, -0.4, 0.2, 0.8]], dtype=F64)
    return quaternion_to_rotation(base)


@pytest.mark.parametrize("canonical", [True, False])
@pytest.mark.parametrize("scalar_first", [False, True])
def test_gradients_rotation_to_quaternion(canonical, scalar_first):
    R = branch_rotations()
    branch = torch.stack((R[:, 0, 0], R[:, 1, 1], R[:, 2, 2], R.diagonal(0, -2, -1).sum(-1)), -1).argmax(-1)
    assert branch.tolist() == [0, 1, 2, 3]
    # Perturbations off SO(3) are allowed: the map is smooth on all of R^{3x3} within a branch.
    R = (R + 0.01 * torch.randn(4, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(1))).requires_grad_()
    check_gradients(lambda m: rotation_to_quaternion(m, canonical=canonical, scalar_first=scalar_first), R,
                    fast_mode=False)


@pytest.mark.parametrize("scalar_first", [False, True])
def test_gradients_quaternion_to_rotation(scalar_first):
    q = torch.randn(6, 4, dtype=F64, generator=torch.Generator().manual_seed(2)).requires_grad_()
    check_gradients(lambda p: quaternion_to_rotation(p, scalar_first=scalar_first), q, fast_mode=False)


def test_gradients_are_finite_at_branch_switches_and_half_turns():
    # Ties between branches and w = 0 are where the derivative jumps; it must stay finite there.
    R = torch.cat((torch.eye(3, dtype=F64)[None], quaternion_to_rotation(torch.tensor(
        [[1, 1, 0, 0], [1, 1, 1, 1], [0, 0, 1, 0], [1, -1, 1, 0]], dtype=F64)))).requires_grad_()
    q = rotation_to_quaternion(R)
    (g,) = torch.autograd.grad(q.sum(), R, create_graph=True)
    (gg,) = torch.autograd.grad(g.square().sum(), R)
    assert torch.isfinite(g).all() and torch.isfinite(gg).all()


def test_forward_mode_matches_reverse_mode():
    R = branch_rotations()
    V = torch.randn(4, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(3))
    _, jvp = torch.func.jvp(rotation_to_quaternion, (R,), (V,))
    _, vjp_fn = torch.func.vjp(rotation_to_quaternion, R)
    U = torch.randn(4, 4, dtype=F64, generator=torch.Generator().manual_seed(4))
    (vjp,) = vjp_fn(U)
    torch.testing.assert_close((jvp * U).sum(), (vjp * V).sum())
    q = torch.randn(5, 4, dtype=F64)
    W = torch.randn(5, 4, dtype=F64)
    _, jvp = torch.func.jvp(quaternion_to_rotation, (q,), (W,))
    eps = 1e-6
    fd = (quaternion_to_rotation(q + eps * W) - quaternion_to_rotation(q - eps * W)) / (2 * eps)
    torch.testing.assert_close(jvp, fd, atol=1e-8, rtol=1e-6)


def test_bad_input():
    with pytest.raises(ValueError, match=r"R must have shape \(\.\.\., 3, 3\); got \(3, 4\)"):
        rotation_to_quaternion(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"R must have shape"):
        rotation_to_quaternion(torch.zeros(9))
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 4\); got \(2, 3\)"):
        quaternion_to_rotation(torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"q must have shape"):
        quaternion_to_rotation(torch.zeros(()))
    with pytest.raises(TypeError, match=r"R must be a floating-point tensor"):
        rotation_to_quaternion(torch.eye(3, dtype=torch.int64))
    with pytest.raises(TypeError, match=r"q must be a torch.Tensor; got list"):
        quaternion_to_rotation([0.0, 0.0, 0.0, 1.0])
    with pytest.raises(TypeError, match=r"rotation_to_quaternion: R must be a torch.Tensor; got ndarray"):
        rotation_to_quaternion(np.eye(3))
