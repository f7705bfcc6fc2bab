"""The ``WorldModel`` interface every model implements, the registry, and the shared L_WM pieces.

Shapes (B batch, T time, E embedding, F decoder features, G×K categorical):

- ``initial(B) -> Belief``
- ``encode(image (B, 3, H, W)) -> (B, E)``; ``decode(belief) -> (B, 3, H, W)``
- ``predict(belief, a_prev (B, 2), noise_h (B, Gh) | None)``
  ``-> (belief', prior_l (B, Gl, Kl), extra)``
  the transition up to the lower prior: every deterministic state and the higher stochastic state of
  step t are new, ``s_l`` is still s^l_{t-1}
- ``posterior(belief', embed (B, E)) -> q^l (B, Gl, Kl)``
- ``observe(belief, a_prev, obs) -> (belief, stats)``: predict + posterior + sample
- ``imagine(belief, a_prev) -> belief``: predict + sample the lower prior
- ``loss(images (B, T, 3, H, W), a_prev (B, T, 2), belief) -> (loss, metrics, belief_T)``
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from aifnav.models.worldmodel.belief import Belief, imagine_step, observe_step, recon_loss  # noqa: F401
from aifnav.models.worldmodel.config import WorldModelConfig
from aifnav.models.worldmodel.mtrssm import MTRSSM
from aifnav.models.worldmodel.rssm import RSSM


@runtime_checkable
class WorldModel(Protocol):
    cfg: WorldModelConfig

    def initial(self, batch: int) -> Belief: ...

    def encode(self, image: torch.Tensor) -> torch.Tensor: ...

    def decode(self, belief: Belief) -> torch.Tensor: ...

    def predict(self, belief: Belief, action_prev: torch.Tensor,
                noise_h: torch.Tensor | None = None,
                generator: torch.Generator | None = None, extras: tuple[str, ...] = ()
                ) -> tuple[Belief, torch.Tensor, dict]: ...

    def posterior(self, belief: Belief, embed: torch.Tensor) -> torch.Tensor: ...

    def observe(self, belief: Belief, action_prev: torch.Tensor, obs: torch.Tensor,
                generator: torch.Generator | None = None) -> tuple[Belief, dict]: ...

    def imagine(self, belief: Belief, action_prev: torch.Tensor,
                generator: torch.Generator | None = None) -> Belief: ...

    def loss(self, images: torch.Tensor, actions_prev: torch.Tensor, belief: Belief,
             generator: torch.Generator | None = None
             ) -> tuple[torch.Tensor, dict[str, float], Belief]: ...


def count_parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def core_parameters(model: torch.nn.Module) -> int:
    """Parameters outside the encoder and decoder (the latent dynamics alone)."""
    skip = {id(p) for name in ("encoder", "decoder") for p in getattr(model, name).parameters()}
    return sum(p.numel() for p in model.parameters() if id(p) not in skip)


def build_world_model(cfg: WorldModelConfig) -> torch.nn.Module:
    """``WORLD_MODELS[cfg.kind](cfg)``."""
    if cfg.kind not in WORLD_MODELS:
        raise ValueError(f"kind must be one of {sorted(WORLD_MODELS)}, got {cfg.kind!r}")
    return WORLD_MODELS[cfg.kind](cfg)


# every kind of Table I; the RSSM class reads its layer widths from cfg.rssm_layers
WORLD_MODELS: dict[str, type] = {
    "mtrssm": MTRSSM, "rssm": RSSM, "rssm2": RSSM, "rssm3": RSSM, "rssm-large": RSSM}
