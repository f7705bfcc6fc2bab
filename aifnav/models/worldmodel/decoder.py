"""Image decoder p(o_t | z^h_t, z^l_t) (Section IV-F): 8 residual blocks + 2 pixel-shuffle layers.

latent (B, F) → linear → (C0, H/20, W/20) → 5×5 stride-5 transposed conv → (C, H/4, W/4)
→ residual blocks → [conv C→4C, pixel shuffle ×2] × 2 → (C, H, W) → 3×3 conv → RGB mean.
The output is the mean of a unit-variance Gaussian over pixels in [0, 1] (offset by 0.5 so an
untrained decoder starts at mid-grey); the loss is the summed squared error.
"""

from __future__ import annotations

import torch
from torch import nn

from aifnav.models.worldmodel.config import WorldModelConfig


class ResBlock(nn.Module):
    """x + conv(silu(conv(silu(x)))) (He et al., 2016)."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.SiLU(), nn.Conv2d(c, c, 3, padding=1), nn.SiLU(),
                                  nn.Conv2d(c, c, 3, padding=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.body(x)


class Decoder(nn.Module):
    def __init__(self, cfg: WorldModelConfig, in_dim: int) -> None:
        super().__init__()
        h, w = cfg.image_hw
        c, c0 = cfg.dec_channels, cfg.dec_seed_channels
        self.seed_shape = (c0, h // 20, w // 20)
        self.stem = nn.Linear(in_dim, c0 * (h // 20) * (w // 20))
        self.up0 = nn.ConvTranspose2d(c0, c, 5, stride=5)
        self.blocks = nn.Sequential(*(ResBlock(c) for _ in range(cfg.dec_res_blocks)))
        self.shuffle = nn.Sequential(
            nn.SiLU(), nn.Conv2d(c, 4 * c, 3, padding=1), nn.PixelShuffle(2),
            nn.SiLU(), nn.Conv2d(c, 4 * c, 3, padding=1), nn.PixelShuffle(2), nn.SiLU())
        self.out = nn.Conv2d(c, 3, 3, padding=1)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, F) → (B, 3, H, W) mean image (unclamped; clamp to [0, 1] to show or re-encode)."""
        x = self.stem(latent).view(-1, *self.seed_shape)
        x = self.blocks(self.up0(x))
        return self.out(self.shuffle(x)) + 0.5
