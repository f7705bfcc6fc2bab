"""The belief (the world model's recurrent state) and categorical-latent helpers (Section III-D).

The belief is a value, passed in and returned, never hidden in a module: the service, the trainer,
the evaluator and the EFE rollout share one code path. ``Belief`` is a NamedTuple of tensors with
the batch first; a one-level RSSM leaves the higher-level fields zero-width ``(B, 0)``.

Categorical latents (DreamerV2/V3 tricks, used by every model here):

- *straight-through sampling* — the forward value is a one-hot sample, the gradient that of the
  class probabilities (``one_hot + (probs - probs.detach())``, exactly one-hot forward), so the
  sampler is differentiable;
- *1 % uniform mix* (``unimix``) — probs = 0.99 softmax + 0.01 uniform; keeps every class
  possible, so KL terms stay finite and the epistemic KL of imagination cannot blow up on a class
  the prior has driven to zero;
- sampling by inverse CDF from **one uniform number per categorical variable**, so a caller can
  pre-draw the noise (``(…, groups)`` uniforms) and two code paths that consume the same noise
  produce the same samples (the EFE batched-vs-loop test relies on it).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F


class Belief(NamedTuple):
    """z_t = {z^h_t, z^l_t}, z^h = {d^h, s^h}, z^l = {d^l, s^l} (Section III-D), batch first.

    ``u_h``/``u_l`` are the MTRNN internal (pre-tanh) states, d = tanh(u); a GRU RSSM stores its
    hidden state in ``d_l`` and leaves ``u_*`` zero-width. ``s_*`` are flattened one-hots.
    """

    d_h: torch.Tensor  # (B, Dh)
    s_h: torch.Tensor  # (B, Gh*Kh)
    d_l: torch.Tensor  # (B, Dl)
    s_l: torch.Tensor  # (B, Gl*Kl)
    u_h: torch.Tensor  # (B, Dh) or (B, 0)
    u_l: torch.Tensor  # (B, Dl) or (B, 0)

    def detach(self) -> Belief:
        """Cut the graph (the TBPTT boundary)."""
        return Belief(*(t.detach() for t in self))

    def repeat(self, k: int) -> Belief:
        """Each batch row repeated ``k`` times consecutively: (B, ·) → (B*k, ·)."""
        return Belief(*(t.repeat_interleave(k, dim=0) for t in self))

    def index(self, idx) -> Belief:
        return Belief(*(t[idx] for t in self))

    def to(self, *args, **kwargs) -> Belief:
        return Belief(*(t.to(*args, **kwargs) for t in self))

    @property
    def batch(self) -> int:
        return self.d_l.shape[0]

    def features(self) -> torch.Tensor:
        """[d^h, s^h, d^l, s^l]: what the decoder p(o_t | z^h_t, z^l_t) reads. (B, F)"""
        return torch.cat([self.d_h, self.s_h, self.d_l, self.s_l], dim=-1)


def stack_beliefs(beliefs: list[Belief], dim: int = 1) -> Belief:
    """A list over time of (B, ·) beliefs → one Belief of (B, T, ·) tensors."""
    return Belief(*(torch.stack(ts, dim=dim) for ts in zip(*beliefs, strict=True)))


def probs_from_logits(logits: torch.Tensor, classes: int, unimix: float) -> torch.Tensor:
    """(…, G*K) logits → (…, G, K) probabilities with the uniform mix."""
    p = F.softmax(logits.unflatten(-1, (-1, classes)), dim=-1)
    if unimix > 0:
        p = (1.0 - unimix) * p + unimix / classes
    return p


def sample_st(probs: torch.Tensor, noise: torch.Tensor | None = None,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """Straight-through one-hot sample of (…, G, K) probs, flattened to (…, G*K).

    ``noise`` (…, G) uniforms in [0, 1) picks the class by inverse CDF; drawn here when None.
    """
    if noise is None:
        noise = torch.rand(probs.shape[:-1], generator=generator, device=probs.device,
                           dtype=probs.dtype)
    cdf = probs.detach().cumsum(-1)
    idx = (cdf < noise.unsqueeze(-1)).sum(-1).clamp_max(probs.shape[-1] - 1)
    hot = F.one_hot(idx, probs.shape[-1]).to(probs.dtype)
    return (hot + (probs - probs.detach())).flatten(-2)  # exactly one-hot forward


def kl_categorical(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """KL[q ‖ p] of (…, G, K) factorised categoricals, summed over the G variables. (…,)"""
    return (q * (q.clamp_min(1e-12).log() - p.clamp_min(1e-12).log())).sum((-2, -1))


def kl_loss(q: torch.Tensor, p: torch.Tensor, balance: float, free_nats: float) -> torch.Tensor:
    """β-free KL term of L_WM with KL balancing and free bits (DreamerV2), per (…,) element.

    balance·KL[sg(q) ‖ p] + (1-balance)·KL[q ‖ sg(p)]: the prior is pulled towards the posterior
    faster than the posterior towards the prior, which keeps the posterior informative. Each side
    is clipped from below at ``free_nats``, so a KL already under that budget gives no gradient and
    the latents are not squeezed into uselessness early in training.
    """
    dyn = kl_categorical(q.detach(), p).clamp_min(free_nats)
    rep = kl_categorical(q, p.detach()).clamp_min(free_nats)
    return balance * dyn + (1.0 - balance) * rep


# ----------------------------------------------------------------- steps shared by all models


def observe_step(model, belief: Belief, action_prev: torch.Tensor,
                 obs: torch.Tensor, generator: torch.Generator | None = None
                 ) -> tuple[Belief, dict]:
    """One filtering step: prior transition, then q^l(s^l | d^l, e(o)) and a sample from it.

    ``obs`` is an image (B, 3, H, W) in [0, 1] or an embedding (B, E). stats holds the prior and
    posterior probabilities (and the model's ``extra``) and ``kl_l`` (B,) = KL[q^l ‖ p^l].
    """
    embed = model.encode(obs) if obs.dim() == 4 else obs
    pred, prior_l, extra = model.predict(belief, action_prev, generator=generator)
    post_l = model.posterior(pred, embed)
    s_l = sample_st(post_l, generator=generator)
    stats = {"prior_l": prior_l, "post_l": post_l, "kl_l": kl_categorical(post_l, prior_l),
             **extra}
    return pred._replace(s_l=s_l), stats


def imagine_step(model, belief: Belief, action_prev: torch.Tensor,
                 generator: torch.Generator | None = None) -> Belief:
    """One open-loop step: s^h from q^h (as in Fig. 4), ŝ^l from the lower prior p^l(s^l | d^l)."""
    pred, prior_l, _ = model.predict(belief, action_prev, generator=generator)
    return pred._replace(s_l=sample_st(prior_l, generator=generator))


def recon_loss(model, beliefs: Belief, images: torch.Tensor) -> torch.Tensor:
    """−log p(o_t | z_t) up to a constant: summed squared error per image, (B, T).

    ``beliefs`` holds (B, T, ·) tensors; all B·T images are decoded in one batch.
    """
    b, t = images.shape[:2]
    flat = Belief(*(x.flatten(0, 1) for x in beliefs))
    recon = model.decode(flat)
    return (recon - images.flatten(0, 1)).pow(2).sum((1, 2, 3)).view(b, t)
