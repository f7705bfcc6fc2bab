"""Diffusion policy p(a_t | o_t) (Section III-C, eqs. seq, loss_DP, DP; Section IV-F).

a_t = a_{t-2}, a_{t-1}, a_t, …, a_{t+T_F-1}: the two most recent actions and T_F = 64 future ones
(dataset index convention: a_t is the command executed from frame t to t+1, so at decision time t,
with o_{t-1}, o_t observed, the two most recent actions are a_{t-2}, a_{t-1}).

How the 66 steps meet the UNet: the sequence is padded at the end to ``cfg.horizon`` (68 for the
paper's three levels, the last action repeated) and the padding is dropped after sampling and
ignored by the loss.

How the past actions are used. Default (``inpaint_past=False``, the paper's eq. seq): they are
the first two steps of the generated sequence, conditioned on o_{t-1}, o_t only, and the loss covers
all 66 steps; in the reply they are replaced by the executed ones, so every candidate starts from
what the robot did. Option ``inpaint_past=True``: they are *inpainted* as known values (set clean in
a_{t,k} in training, loss on the future only; reset before every reverse step, Diffuser-style).
Measured on the simulated room at the cpu preset (~1,400 steps), the inpainted model's held-out
loss was the same with shuffled images (0.0766 vs 0.0767) and its best-of-8 ADE to the operator's
path barely moved with another frame's images (0.289 vs 0.292 m): the past actions explain the near
future so well that it ignored the camera. The paper's form is the default; at the cpu budget it
needs ``--init-encoder`` (see ``aifnav.train.policy``) to pick up the camera within 20 minutes.

Training: ε-prediction MSE (eq. loss_DP) with K = 100 DDPM steps on the squared-cosine schedule
(Diffusion Policy's default; the paper does not name one). Inference: DDIM with K = 10, all
candidates of one call in one batched forward pass per step, EMA weights.
"""

from __future__ import annotations

import os

import numpy as np
import torch
from torch import nn

from aifnav.models.policy.actions import (
    ActionNormalizer,
    ProposeCall,
    batch_inputs,
    clip_velocity,
    split_rows,
)
from aifnav.models.policy.config import DiffusionConfig
from aifnav.models.policy.ddim import NoiseSchedule
from aifnav.models.policy.obs_encoder import ObsEncoder
from aifnav.models.policy.unet1d import ConditionalUnet1D
from aifnav.models.policy.unet_plan import SamplingPlan


def make_generator(seed: int | None) -> torch.Generator:
    """A CPU generator: seeded, or from OS entropy (never touching torch's global RNG)."""
    gen = torch.Generator()
    gen.manual_seed(int(seed) if seed is not None else int.from_bytes(os.urandom(8), "little"))
    return gen


