"""Toeplitz neural operator and Gated Toeplitz Unit (Qin et al., ICLR 2023), the paper's H.

Tno: y_i = sum_j t(L_i - L_j) * x_j per channel, with t(k) = gamma^|k| * RPE(k), where the RPE is
a small MLP of the offset and L the "series vector" (default L = 0..n-1, i.e. the frame index;
the paper's ablation sets L all one, so every offset is 0 and the operator ignores order).
Two paths: a dense O(n^2) product and, for integer L = 0..n-1, an FFT product through the
length-2n circulant embedding, O(n log n); tests check they agree.
Gtu: y = W_o(u * Tno(v)) with u = SiLU(W_u x), v = SiLU(W_v x).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn


class SimpleRMSNorm(nn.Module):
    def forward(self, x):
        return x * torch.rsqrt(x.square().mean(-1, keepdim=True) + 1e-8)


class Rpe(nn.Module):
    """Offset k (a scalar) -> a per-channel kernel value (d)."""

    def __init__(self, channels: int, hidden: int = 32, layers: int = 1):
        super().__init__()
        blocks = [nn.Linear(1, hidden)]
        for _ in range(layers):
            blocks += [SimpleRMSNorm(), nn.ReLU(), nn.Linear(hidden, hidden)]
        blocks += [SimpleRMSNorm(), nn.ReLU(), nn.Linear(hidden, channels)]
        self.net = nn.Sequential(*blocks)

    def forward(self, offsets: torch.Tensor) -> torch.Tensor:
        return self.net(offsets[..., None].to(self.net[0].weight.dtype))


class Tno(nn.Module):
    def __init__(self, channels: int, gamma: float = 0.9, rpe_hidden: int = 32):
        super().__init__()
        self.rpe = Rpe(channels, rpe_hidden)
        self.gamma = gamma

    def kernel(self, offsets: torch.Tensor) -> torch.Tensor:
        return self.gamma ** offsets.abs()[..., None] * self.rpe(offsets)

    def dense(self, x: torch.Tensor, series: Optional[torch.Tensor] = None) -> torch.Tensor:
        n = x.shape[-2]
        L = torch.arange(n, dtype=x.dtype, device=x.device) if series is None else series.to(x.dtype)
        T = self.kernel(L[:, None] - L[None, :])  # (n, n, d)
        return torch.einsum("ijc,...jc->...ic", T, x)

    def fft(self, x: torch.Tensor) -> torch.Tensor:
        n = x.shape[-2]
        k = torch.arange(n, dtype=x.dtype, device=x.device)
        t_pos, t_neg = self.kernel(k), self.kernel(-k[1:].flip(0))  # t_0..t_{n-1}; t_{-(n-1)}..t_{-1}
        circulant = torch.cat((t_pos, torch.zeros_like(t_pos[:1]), t_neg), 0)  # length 2n
        spectrum = torch.fft.rfft(circulant, n=2 * n, dim=0) * torch.fft.rfft(x, n=2 * n, dim=-2)
        return torch.fft.irfft(spectrum, n=2 * n, dim=-2)[..., :n, :]

    def forward(self, x: torch.Tensor, series: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.fft(x) if series is None else self.dense(x, series)


class Gtu(nn.Module):
    def __init__(self, channels: int, expand: int = 3, gamma: float = 0.9):
        super().__init__()
        inner = expand * channels
        self.u, self.v, self.out = nn.Linear(channels, inner), nn.Linear(channels, inner), nn.Linear(inner, channels)
        self.tno = Tno(inner, gamma)

    def forward(self, x: torch.Tensor, series: Optional[torch.Tensor] = None) -> torch.Tensor:
        u, v = nn.functional.silu(self.u(x)), nn.functional.silu(self.v(x))
        return self.out(u * self.tno(v, series))
