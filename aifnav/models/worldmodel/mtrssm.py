"""Multiple-timescale RSSM (Section III-D, Fig. 4; DESIGN §6).

Latent z_t = {z^h_t, z^l_t}, z^h = {d^h, s^h}, z^l = {d^l, s^l}. Transitions:

    d^h_t = f^h(d^h_{t-1}, s^h_{t-1}; τ^h)                 (MTRNN, slow)
    d^l_t = f^l(z^l_{t-1}, s^h_t, a_{t-1}; τ^l)            (MTRNN, fast)

MTRNN leaky-integrator units (Yamashita & Tani 2008), exactly:

    u_t = (1 - 1/τ) u_{t-1} + (1/τ) (W x_t + b),   d_t = tanh(u_t),

with x_t the concatenated inputs above (d_{t-1} included, so W holds the recurrent weights too).
τ^h = 64 makes d^h move ~1/64 of the way to its target a step (long-horizon context), τ^l = 4
lets d^l follow the scene.

Stochastic states (categorical, straight-through, 1 % unimix; see ``belief.py``):

    p^h(s^h_t | d^h_t)          q^h(s^h_t | d^h_t, d^l_{t-1}, s^l_{t-1})
    p^l(s^l_t | d^l_t)          q^l(s^l_t | d^l_t, e(o_t))

The paper writes q^h(s^h_t | d^h_t, d^l_t), but d^l_t is itself computed from s^h_t, and Fig. 4
samples s^h (2) before updating d^l (3). We therefore condition q^h on what d^l_t is built from
apart from s^h_t: z^l_{t-1} = (d^l_{t-1}, s^l_{t-1}). q^h needs no observation, which is why the
EFE rollout (and open-loop imagination) can draw s^h from it.

Loss L_WM (eq. L_WM), per step, summed over the TBPTT chunk and averaged over the batch:

    β KL[q^l ‖ p^l] + β KL[q^h ‖ p^h] + ‖o_t − ô_t‖² + w ‖sg(d^l_t) − μ^h(z^h_{t-1})‖²

- both KLs with balancing 0.8 and free bits 1 nat (``belief.kl_loss``);
- image term: unit-variance Gaussian, summed squared error (Dreamer's convention);
- −log p^h(d^l_t | z^h_{t-1}): unit-variance Gaussian with mean μ^h(z^h_{t-1}); the target d^l_t is
  stop-gradient so that the higher level learns to predict the lower dynamics rather than the lower
  level being flattened to be predictable (the image term alone shapes d^l).
"""

from __future__ import annotations

import torch
from torch import nn

from aifnav.models.worldmodel.action_input import action_input
from aifnav.models.worldmodel.belief import (
    Belief,
    imagine_step,
    kl_categorical,
    kl_loss,
    observe_step,
    probs_from_logits,
    recon_loss,
    sample_st,
    stack_beliefs,
)
from aifnav.models.worldmodel.config import WorldModelConfig
from aifnav.models.worldmodel.decoder import Decoder
from aifnav.models.worldmodel.encoder import Encoder
from aifnav.models.worldmodel.overshoot import extra_terms

# what predict() returns beside the lower prior by default: everything training reads
EXTRAS = ("prior_h", "post_h", "dl_mean")


def mlp(i: int, h: int, o: int) -> nn.Sequential:
    """Linear → LayerNorm → SiLU → Linear: the prior/posterior head of every latent."""
    return nn.Sequential(nn.Linear(i, h), nn.LayerNorm(h), nn.SiLU(), nn.Linear(h, o))


class MTRNNCell(nn.Module):
    """u' = (1 − 1/τ) u + (1/τ)(W x + b), d' = tanh(u'). Returns (u', d')."""

    def __init__(self, in_dim: int, units: int, tau: float) -> None:
        super().__init__()
        self.lin = nn.Linear(in_dim, units)
        self.alpha = 1.0 / tau

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = (1.0 - self.alpha) * u + self.alpha * self.lin(x)
        return u, torch.tanh(u)