class DiffusionPolicy(nn.Module):
    """ε_θ(o_t, a_{t,k}, k) with its encoder, schedule and action normaliser."""

    kind = "diffusion"

    def __init__(self, cfg: DiffusionConfig, noise_draws: int = 1) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = ObsEncoder(cfg)
        self.unet = ConditionalUnet1D(2, cfg.cond_dim, cfg.down_dims, cfg.step_embed_dim,
                                      cfg.kernel_size, cfg.n_groups)
        self.normalizer = ActionNormalizer()
        self.schedule = NoiseSchedule(cfg.train_steps, cfg.beta_schedule, cfg.beta_start,
                                      cfg.beta_end, cfg.clip_sample)
        self.noise_draws = noise_draws
        # False: sample through the UNet's modules on the CPU too (the reference the plan is
        # tested and timed against)
        self.use_plan = True

    def _pad(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 2 + T_F, 2) → (B, horizon, 2), the last step repeated."""
        extra = self.cfg.horizon - x.shape[1]
        return torch.cat([x, x[:, -1:].expand(-1, extra, -1)], 1) if extra else x

    def loss(self, images: torch.Tensor, actions: torch.Tensor,
             generator: torch.Generator | None = None) -> torch.Tensor:
        """eq. (loss_DP): MSE(ε_k, ε_θ(o_t, a_{t,k}, k)). images (B, 2, H, W, 3) uint8,
        actions (B, 2 + T_F, 2) raw m/s, rad/s."""
        r, p, s = self.noise_draws, self.cfg.past_steps, self.cfg.seq_len
        cond = self.encoder(images).repeat_interleave(r, 0)  # (B·r, C)
        x0 = self._pad(self.normalizer.normalize(actions)).repeat_interleave(r, 0)
        b = x0.shape[0]
        k = torch.randint(0, self.cfg.train_steps, (b,), generator=generator).to(x0.device)
        eps = torch.randn(x0.shape, generator=generator).to(x0)
        xk = self.schedule.add_noise(x0, eps, k)
        lo = 0
        if self.cfg.inpaint_past and p:
            xk = torch.cat([x0[:, :p], xk[:, p:]], 1)
            lo = p
        pred = self.unet(xk, k, cond)
        return ((pred - eps)[:, lo:s] ** 2).mean()

    # inference_mode, not no_grad: no version counters or view tracking (measured 7 % faster)
    @torch.inference_mode()
    def sample(self, cond: torch.Tensor, past: torch.Tensor,
               generator: torch.Generator | list[tuple[torch.Generator, int]]) -> torch.Tensor:
        """DDIM reverse process. cond (B, C), past (B, 2, 2) normalised → (B, horizon, 2).

        ``generator``: one for all B rows, or (generator, rows) per request of a batch, each
        drawing its rows' noise as it would alone (so a batched request gets its own numbers)."""
        p, steps = self.cfg.past_steps, self.cfg.infer_steps
        shape = (cond.shape[0], self.cfg.horizon, 2)
        gens = generator if isinstance(generator, list) else [(generator, shape[0])]

        def randn() -> torch.Tensor:
            return torch.cat([torch.randn((rows, *shape[1:]), generator=g)
                              for g, rows in gens]).to(cond)

        x = randn()  # a_{t,K} ~ N(0, I)
        inpaint = self.cfg.inpaint_past and p > 0
        ks = self.schedule.timesteps(steps)
        # On the CPU the UNet runs a plan of these steps (unet_plan.py: faster there, the same
        # numbers to float rounding); elsewhere its modules, the plan being measured on no other
        # device.
        plan = (SamplingPlan(self.unet, ks, cond)
                if self.use_plan and cond.device.type == "cpu" else None)
        for i, k in enumerate(ks):
            if inpaint:  # 1. the known past actions, clean, at every step
                x[:, :p] = past
            kk = torch.full((shape[0],), k, dtype=torch.long, device=cond.device)
            eps = self.unet(x, kk, cond, plan.step(i) if plan else None)  # 2. predicted noise
            noise = randn() if self.cfg.eta > 0 else None
            x = self.schedule.ddim_step(eps, k, x, steps, self.cfg.eta, noise)  # 3. step
        if inpaint:
            x[:, :p] = past
        return x

    @torch.inference_mode()
    def propose(self, images, past_actions, num_candidates: int, seed: int | None = None,
                n: int = 0) -> np.ndarray:
        """images (2, H, W, 3) uint8 [o_{t-1}, o_t], past (2, 2) → (num, 2 + T_F, 2) float32."""
        return self.propose_batch([ProposeCall(images, past_actions, num_candidates, seed, n)])[0]

    @torch.inference_mode()
    def propose_batch(self, calls: list[ProposeCall]) -> list[np.ndarray]:
        """:meth:`propose` of several robots in one batched reverse process: each call's images
        encoded once, its candidates sampled from its own seed; → one (num, 2 + T_F, 2) each."""
        c = self.cfg
        imgs, past, past_np = batch_inputs(calls, c.image_hw, c.past_steps, self.normalizer)
        counts = [call.num_candidates for call in calls]
        reps = torch.tensor(counts, device=imgs.device)
        cond = self.encoder(imgs).repeat_interleave(reps, 0)  # (Σ num, C)
        gens = [(make_generator(call.seed), k) for call, k in zip(calls, counts, strict=True)]
        x = self.sample(cond, past.repeat_interleave(reps, 0), gens)
        a = clip_velocity(self.normalizer.unnormalize(x[:, : c.seq_len]).cpu().numpy())
        out = split_rows(a, counts)
        if c.past_steps:
            for cand, done in zip(out, past_np, strict=True):
                cand[:, : c.past_steps] = done  # exactly what was executed
        return out  # each (num, 2 + T_F, 2)
