"""Observation encoder of the policy: CNN + spatial softmax → keypoints (Section IV-F).

CNN with channels (8, 16, 32), kernels 3, strides (2, 2, 1), paddings 1, then a 1×1 convolution
to 32 feature maps whose spatial softmax gives the expected (x, y) of each map: 32 keypoints,
64 numbers an image. The two latest images o_{t-1}, o_t (eq. seq) share the encoder; their
keypoints are concatenated into the condition of the diffusion model (or the GSP's MLP).
"""

from __future__ import annotations

import torch
from torch import nn

from aifnav.models.policy.config import ObsEncoderFields


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) → (B, 2K): softmax over each of K maps' pixels, expected (x, y) in [-1, 1]."""

    def __init__(self, in_channels: int, keypoints: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_channels, keypoints, kernel_size=1)
        # Learned temperature, as in robomimic's SpatialSoftmax used by Diffusion Policy.
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.proj(x)  # (B, K, H, W)
        b, k, h, w = maps.shape
        attn = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), dim=-1)  # (B, K, HW)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * grid_x.reshape(1, 1, -1)).sum(-1)
        ey = (attn * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.stack([ex, ey], dim=-1).reshape(b, 2 * k)  # (B, 2K)


class ObsEncoder(nn.Module):
    """uint8 images (B, I, H, W, 3) → keypoint features (B, I · 2K)."""

    def __init__(self, cfg: ObsEncoderFields) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c, k, s, p in zip(cfg.enc_channels, cfg.enc_kernels, cfg.enc_strides,
                              cfg.enc_paddings, strict=True):
            layers += [nn.Conv2d(c_in, c, k, s, p), nn.ReLU()]
            c_in = c
        self.cnn = nn.Sequential(*layers)
        self.softmax = SpatialSoftmax(c_in, cfg.keypoints)
        self.num_images = cfg.num_images
        self.out_dim = cfg.cond_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, i = images.shape[:2]
        if i != self.num_images or images.shape[-1] != 3:
            raise ValueError(f"images must be (B, {self.num_images}, H, W, 3), "
                             f"got {tuple(images.shape)}")
        x = images.reshape(b * i, *images.shape[2:]).permute(0, 3, 1, 2)
        x = x.float() / 127.5 - 1.0  # uint8 → [-1, 1]
        return self.softmax(self.cnn(x)).reshape(b, i * self.softmax.proj.out_channels * 2)
