"""Open-loop (overshooting) terms of the world-model loss, and the feature head (options).

L_WM trains every prior one step ahead of a posterior that has just seen the frame, so the
transition may ignore the action: the next observation corrects it. A decision imagines 64 steps
without observations, and what it needs is that those open-loop states know where the robot will
be. Both options below are beyond the paper and off in its preset (DESIGN §7):

- *latent overshooting* (Hafner et al., PlaNet, 2019, eq. 7): from every filtered state z_t of a
  chunk, roll the prior open-loop with the recorded actions for k = 1…K steps and pull the k-step
  prior of s^l towards the (stop-gradient) posterior that saw o_{t+k}:
  ``KL[sg(q(s^l_{t+k} | o_≤t+k)) ‖ p(s^l_{t+k} | z_t, a_{t:t+k})]``, averaged over depths;
  optionally the decoder's image term on a random subset of the open-loop states
  (``overshoot_recon``), so imagined frames, not only latents, move;
- a *feature head*: an MLP from the state [d^h, s^h, d^l, s^l] to f(o_t), the feature encoder's
  output for the real frame, trained on filtered and open-loop states alike. The extrinsic term
  can then read MSE(head(z), f(o_g)) from the imagined state (``extrinsic_source = "head"``)
  instead of f(decoder(z)), which passes through blurred 64-step pixels.

``overshoot_prior_grad``: whether the open-loop terms reach the lower prior's probabilities
through the straight-through sample. Measured (``results/rank``): with it, the image, feature
and KL terms of uncertain futures all flatten p^l(s^l | d^l) — prior entropy 13.6–15.0 nats vs
11.7 without overshooting (max 16.6) — and a flat prior sampled with common noise gives the same
imagined frames under every command. Without it the open-loop terms shape the deterministic path
(d^l under the actions, decoder, head) and p^l is trained by the one-step KL alone, as in L_WM.
"""

from __future__ import annotations

import torch

from aifnav.models.worldmodel.belief import Belief, kl_categorical, sample_st
from aifnav.models.worldmodel.bump import bump_loss


def flat(b: Belief) -> Belief:
    """(B, T, ·) → (B·T, ·)."""
    return Belief(*(x.flatten(0, 1) for x in b))


def feature_error(model, b: Belief, target: torch.Tensor) -> torch.Tensor:
    """Summed squared error of the feature head, (…, ·) states vs (…, D) targets → (…,)."""
    return (model.feature_head(b.features()) - target).pow(2).sum(-1)


def overshoot_terms(model, seq: Belief, posts_l: torch.Tensor, actions_prev: torch.Tensor,
                    images: torch.Tensor, features: torch.Tensor | None,
                    generator: torch.Generator | None = None,
                    bumps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Open-loop terms over a chunk, a scalar to add to the batch-mean loss, and metrics.

    seq: filtered beliefs (B, T, ·); posts_l: their lower posteriors (B, T, Gl, Kl);
    actions_prev (B, T, 2) with actions_prev[:, t] = a_{t-1}; images (B, T, 3, H, W);
    features (B, T, D) = f(o_t) or None; bumps (B, T) flags of the steps into each frame or None.
    """
    c = model.cfg
    b, t = actions_prev.shape[:2]
    depth = min(c.overshoot, t - 1)
    total = images.new_zeros(())
    kls, recs, feats, hits = [], [], [], []
    cur = seq
    for k in range(1, depth + 1):
        # states at depth k-1 whose targets k-1 … T-2 advance to k … T-1
        start = Belief(*(x[:, :-1] for x in cur))
        n = t - k
        pred, prior_l, _ = model.predict(flat(start), actions_prev[:, k:].flatten(0, 1),
                                         generator=generator)
        s_l = sample_st(prior_l, generator=generator)
        if not c.overshoot_prior_grad:
            s_l = s_l.detach()  # the open-loop terms train the transition, not p^l's spread
        state = pred._replace(s_l=s_l)
        target = posts_l[:, k:].flatten(0, 1).detach()
        # no free bits: the posterior is a fixed target here, so nothing can collapse, and a
        # k-step prior within 1 nat of it should still be pulled closer
        kl = kl_categorical(target, prior_l).mean()
        total = total + c.overshoot_weight * kl / depth
        kls.append(float(kl.detach()))
        if c.overshoot_recon > 0:
            # a random 1/(4 depth) of the open-loop states: over all depths the decoder's extra
            # cost is a quarter of a chunk's (measured: the full chunk's worth made an update
            # 1.4× slower)
            m = max(1, (b * n) // (4 * depth))
            idx = torch.randperm(b * n, generator=generator, device=images.device)[:m]
            real = images[:, k:].flatten(0, 1)[idx]
            rec = (model.decode(state.index(idx)) - real).pow(2).sum((1, 2, 3)).mean()
            total = total + c.overshoot_recon * rec / depth
            recs.append(float(rec.detach()) / real[0].numel())
        if features is not None and model.feature_head is not None:
            fe = feature_error(model, state, features[:, k:].flatten(0, 1)).mean()
            total = total + c.feature_weight * fe / depth
            feats.append(float(fe.detach()))
        if bumps is not None and model.bump_head is not None:
            be = bump_loss(model, state, bumps[:, k:].flatten(0, 1)).mean()
            total = total + c.bump_weight * be / depth
            hits.append(float(be.detach()))
        cur = Belief(*(x.view(b, n, *x.shape[1:]) for x in state))
    metrics = {"os_kl": sum(kls) / max(len(kls), 1)}
    if recs:
        metrics["os_mse"] = sum(recs) / len(recs)
    if feats:
        metrics["os_feat"] = sum(feats) / len(feats)
    if hits:
        metrics["os_bump"] = sum(hits) / len(hits)
    return total, metrics


def extra_terms(model, seq: Belief, posts_l: torch.Tensor, actions_prev: torch.Tensor,
                images: torch.Tensor, features: torch.Tensor | None,
                generator: torch.Generator | None = None,
                bumps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """The options' terms of one chunk (zero when all are off): the feature and bump heads on
    the filtered states, then the overshooting terms. Shapes as :func:`overshoot_terms`."""
    c = model.cfg
    total, metrics = images.new_zeros(()), {}
    if features is not None and model.feature_head is not None:
        fe = feature_error(model, flat(seq), features.flatten(0, 1)).mean()
        total = total + c.feature_weight * fe
        metrics["feat"] = float(fe.detach())
    if bumps is not None and model.bump_head is not None:
        be = bump_loss(model, flat(seq), bumps.flatten(0, 1)).mean()
        total = total + c.bump_weight * be
        metrics["bump"] = float(be.detach())
    if c.overshoot > 0:
        os_total, os_metrics = overshoot_terms(model, seq, posts_l, actions_prev, images,
                                               features, generator, bumps)
        total = total + os_total
        metrics.update(os_metrics)
    return total, metrics
