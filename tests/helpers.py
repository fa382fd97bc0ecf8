"""Shared generators and measures for the tests."""
from __future__ import annotations

import math

import torch


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_rotations(n: int, dtype=torch.float64, seed: int = 0) -> torch.Tensor:
    """Haar-random rotations from the QR of Gaussian matrices, sign-fixed to det = +1."""
    A = torch.randn(n, 3, 3, dtype=torch.float64, generator=generator(seed))
    Q, Rq = torch.linalg.qr(A)
    Q = Q * torch.sign(torch.diagonal(Rq, dim1=-2, dim2=-1))[..., None, :]
    Q = torch.where(torch.linalg.det(Q)[..., None, None] < 0, -Q, Q)
    return Q.to(dtype)


def well_conditioned(n: int, dtype=torch.float64, seed: int = 0, det_sign: float = 1.0) -> torch.Tensor:
    """Q diag(s) W^T with s = (3, 2, 1) + 0.1 U(0, 1): separated singular values, as gradcheck needs."""
    g = generator(seed)
    Q = random_rotations(n, seed=seed + 1)
    W = random_rotations(n, seed=seed + 2)
    s = torch.tensor([3.0, 2.0, 1.0], dtype=torch.float64) + 0.1 * torch.rand(n, 3, dtype=torch.float64, generator=g)
    s[:, 2] *= det_sign
    return (Q @ torch.diag_embed(s) @ W.mT).to(dtype)


def rotation_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad) between rotations, computed stably from the chordal distance."""
    chord = (R1.double() - R2.double()).flatten(-2).norm(dim=-1)
    return 2.0 * torch.asin((chord / (2.0 * math.sqrt(2.0))).clamp(max=1.0))


def orthonormality_error(R: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(3, dtype=torch.float64)
    return (R.double().mT @ R.double() - eye).abs().amax((-2, -1))


def kabsch_objective(X, Y, R, t, s, weights=None):
    """sum_p w_p |s R x_p + t - y_p|^2, in float64."""
    X, Y, R, t, s = (a.double() for a in (X, Y, R, t, s))
    res = s[..., None, None] * (X @ R.mT) + t[..., None, :] - Y
    sq = res.square().sum(-1)
    return (sq if weights is None else weights.double() * sq).sum(-1)
