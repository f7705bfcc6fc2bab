"""EFE terms by latent imagination (Section III-E, eq. EFE_sample, Fig. 4).

From the current belief every candidate is rolled forward T_F steps, all candidates × M × N rollouts
in ONE batch (B = n·M·N, rollout order (i, m, j), j fastest); only time is a Python loop. Each step:

    (1) d^h_τ          MTRNN update
    (2) s^h_τ ~ q^h(s^h | d^h_τ, z^l_{τ-1})                      M samples
    (3) d^l_τ          MTRNN update with candidate action a_{τ-1}
    (4) ŝ^l_τ ~ p^l(s^l | d^l_τ)                                 N samples per s^h
    (5) ô_τ = decoder(z^h_τ, d^l_τ, ŝ^l_τ)
    (6) q^l(s^l | d^l_τ, e(ô_τ)) from the re-encoded ô_τ
        epistemic = KL[q^l ‖ p^l],  extrinsic = MSE(f(ô_τ), f(o_g))
        propagate with s^l_τ ~ q^l.

Reading of "M × N": at every step, rollout (i, m, j) draws its own samples, but from noise that is
*shared*: the higher-level uniforms are indexed (τ, m) — the N rollouts of one m use the same
higher noise, so at τ = 1 (where they share the belief) they hold exactly the same s^h and the
batch is literally M higher samples × N lower samples each; later they stay coupled through the
common noise while their states diverge. The lower-level uniforms are indexed (τ, m, j). All noise
is common across candidates (common random numbers): candidates are compared under identical
sampling noise, so differences in G come from the actions, not from luck (two equal candidates get
equal EFE). Sampling is by inverse CDF from these uniforms (``belief.sample_st``), which is what
lets a per-candidate, per-sample loop reproduce the batch exactly (tests/test_imagine.py).

With ``extrinsic_source = "head"`` (an option, ``overshoot.py``) the extrinsic term reads the
feature head of the imagined state, MSE(head(z_τ), f(o_g)), instead of f(ô_τ); the epistemic term
is unchanged. For a one-level RSSM, steps (1)–(2) do not exist; the higher noise is zero-width
and ignored.
The imagined image is clamped to [0, 1] before it is re-encoded and fed to f, as a real camera
image would be.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from aifnav.models.worldmodel.belief import Belief, kl_categorical, sample_st
from aifnav.models.worldmodel.bump import bump_surprise


class EFENoise(NamedTuple):
    """Uniform noise of one EFE call; see the module docstring for the indexing."""

    h: torch.Tensor  # (T, M, Gh)      higher posterior sample (2)
    prior: torch.Tensor  # (T, M, N, Gl)  lower prior sample (4)
    post: torch.Tensor  # (T, M, N, Gl)   lower posterior sample (6)


def _groups(model) -> tuple[int, int]:
    gh = model.cfg.s_h[0] if hasattr(model, "f_h") else 0
    return gh, model.cfg.s_l[0]


def draw_noise(model, steps: int, m: int, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
               ) -> EFENoise:
    """Uniforms drawn on the generator's device (a CUDA generator draws on the GPU), in the
    order h, prior, post, then moved to ``device``."""
    gh, gl = _groups(model)
    kw = {"generator": generator, "dtype": dtype,
          "device": generator.device if generator is not None else device}
    noise = EFENoise(torch.rand(steps, m, gh, **kw), torch.rand(steps, m, n, gl, **kw),
                     torch.rand(steps, m, n, gl, **kw))
    return EFENoise(*(x.to(device) for x in noise))


@torch.no_grad()
def efe_terms(model, feature, belief: Belief, candidates: torch.Tensor,
              goal_feature: torch.Tensor, M: int, N: int,
              generator: torch.Generator | None = None, noise: EFENoise | None = None,
              with_bump: bool = False) -> tuple[torch.Tensor, ...]:
    """Epistemic and extrinsic terms of eq. EFE_sample, averaged over the M × N samples.

    belief: batch 1, the posterior after o_t; candidates (n, T_F, 2) future actions,
    candidates[:, k] = a_{t+k}, which leads to imagined step k + 1 (o_{t+k+1});
    goal_feature (D,) = f(o_g).
    Returns (epistemic (n, T_F), extrinsic (n, T_F)); ``with_bump`` adds a third, the bump
    modality's expected surprise under its preference (n, T_F) (``bump.py``), or None for a model
    without a bump head.
    """
    if belief.batch != 1:
        raise ValueError(f"belief must have batch 1 (the robot's current belief), "
                         f"got {belief.batch}")
    if candidates.dim() != 3 or candidates.shape[-1] != model.cfg.action_dim:
        raise ValueError(f"candidates must be (n, T_F, {model.cfg.action_dim}), "
                         f"got {tuple(candidates.shape)}")
    if M < 1 or N < 1:
        raise ValueError(f"M and N must be >= 1, got M={M}, N={N}")
    n, steps, _ = candidates.shape
    dtype, device = belief.d_l.dtype, belief.d_l.device
    if noise is None:
        noise = draw_noise(model, steps, M, N, generator, dtype, device)
    gh, gl = noise.h.shape[-1], noise.prior.shape[-1]
    batch = n * M * N
    b = belief.repeat(batch)
    acts = candidates.to(device, dtype).repeat_interleave(M * N, dim=0)  # (B, T, 2), (i, m, j)
    goal = goal_feature.to(device, dtype).view(1, -1)
    from_head = model.cfg.extrinsic_source == "head"
    epistemic = torch.empty(n, steps, dtype=dtype, device=device)
    extrinsic = torch.empty(n, steps, dtype=dtype, device=device)
    bumps = model.bump_head is not None and with_bump
    bump = torch.empty(n, steps, dtype=dtype, device=device) if bumps else None
    for t in range(steps):
        u_h = noise.h[t].view(1, M, 1, gh).expand(n, M, N, gh).reshape(batch, gh)
        u_prior = noise.prior[t].view(1, M, N, gl).expand(n, M, N, gl).reshape(batch, gl)
        u_post = noise.post[t].view(1, M, N, gl).expand(n, M, N, gl).reshape(batch, gl)
        pred, prior_l, _ = model.predict(b, acts[:, t], noise_h=u_h)             # (1)–(4)
        s_hat = sample_st(prior_l, u_prior)
        imagined = pred._replace(s_l=s_hat)
        o_hat = model.decode(imagined).clamp(0.0, 1.0)                           # (5)
        post_l = model.posterior(pred, model.encode(o_hat))                      # (6)
        epistemic[:, t] = kl_categorical(post_l, prior_l).view(n, M * N).mean(1)
        f_hat = model.feature_head(imagined.features()) if from_head else feature(o_hat)
        extrinsic[:, t] = feature.distance(f_hat, goal).view(n, M * N).mean(1)
        if bumps:
            bump[:, t] = bump_surprise(model, imagined).view(n, M * N).mean(1)
        b = pred._replace(s_l=sample_st(post_l, u_post))
    return (epistemic, extrinsic, bump) if with_bump else (epistemic, extrinsic)
