"""C3DPO's single-frame predictor (Novotny et al., ICCV 2019): 2-D keypoints to a 3-D shape in
its canonical frame and a rotation; orthographic camera.

Input: the 2-D keypoints centred on the visible ones, times visibility, flattened (2P), and the
visibility (P). Trunk: FC 3P -> 1024 + BN + ReLU, then 6 bottleneck residual blocks
1024 -> 256 -> 256 -> 1024. Heads: K shape coefficients into a learned basis with a learned mean
(one linear layer: weight = basis, bias = mean shape), and an axis-angle rotation mapped to a
matrix by the exponential map (Rodrigues).
"""
from __future__ import annotations

import torch
from torch import nn

from .batchnorm import GlobalBatchNorm1d


def hat(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(w[..., 0])
    return torch.stack((torch.stack((z, -w[..., 2], w[..., 1]), -1), torch.stack((w[..., 2], z, -w[..., 0]), -1),
                        torch.stack((-w[..., 1], w[..., 0], z), -1)), -2)


def rodrigues(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices exp([w]x); the matrix exponential is smooth at w = 0."""
    return torch.linalg.matrix_exp(hat(axis_angle))


class Bottleneck(nn.Module):
    def __init__(self, width: int = 1024, inner: int = 256):
        super().__init__()
        self.body = nn.Sequential(
            nn.Linear(width, inner), GlobalBatchNorm1d(inner), nn.ReLU(),
            nn.Linear(inner, inner), GlobalBatchNorm1d(inner), nn.ReLU(),
            nn.Linear(inner, width), GlobalBatchNorm1d(width),
        )  # fmt: skip

    def forward(self, x):
        return torch.relu(x + self.body(x))


class C3DPOPredictor(nn.Module):
    def __init__(self, n_points: int, n_basis: int = 10, width: int = 1024, n_blocks: int = 6):
        super().__init__()
        self.n_points = n_points
        self.trunk = nn.Sequential(nn.Linear(3 * n_points, width), GlobalBatchNorm1d(width), nn.ReLU(),
                                   *[Bottleneck(width) for _ in range(n_blocks)])
        self.coefficients = nn.Linear(width, n_basis)
        self.shape_basis = nn.Linear(n_basis, 3 * n_points)  # weight: basis, bias: mean shape
        self.rotation = nn.Linear(width, 3)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.01)
                nn.init.zeros_(m.bias)

    def forward(self, keypoints: torch.Tensor, visibility: torch.Tensor):
        """keypoints (N, P, 2), visibility (N, P) -> canonical shapes (N, P, 3), rotations (N, 3, 3)."""
        if keypoints.shape[-2:] != (self.n_points, 2):
            raise ValueError(f"C3DPOPredictor: keypoints must have shape (N, {self.n_points}, 2); got {tuple(keypoints.shape)}")
        v = visibility[..., None]
        centred = (keypoints - (keypoints * v).sum(-2, keepdim=True) / v.sum(-2, keepdim=True).clamp(min=1)) * v
        features = self.trunk(torch.cat((centred.flatten(1), visibility), -1))
        shape = self.shape_basis(self.coefficients(features)).view(-1, self.n_points, 3)
        return shape, rodrigues(self.rotation(features))
