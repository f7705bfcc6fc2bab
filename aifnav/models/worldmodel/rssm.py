"""RSSM ablation (Hafner et al.; Section IV-H "RSSM", Table I) and its multi-layer/larger variants.

One timescale:  h_t = GRU(h_{t-1}, x_t), x_t = MLP([s_{t-1}, a_{t-1}])   (deterministic)
                p(s_t | h_t),  q(s_t | h_t, e(o_t))                         (categorical 8×8)

``rssm2``/``rssm3`` stack 2/3 GRU layers (layer k reads layer k−1's new state); the prior, the
posterior and the decoder read all layers concatenated. ``rssm-large`` is one wide layer. Widths in
``config.RSSM_LAYERS``. Same encoder, decoder, categorical tricks and loss as the MTRSSM, minus the
higher level: L = β KL[q ‖ p] + ‖o − ô‖².

The Belief keeps the concatenated GRU states in ``d_l`` and s in ``s_l``; the higher-level fields
and the MTRNN u states are zero-width, so every caller (trainer, EFE, service) is model-agnostic.
"""

from __future__ import annotations

import torch
from torch import nn

from aifnav.models.worldmodel.action_input import action_input
from aifnav.models.worldmodel.belief import (
    Belief,
    imagine_step,
    kl_loss,
    observe_step,
    probs_from_logits,
    recon_loss,
    stack_beliefs,
)
from aifnav.models.worldmodel.config import WorldModelConfig
from aifnav.models.worldmodel.decoder import Decoder
from aifnav.models.worldmodel.encoder import Encoder
from aifnav.models.worldmodel.mtrssm import mlp
from aifnav.models.worldmodel.overshoot import extra_terms


class RSSM(nn.Module):
    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        if not cfg.rssm_layers:
            raise ValueError(f"rssm_layers must list GRU widths for kind {cfg.kind!r}, "
                             f"got {cfg.rssm_layers}")
        self.cfg = cfg
        g, k = cfg.s_l
        self.s_dim = g * k
        self.widths = list(cfg.rssm_layers)
        self.d_dim = sum(self.widths)
        self.encoder = Encoder(cfg)
        self.inp = nn.Sequential(nn.Linear(self.s_dim + cfg.action_dim, cfg.hidden),
                                 nn.LayerNorm(cfg.hidden), nn.SiLU())
        ins = [cfg.hidden, *self.widths[:-1]]
        self.cells = nn.ModuleList(nn.GRUCell(i, w) for i, w in zip(ins, self.widths, strict=True))
        self.prior_net = mlp(self.d_dim, cfg.hidden, self.s_dim)
        self.post_net = mlp(self.d_dim + cfg.embed_dim, cfg.hidden, self.s_dim)
        self.decoder = Decoder(cfg, self.d_dim + self.s_dim)
        self.feature_head = (mlp(self.d_dim + self.s_dim, cfg.hidden, cfg.feature_head)
                             if cfg.feature_head else None)
        self.bump_head = mlp(self.d_dim + self.s_dim, cfg.hidden, 1) if cfg.bump_head else None

    def initial(self, batch: int) -> Belief:
        p = next(self.parameters())
        z = lambda n: torch.zeros(batch, n, device=p.device, dtype=p.dtype)  # noqa: E731
        return Belief(z(0), z(0), z(self.d_dim), z(self.s_dim), z(0), z(0))

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) → (B, E)."""
        return self.encoder(image)

    def decode(self, belief: Belief) -> torch.Tensor:
        """p(o_t | h_t, s_t) mean, (B, 3, H, W)."""
        return self.decoder(belief.features())

    def predict(self, belief: Belief, action_prev: torch.Tensor,
                noise_h: torch.Tensor | None = None,
                generator: torch.Generator | None = None,
                extras: tuple[str, ...] = ()) -> tuple[Belief, torch.Tensor, dict]:
        """h_t from (h_{t-1}, s_{t-1}, a_{t-1}) and the prior p(s_t | h_t) (B, G, K).

        ``noise_h`` and ``extras`` are accepted and unused (one level: there is no higher
        sample to draw, nothing else to return).
        """
        x = self.inp(torch.cat([belief.s_l, action_input(action_prev, self.cfg.action_norm)], -1))
        hs = torch.split(belief.d_l, self.widths, dim=-1)
        new = []
        for cell, h in zip(self.cells, hs, strict=True):
            x = cell(x, h)
            new.append(x)
        d = torch.cat(new, -1)
        prior = probs_from_logits(self.prior_net(d), self.cfg.s_l[1], self.cfg.unimix)
        return belief._replace(d_l=d), prior, {}

    def posterior(self, belief: Belief, embed: torch.Tensor) -> torch.Tensor:
        """q(s_t | h_t, e(o_t)) → (B, G, K)."""
        logits = self.post_net(torch.cat([belief.d_l, embed], -1))
        return probs_from_logits(logits, self.cfg.s_l[1], self.cfg.unimix)

    def observe(self, belief: Belief, action_prev: torch.Tensor, obs: torch.Tensor,
                generator: torch.Generator | None = None) -> tuple[Belief, dict]:
        return observe_step(self, belief, action_prev, obs, generator)

    def imagine(self, belief: Belief, action_prev: torch.Tensor,
                generator: torch.Generator | None = None) -> Belief:
        return imagine_step(self, belief, action_prev, generator)

    def loss(self, images: torch.Tensor, actions_prev: torch.Tensor, belief: Belief,
             generator: torch.Generator | None = None, features: torch.Tensor | None = None,
             bumps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float], Belief]:
        """β KL + image term over a (B, T, 3, H, W) chunk; same conventions as MTRSSM.loss."""
        c = self.cfg
        b, t = images.shape[:2]
        embeds = self.encoder(images.flatten(0, 1)).view(b, t, -1)
        beliefs, posts, kls, raw = [], [], [], []
        for k in range(t):
            belief, st = self.observe(belief, actions_prev[:, k], embeds[:, k], generator)
            beliefs.append(belief)
            posts.append(st["post_l"])
            kls.append(kl_loss(st["post_l"], st["prior_l"], c.kl_balance, c.free_nats))
            raw.append(st["kl_l"].detach())
        seq = stack_beliefs(beliefs)
        rec = recon_loss(self, seq, images)
        extra, extra_metrics = extra_terms(self, seq, torch.stack(posts, 1), actions_prev, images,
                                           features, generator, bumps)
        loss = (rec + c.beta * torch.stack(kls, 1)).mean() + extra
        metrics = {"loss": float(loss.detach()),
                   "recon_mse": float(rec.detach().mean()) / images[0, 0].numel(),
                   "kl_l": float(torch.stack(raw).mean()), "kl_h": 0.0, "dl_pred": 0.0,
                   **extra_metrics}
        return loss, metrics, belief
