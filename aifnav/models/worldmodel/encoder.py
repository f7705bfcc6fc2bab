"""Observation encoder e(o) of the world models (Section IV-F).

CNN with channels (16, 32, 64), kernel 3, strides (1, 2, 2), padding 1 on 60×80 RGB, then a 5×5
average pool and a linear layer to the 128-d embedding the posteriors q^l(s^l | d^l, e(o)) read.
The pool is our choice (see ``config.py``): a flatten-linear head would dwarf the model.
"""

from __future__ import annotations

import torch
from torch import nn

from aifnav.models.worldmodel.config import WorldModelConfig


class Encoder(nn.Module):
    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c, s in zip(cfg.enc_channels, cfg.enc_strides, strict=True):
            layers += [nn.Conv2d(c_in, c, 3, stride=s, padding=1), nn.SiLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(cfg.enc_pool_hw)
        self.head = nn.Linear(c_in * cfg.enc_pool_hw[0] * cfg.enc_pool_hw[1], cfg.embed_dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) floats in [0, 1] → (B, E)."""
        x = self.conv(image - 0.5)
        return self.head(self.pool(x).flatten(1))
