r"""Unit quaternions and 3x3 rotation matrices, in scipy's conventions.

A rotation by angle theta about the unit axis n is the quaternion

    q = (x, y, z, w) = (sin(theta/2) n, cos(theta/2))          (scalar last, the default)

or ``(w, x, y, z)`` with ``scalar_first=True``. q and -q are the same rotation; the canonical
one has w >= 0. The matrix acts on column vectors, ``R v`` = q v q^* (Hamilton product), as in
``scipy.spatial.transform.Rotation`` and roma. The math is in docs/rotations.md.
"""
from __future__ import annotations

import torch

from ._validation import check_floating_tensor, compute_dtypes


def _check_shape(x, name, fn, tail, described):
    check_floating_tensor(x, name, fn)
    if x.dim() < len(tail) or tuple(x.shape[x.dim() - len(tail):]) != tail:
        raise ValueError(f"{fn}: {name} must have shape {described}; got {tuple(x.shape)}")


def _canonical_sign(q):
    """+1 or -1 per quaternion (x, y, z, w), chosen so that sign * q has w > 0, or, where w is
    exactly 0, its first nonzero component among x, y, z positive (scipy's canonical form). A
    constant: it carries no gradient."""
    x, y, z, w = q.detach().unbind(-1)
    one = torch.ones_like(w)
    sign = torch.where(z < 0, -one, one)
    sign = torch.where(y != 0, torch.where(y < 0, -one, one), sign)
    sign = torch.where(x != 0, torch.where(x < 0, -one, one), sign)
    return torch.where(w != 0, torch.where(w < 0, -one, one), sign)


def rotation_to_quaternion(R: torch.Tensor, *, scalar_first: bool = False, canonical: bool = True) -> torch.Tensor:
    r"""Unit quaternion of each rotation matrix (Shepperd's method).

    With ``t = R_00 + R_11 + R_22`` the four numbers ``4 w^2 = 1 + t`` and
    ``4 x^2 = 1 + R_00 - R_11 - R_22`` (and cyclically for y, z) sum to 4, so the largest is at
    least 1. The branch of the largest (equivalently the largest of ``R_00, R_11, R_22, t``,
    ties going to x, then y, then z, then w, as in scipy) gives the vector ``4 q_k q``, e.g. for w

        4 w q = (R_21 - R_12, R_02 - R_20, R_10 - R_01, 1 + t),

    and for x ``(1 + R_00 - R_11 - R_22, R_01 + R_10, R_02 + R_20, R_21 - R_12)``; it is divided by
    its norm (``4 |q_k|``, at least 2). No square root of a small number is ever taken, so the
    result is accurate to rounding for every rotation, 180-degree turns included.

    Args:
        R: (..., 3, 3) rotation matrices (acting on column vectors); any batch dims. float16 and
            bfloat16 compute in float32 and return in the input dtype. R is assumed orthonormal
            with det +1; for another matrix the result is the normalised quaternion of the
            chosen branch, not that of the nearest rotation (project with
            :func:`special_procrustes` first).
        scalar_first: return ``(w, x, y, z)`` instead of ``(x, y, z, w)``.
        canonical: pick the sign of q so that w > 0, or, where w == 0 exactly, the first
            nonzero of x, y, z is positive, as scipy's ``as_quat(canonical=True)``. With
            ``canonical=False`` the component of the chosen branch is positive (the sign scipy's
            ``from_matrix(R).as_quat()`` gives).

    Returns:
        (..., 4) unit quaternions in R's dtype.

    Differentiable with finite gradients everywhere; the derivative jumps where the branch
    changes (two of the four numbers tie) and where the canonical sign flips (w = 0), and is
    exact elsewhere. Non-finite items give NaN in that item only.
    """
    fn = "rotation_to_quaternion"
    _check_shape(R, "R", fn, (3, 3), "(..., 3, 3)")
    compute, out = compute_dtypes(R)
    m = R.to(compute)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = m.reshape(*m.shape[:-2], 9).unbind(-1)
    trace = r00 + r11 + r22
    branch = torch.stack((r00, r11, r22, trace), -1).argmax(-1)[..., None]
    candidates = (
        (1 + r00 - r11 - r22, r01 + r10, r02 + r20, r21 - r12),  # 4 x q
        (r01 + r10, 1 - r00 + r11 - r22, r12 + r21, r02 - r20),  # 4 y q
        (r02 + r20, r12 + r21, 1 - r00 - r11 + r22, r10 - r01),  # 4 z q
        (r21 - r12, r02 - r20, r10 - r01, 1 + trace),  # 4 w q
    )
    # Select before dividing: another branch's vector may be 0 (identity: the x branch), and a
    # division there would send NaN gradients through the selection.
    v = torch.stack(candidates[3], -1)
    for k in (2, 1, 0):
        v = torch.where(branch == k, torch.stack(candidates[k], -1), v)
    q = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    if canonical:
        q = q * _canonical_sign(q)[..., None]
    if scalar_first:
        q = torch.cat((q[..., 3:], q[..., :3]), -1)
    return q.to(out)


def quaternion_to_rotation(q: torch.Tensor, *, scalar_first: bool = False) -> torch.Tensor:
    r"""Rotation matrix of each quaternion, normalised first (as scipy's ``from_quat``).

    With ``n = x^2 + y^2 + z^2 + w^2`` and ``s = 2 / n``:

        R = [[1 - s (y^2 + z^2),  s (x y - w z),      s (x z + w y)],
             [s (x y + w z),      1 - s (x^2 + z^2),  s (y z - w x)],
             [s (x z - w y),      s (y z + w x),      1 - s (x^2 + y^2)]],

    the matrix of q / |q| (so ``R v`` rotates the column vector v), exactly orthonormal for
    every nonzero q up to rounding. q and -q give the same R.

    Args:
        q: (..., 4) quaternions, ``(x, y, z, w)`` or with ``scalar_first=True`` ``(w, x, y, z)``;
            any batch dims, any nonzero norm. float16 and bfloat16 compute in float32 and return
            in the input dtype.

    Returns:
        (..., 3, 3) rotation matrices in q's dtype. A zero quaternion (which is no rotation)
        gives NaN in that item, as does a non-finite one; nothing raises for values (scipy
        raises for a zero norm). Smooth, with finite derivatives of every order, for q != 0.
    """
    fn = "quaternion_to_rotation"
    _check_shape(q, "q", fn, (4,), "(..., 4)")
    compute, out = compute_dtypes(q)
    q = q.to(compute)
    if scalar_first:
        w, x, y, z = q.unbind(-1)
    else:
        x, y, z, w = q.unbind(-1)
    s = 2.0 / (x * x + y * y + z * z + w * w)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = (1 - (yy + zz), xy - wz, xz + wy,
            xy + wz, 1 - (xx + zz), yz - wx,
            xz - wy, yz + wx, 1 - (xx + yy))
    return torch.stack(rows, -1).reshape(*q.shape[:-1], 3, 3).to(out)
