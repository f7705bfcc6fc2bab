"""Gaussian sampling policy (GSP), the paper's policy ablation (Section IV-I, "Gaussian Sampling
Policy"): the diffusion policy's observation encoder, then an MLP giving the mean and the
log-variance of the T_F future velocities; candidates are samples of that diagonal Gaussian.
With ``condition_on_past`` the MLP also sees the two past actions (off by default, as in the paper).

Trained by the Gaussian negative log-likelihood of the normalised future actions,
NLL = ½ [log σ² + (a − μ)² / σ²] averaged over steps and dimensions. The two past actions of a
candidate are the executed ones.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from aifnav.models.policy.actions import ActionNormalizer, ProposeCall, batch_inputs, clip_velocity
from aifnav.models.policy.config import GSPConfig
from aifnav.models.policy.diffusion import make_generator
from aifnav.models.policy.obs_encoder import ObsEncoder


class GaussianSamplingPolicy(nn.Module):
    kind = "gsp"

    def __init__(self, cfg: GSPConfig, noise_draws: int = 1) -> None:
        super().__init__()
        del noise_draws  # a diffusion-training knob; the trainer passes it to every kind
        self.cfg = cfg
        self.encoder = ObsEncoder(cfg)
        dims = [cfg.cond_dim + (2 * cfg.past_steps if cfg.condition_on_past else 0), *cfg.hidden]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.Mish()]
        layers.append(nn.Linear(dims[-1], 2 * cfg.future_steps * 2))
        self.mlp = nn.Sequential(*layers)
        # Start at unit variance (log σ² = 0), the scale of normalised actions, not at the
        # bounds' midpoint: a tiny initial variance makes the first NLL steps explode.
        with torch.no_grad():
            frac = (0.0 - cfg.min_logvar) / (cfg.max_logvar - cfg.min_logvar)
            self.mlp[-1].bias[cfg.future_steps * 2:] = math.log(frac / (1 - frac))
        self.normalizer = ActionNormalizer()

    def forward(self, images: torch.Tensor, past: torch.Tensor):
        """images (B, 2, H, W, 3) uint8, past (B, 2, 2) normalised → μ, log σ² (B, T_F, 2)."""
        h = self.encoder(images)
        if self.cfg.condition_on_past:
            h = torch.cat([h, past.flatten(1)], -1)
        mean, raw = self.mlp(h).reshape(-1, 2, self.cfg.future_steps, 2).unbind(1)
        # Bounded log-variance keeps the NLL finite without clamping away the gradient.
        lo, hi = self.cfg.min_logvar, self.cfg.max_logvar
        return mean, lo + (hi - lo) * torch.sigmoid(raw)

    def loss(self, images: torch.Tensor, actions: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """Gaussian NLL of the future. actions (B, 2 + T_F, 2) raw."""
        x = self.normalizer.normalize(actions)
        p = self.cfg.past_steps
        mean, logvar = self(images, x[:, :p])
        target = x[:, p:]
        return 0.5 * (logvar + (target - mean) ** 2 / logvar.exp()).mean()

    @torch.no_grad()
    def propose(self, images, past_actions, num_candidates: int, seed: int | None = None,
                n: int = 0) -> np.ndarray:
        """images (2, H, W, 3) uint8, past (2, 2) → (num, 2 + T_F, 2) float32."""
        return self.propose_batch([ProposeCall(images, past_actions, num_candidates, seed, n)])[0]

    @torch.no_grad()
    def propose_batch(self, calls: list[ProposeCall]) -> list[np.ndarray]:
        """:meth:`propose` of several robots: one forward pass for all their images, each
        call's samples from its own seed; → one (num, 2 + T_F, 2) each."""
        c = self.cfg
        imgs, past, past_np = batch_inputs(calls, c.image_hw, c.past_steps, self.normalizer)
        mean, logvar = self(imgs, past)  # (R, T_F, 2)
        out = []
        for r, call in enumerate(calls):
            k = call.num_candidates
            z = torch.randn((k, *mean.shape[1:]), generator=make_generator(call.seed))
            x = mean[r: r + 1] + (0.5 * logvar[r: r + 1]).exp() * z.to(mean)
            future = clip_velocity(self.normalizer.unnormalize(x).cpu().numpy())
            past_rep = np.broadcast_to(past_np[r], (k, *past_np[r].shape))
            out.append(np.concatenate([past_rep, future], 1).astype(np.float32))
        return out  # each (num, 2 + T_F, 2)
