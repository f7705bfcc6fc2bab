"""1D conditional UNet ε_θ(o_t, a_{t,k}, k) of the diffusion policy (eq. loss_DP; Section IV-F).

The Diffusion Policy ``ConditionalUnet1D``: the action sequence is a 1D signal with 2 channels
(v, w); every residual block is FiLM-conditioned (a per-channel scale and bias) on the diffusion
step embedding concatenated with the observation keypoints. Each level but the last halves the
sequence, so its length must be a multiple of 2^(levels − 1) (see ``DiffusionConfig.horizon``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn


class SinusoidalPosEmb(nn.Module):
    """Diffusion step k (B,) → (B, dim) sinusoidal embedding."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=k.device) / max(half - 1, 1))
        arg = k.float()[:, None] * freqs[None]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(groups, c_out), nn.Mish())


class CondResBlock1D(nn.Module):
    """Two conv blocks; FiLM after the first: h ← γ(c) · h + β(c)."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)  # (B, C, T)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """(B, T, 2) noisy actions, (B,) step k, (B, cond) keypoints → (B, T, 2) predicted ε."""

    def __init__(self, action_dim: int, global_cond_dim: int, down_dims: tuple[int, ...],
                 step_embed_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(), nn.Linear(4 * step_embed_dim, step_embed_dim))
        cond = step_embed_dim + global_cond_dim
        dims = [action_dim, *down_dims]
        in_out = list(zip(dims[:-1], dims[1:], strict=True))
        self.down = nn.ModuleList()
        for i, (ci, co) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down.append(nn.ModuleList([
                CondResBlock1D(ci, co, cond, kernel, groups),
                CondResBlock1D(co, co, cond, kernel, groups),
                nn.Conv1d(co, co, 3, 2, 1) if not last else nn.Identity()]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([CondResBlock1D(mid, mid, cond, kernel, groups),
                                  CondResBlock1D(mid, mid, cond, kernel, groups)])
        self.up = nn.ModuleList()
        # As in Diffusion Policy: every up level upsamples, the finest skip is not used.
        for ci, co in reversed(in_out[1:]):
            self.up.append(nn.ModuleList([
                CondResBlock1D(2 * co, ci, cond, kernel, groups),
                CondResBlock1D(ci, ci, cond, kernel, groups),
                nn.ConvTranspose1d(ci, ci, 4, 2, 1)]))
        self.final = nn.Sequential(Conv1dBlock(down_dims[0], down_dims[0], kernel, groups),
                                   nn.Conv1d(down_dims[0], action_dim, 1))
        self.factor = 2 ** (len(down_dims) - 1)

    def forward(self, x: torch.Tensor, k: torch.Tensor, global_cond: torch.Tensor,
                plan: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """``plan``: this step of a ``unet_plan.SamplingPlan`` built for k and global_cond, the
        faster inference path (same numbers to float rounding); without it, the modules."""
        if x.shape[1] % self.factor:
            raise ValueError(f"sequence length must be a multiple of {self.factor}, "
                             f"got {x.shape[1]}")
        if plan is not None:
            return plan(x)
        cond = torch.cat([self.step_encoder(k), global_cond], dim=-1)  # (B, cond)
        h = x.transpose(1, 2)  # (B, 2, T)
        skips = []
        for res1, res2, down in self.down:
            h = res2(res1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, cond)
        for res1, res2, up in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(res2(res1(h, cond), cond))
        return self.final(h).transpose(1, 2)  # (B, T, 2)
