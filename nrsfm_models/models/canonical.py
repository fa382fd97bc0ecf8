"""C3DPO's canonicalisation network psi and loss (Novotny et al., ICCV 2019).

psi maps a 3-D shape to shape coefficients that go through the predictor's (shared) shape
basis. The loss asks that a randomly rotated canonical shape X be mapped back to X:
    L_can = rho(|psi(R_rand X) - X|^2), averaged over points, samples and 4 rotations per sample,
with R_rand from all of SO(3) (a random axis, an angle uniform in [0, pi]) and the pseudo-Huber
rho(d^2) = s (sqrt(1 + d^2 / s^2 + 1e-4) - 1), s = 0.01 (C3DPO's settings). Gradients reach both
psi and X, as in C3DPO.
"""
from __future__ import annotations

import torch
from torch import nn

from .batchnorm import GlobalBatchNorm1d
from .predictor import Bottleneck, rodrigues


def pseudo_huber(d2: torch.Tensor, s: float = 0.01) -> torch.Tensor:
    return s * (torch.sqrt(1 + d2 / (s * s) + 1e-4) - 1)


class CanonicalizationNet(nn.Module):
    def __init__(self, n_points: int, shape_basis: nn.Linear, width: int = 256, n_blocks: int = 2,
                 n_rotations: int = 4):
        super().__init__()
        self.n_points, self.n_rotations = n_points, n_rotations
        self.trunk = nn.Sequential(nn.Linear(3 * n_points, width), GlobalBatchNorm1d(width), nn.ReLU(),
                                   *[Bottleneck(width, max(width // 4, 16)) for _ in range(n_blocks)])
        self.coefficients = nn.Linear(width, shape_basis.in_features)
        self.shape_basis = shape_basis  # shared with the predictor (not a copy)

    def forward(self, shapes: torch.Tensor) -> torch.Tensor:
        """shapes (N, P, 3) -> canonical shapes (N, P, 3) through the shared basis."""
        return self.shape_basis(self.coefficients(self.trunk(shapes.flatten(1)))).view(-1, self.n_points, 3)

    def loss(self, canonical: torch.Tensor, rotations: torch.Tensor = None) -> torch.Tensor:
        """canonical (N, P, 3): the shapes that should be invariant; rotations (N, n_rotations, 3, 3),
        drawn here when not given (the trainer draws them for the global batch, so that a
        distributed run sees the same ones as a single process)."""
        N = canonical.shape[0]
        if rotations is None:
            rotations = random_rotations(N, self.n_rotations)
        R = rotations.to(canonical).reshape(N * self.n_rotations, 3, 3)
        X = canonical.repeat_interleave(self.n_rotations, 0)
        recovered = self(X @ R.mT)
        return pseudo_huber((recovered - X).square().sum(-1)).mean()


def random_rotations(n: int, per_sample: int = 4, generator: torch.Generator = None) -> torch.Tensor:
    """(n, per_sample, 3, 3) rotations about a uniformly random axis by an angle uniform in [0, pi]."""
    axis = torch.randn(n, per_sample, 3, generator=generator)
    angle = torch.rand(n, per_sample, 1, generator=generator) * torch.pi
    return rodrigues(axis / axis.norm(dim=-1, keepdim=True) * angle)