class MTRSSM(nn.Module):
    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        (gh, kh), (gl, kl) = cfg.s_h, cfg.s_l
        self.sh_dim, self.sl_dim = gh * kh, gl * kl
        self.encoder = Encoder(cfg)
        self.f_h = MTRNNCell(cfg.d_h + self.sh_dim, cfg.d_h, cfg.tau_h)
        self.f_l = MTRNNCell(cfg.d_l + self.sl_dim + self.sh_dim + cfg.action_dim, cfg.d_l,
                             cfg.tau_l)
        self.prior_h = mlp(cfg.d_h, cfg.hidden, self.sh_dim)
        self.post_h = mlp(cfg.d_h + cfg.d_l + self.sl_dim, cfg.hidden, self.sh_dim)
        self.prior_l = mlp(cfg.d_l, cfg.hidden, self.sl_dim)
        self.post_l = mlp(cfg.d_l + cfg.embed_dim, cfg.hidden, self.sl_dim)
        self.dl_head = mlp(cfg.d_h + self.sh_dim, cfg.hidden, cfg.d_l)  # μ^h(z^h_{t-1})
        feat = cfg.d_h + self.sh_dim + cfg.d_l + self.sl_dim
        self.decoder = Decoder(cfg, feat)
        # option (overshoot.py): f(o_t) read from the state; None in the paper's model
        self.feature_head = mlp(feat, cfg.hidden, cfg.feature_head) if cfg.feature_head else None
        self.bump_head = mlp(feat, cfg.hidden, 1) if cfg.bump_head else None  # option (bump.py)

    # ------------------------------------------------------------------ state
    def initial(self, batch: int) -> Belief:
        p = next(self.parameters())
        z = lambda n: torch.zeros(batch, n, device=p.device, dtype=p.dtype)  # noqa: E731
        c = self.cfg
        return Belief(z(c.d_h), z(self.sh_dim), z(c.d_l), z(self.sl_dim), z(c.d_h), z(c.d_l))

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) → (B, E)."""
        return self.encoder(image)

    def decode(self, belief: Belief) -> torch.Tensor:
        """p(o_t | z^h_t, z^l_t) mean, (B, 3, H, W)."""
        return self.decoder(belief.features())

    # ------------------------------------------------------------------ one step (Fig. 4)
    def predict(self, belief: Belief, action_prev: torch.Tensor,
                noise_h: torch.Tensor | None = None,
                generator: torch.Generator | None = None,
                extras: tuple[str, ...] = EXTRAS) -> tuple[Belief, torch.Tensor, dict]:
        """Steps (1)–(4) of Fig. 4 for a (B, 2) previous action. Returns the belief with d^h_t,
        s^h_t ~ q^h, d^l_t new (s_l still s^l_{t-1}), the lower prior (B, Gl, Kl) and extras
        (higher prior/posterior probabilities, μ^h(z^h_{t-1}) (B, Dl)). ``extras``: the ones to
        compute besides ``post_h`` (which (2) samples from); an imagined rollout needs no
        μ^h (a training term) and the paper's epistemic term no p^h: two MLPs a step fewer.
        """
        c = self.cfg
        out: dict = {}
        if "dl_mean" in extras:
            out["dl_mean"] = self.dl_head(torch.cat([belief.d_h, belief.s_h], -1))
        u_h, d_h = self.f_h(torch.cat([belief.d_h, belief.s_h], -1), belief.u_h)        # (1)
        if "prior_h" in extras:
            out["prior_h"] = probs_from_logits(self.prior_h(d_h), c.s_h[1], c.unimix)
        post_h = probs_from_logits(
            self.post_h(torch.cat([d_h, belief.d_l, belief.s_l], -1)), c.s_h[1], c.unimix)
        s_h = sample_st(post_h, noise_h, generator)                                       # (2)
        a = action_input(action_prev, c.action_norm)
        u_l, d_l = self.f_l(torch.cat([belief.d_l, belief.s_l, s_h, a], -1),
                            belief.u_l)                                                   # (3)
        prior_l = probs_from_logits(self.prior_l(d_l), c.s_l[1], c.unimix)                # (4)
        pred = Belief(d_h, s_h, d_l, belief.s_l, u_h, u_l)
        return pred, prior_l, {**out, "post_h": post_h}

    def posterior(self, belief: Belief, embed: torch.Tensor) -> torch.Tensor:
        """q^l(s^l_t | d^l_t, e(o_t)) for (B, E) embeddings → (B, Gl, Kl)."""
        logits = self.post_l(torch.cat([belief.d_l, embed], -1))
        return probs_from_logits(logits, self.cfg.s_l[1], self.cfg.unimix)

    def observe(self, belief: Belief, action_prev: torch.Tensor, obs: torch.Tensor,
                generator: torch.Generator | None = None) -> tuple[Belief, dict]:
        """Filtering step with an image (B, 3, H, W) or embedding (B, E); see ``observe_step``."""
        return observe_step(self, belief, action_prev, obs, generator)

    def imagine(self, belief: Belief, action_prev: torch.Tensor,
                generator: torch.Generator | None = None) -> Belief:
        """Open-loop step: s^h ~ q^h, ŝ^l ~ p^l (B, ·)."""
        return imagine_step(self, belief, action_prev, generator)

    # ------------------------------------------------------------------ L_WM
    def loss(self, images: torch.Tensor, actions_prev: torch.Tensor, belief: Belief,
             generator: torch.Generator | None = None, features: torch.Tensor | None = None,
             bumps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float], Belief]:
        """L_WM over a (B, T, 3, H, W) chunk with actions a_{t-1} (B, T, 2), from ``belief``.

        ``features`` (B, T, D) = f(o_t) feed the feature head when the model has one, ``bumps``
        (B, T) the bump flags of the steps that led to each frame its bump head (``bump.py``);
        the options of ``overshoot.py`` add their terms (nothing when off).

        Returns the scalar loss (mean over B of the sum over T, divided by T so the scale does
        not depend on the chunk length), float metrics, and the final belief (not detached).
        """
        c = self.cfg
        b, t = images.shape[:2]
        embeds = self.encoder(images.flatten(0, 1)).view(b, t, -1)
        beliefs, posts, kls_l, kls_h, kl_raw_l, kl_raw_h, dl_err = [], [], [], [], [], [], []
        for k in range(t):
            belief, st = self.observe(belief, actions_prev[:, k], embeds[:, k], generator)
            beliefs.append(belief)
            posts.append(st["post_l"])
            kls_l.append(kl_loss(st["post_l"], st["prior_l"], c.kl_balance, c.free_nats))
            kls_h.append(kl_loss(st["post_h"], st["prior_h"], c.kl_balance, c.free_nats))
            kl_raw_l.append(st["kl_l"].detach())
            kl_raw_h.append(kl_categorical(st["post_h"], st["prior_h"]).detach())
            dl_err.append((belief.d_l.detach() - st["dl_mean"]).pow(2).sum(-1))
        seq = stack_beliefs(beliefs)
        rec = recon_loss(self, seq, images)                                   # (B, T)
        kl_l, kl_h, dl = torch.stack(kls_l, 1), torch.stack(kls_h, 1), torch.stack(dl_err, 1)
        total = rec + c.beta * (kl_l + kl_h) + c.dl_pred_weight * dl
        extra, extra_metrics = extra_terms(self, seq, torch.stack(posts, 1), actions_prev, images,
                                           features, generator, bumps)
        loss = total.mean() + extra
        metrics = {
            "loss": float(loss.detach()),
            "recon_mse": float(rec.detach().mean()) / images[0, 0].numel(),
            "kl_l": float(torch.stack(kl_raw_l).mean()),
            "kl_h": float(torch.stack(kl_raw_h).mean()), "dl_pred": float(dl.detach().mean()),
            **extra_metrics,
        }
        return loss, metrics, belief
