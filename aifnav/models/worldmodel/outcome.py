"""The outcome model: what each candidate will make the robot see and feel (an option).

Measured (``results/rank``): the MTRSSM's 64-step imagination barely reacts to the command, so
the extrinsic term computed on it ranks candidates at Spearman 0.10–0.15 against the same term on
the frames really seen along each candidate, and its bump head sees too few of the collisions.
Yet with perfect imagination (the ``render-*`` bounds of ``eval nav``) the paper's extrinsic term
and a bump term together choose well. What a decision needs from imagination is the *outcome*
in the two modalities the preferences are over, not pixel-sharp frames.

This model predicts exactly that, trained with direct multi-step supervision (as self-supervised
collision predictors for navigation are, Kahn et al., ICRA 2018):

    h_0 = E(o_{t−1}, o_t);   h_k = GRU(h_{k−1}, A(a_{t+k−1}))   for k = 1 … T_F
    f̂_k = W_f h_k ≈ f(o_{t+k}),   p̂_k = σ(w_b h_k) ≈ p(bump during step t + k − 1)

The extrinsic value is then f's distance between f̂_k and f(o_g) (the paper's term, read from the
predicted outcome) and the bump's expected surprise under its preference (``bump.py``). The
epistemic value stays the MTRSSM's (it is about the latent state, which this model has none of).
Commands enter normalised to [−1, 1] (``action_input``).

Its data: the roaming recordings, and the policy's own candidates driven from sampled poses
(``aifnav collect outcomes``, ``train outcome --counterfactual``). Trained on roaming alone its
bump is underconfident where the robot navigates: on held-out candidates the mean p fell from
0.19 to 0.07 over steps 1–8 … 33–64 while the true rate rose from 0.20 to 0.36, so its term was
small beside the extrinsic one (``aifnav eval outcome``, ``results/outcome/``).
"""

from __future__ import annotations

import torch
from torch import nn

from aifnav.models.worldmodel.action_input import action_input
from aifnav.models.worldmodel.bump import expected_surprise
from aifnav.models.worldmodel.config import OutcomeConfig


class OutcomeModel(nn.Module):
    def __init__(self, cfg: OutcomeConfig) -> None:
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        c_in = 6  # the two latest frames, stacked
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.SiLU()]
            c_in = c
        self.conv = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(cfg.pool_hw), nn.Flatten())
        flat = c_in * cfg.pool_hw[0] * cfg.pool_hw[1]
        self.start = nn.Sequential(nn.Linear(flat, cfg.hidden), nn.SiLU(),
                                   nn.Linear(cfg.hidden, cfg.hidden), nn.Tanh())
        self.action = nn.Sequential(nn.Linear(2, cfg.action_embed), nn.SiLU())
        self.gru = nn.GRU(cfg.action_embed, cfg.hidden, batch_first=True)
        self.feature = nn.Linear(cfg.hidden, cfg.feature_dim)
        self.bump = nn.Linear(cfg.hidden, 1)

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, 2, 3, H, W) in [0, 1], the previous frame then the latest → h_0 (B, hidden)."""
        return self.start(self.conv(frames.flatten(1, 2) - 0.5))

    def rollout(self, h0: torch.Tensor, actions: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """h_0 (B, hidden), commands (B, T, 2) raw (v, w) → f̂ (B, T, D), bump logits (B, T)."""
        h, _ = self.gru(self.action(action_input(actions, True)), h0.unsqueeze(0).contiguous())
        return self.feature(h), self.bump(h).squeeze(-1)

    def forward(self, frames: torch.Tensor, actions: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.rollout(self.encode(frames), actions)


@torch.no_grad()
def outcome_terms(model: OutcomeModel, feature, frames: torch.Tensor, candidates: torch.Tensor,
                  goal_feature: torch.Tensor, prefix: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The extrinsic values of each candidate read from its predicted outcome.

    frames (2, 3, H, W): o_{t−1}, o_t; candidates (n, T, 2) commands a_t …; prefix (P, 2)
    commands executed first (the rest of a running plan: rolled, not returned); goal_feature
    (D,) f(o_g); ``feature``: the f whose distance the extrinsic term uses.
    → extrinsic (n, T) = distance(f̂, f(o_g)), bump (n, T) = its expected surprise (nats).
    """
    n, steps = candidates.shape[:2]
    acts = candidates
    p = 0 if prefix is None else len(prefix)
    if p:
        acts = torch.cat([prefix.view(1, p, 2).expand(n, p, 2), candidates], dim=1)
    h0 = model.encode(frames.unsqueeze(0)).expand(n, -1)
    f_hat, logit = model.rollout(h0, acts)
    f_hat, logit = f_hat[:, p:], logit[:, p:]
    extrinsic = feature.distance(f_hat, goal_feature.view(1, 1, -1))
    return extrinsic, expected_surprise(torch.sigmoid(logit), model.cfg.bump_preference)
