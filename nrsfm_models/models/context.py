"""The context layer: S~ = g_s(H(g(S'))) over the F frames of a window.

g: one linear layer 3P -> 128; H: a Gated Toeplitz Unit over the frame axis (series vector
L = frame index, or all ones for the ablation); g_s: a GLU then a 4-layer MLP back to 3P. The
paper does not give the widths, norms or residuals; here (documented choices) H and g_s are
residual refinements: S~ = S' + g_s(h + H(h)), h = g(S'), with a 256-wide MLP.
"""
from __future__ import annotations

import torch
from torch import nn

from .toeplitz import Gtu


class Glu(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.w1, self.w2, self.w3 = nn.Linear(channels, channels), nn.Linear(channels, channels), nn.Linear(channels, channels)

    def forward(self, x):
        return self.w3(nn.functional.silu(self.w1(x)) * self.w2(x))


class ContextLayer(nn.Module):
    def __init__(self, n_points: int, channels: int = 128, hidden: int = 256, all_one_series: bool = False):
        super().__init__()
        self.g = nn.Linear(3 * n_points, channels)
        self.h = Gtu(channels)
        self.glu = Glu(channels)
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 3 * n_points))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)  # starts as the identity on S'
        self.all_one_series = all_one_series

    def forward(self, shapes: torch.Tensor) -> torch.Tensor:
        """shapes (B, F, P, 3) -> refined shapes (B, F, P, 3)."""
        B, F, P, _ = shapes.shape
        h = self.g(shapes.reshape(B, F, 3 * P))
        series = torch.ones(F, dtype=h.dtype, device=h.device) if self.all_one_series else None
        y = self.mlp(self.glu(h + self.h(h, series)))
        return shapes + y.view(B, F, P, 3)
