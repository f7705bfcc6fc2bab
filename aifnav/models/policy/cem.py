"""Cross-entropy method baseline (Section IV-I, "Cross-Entropy Method").

Velocity sequences are optimised directly: each of 10 iterations samples 50 sequences from a
diagonal Gaussian over the T_F future (v, w), scores them by their EFE G (lower is better), and
refits the Gaussian's mean and standard deviation to the best 10 % (5 elites). The mean of the final
distribution is the optimised sequence.

What a call returns: that mean as the single candidate, shape (1, 2 + T_F, 2) with the two past
actions prepended, whatever ``num_candidates`` asks for: CEM's answer is one sequence, and the
selector's argmin over one candidate is that sequence. CEM needs no trained weights; it starts from
``init_mean``/``init_std`` of its config (standing still, wide enough to cover the velocity limits),
and ignores the images: the world model that scores the samples holds the belief.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from aifnav.models.policy.actions import HIGH, LOW, check_past
from aifnav.models.policy.config import CEMConfig

ScoreFn = Callable[[np.ndarray], np.ndarray]  # candidates (C, T_F, 2) → G (C,)
EfeScorer = Callable[[np.ndarray, int], np.ndarray]  # (candidates, iteration n) → G (C,)


def cem(score: ScoreFn, mean: np.ndarray, std: np.ndarray, samples: int, num_elites: int,
        iterations: int, rng: np.random.Generator, min_std: float = 0.0,
        low: np.ndarray = LOW, high: np.ndarray = HIGH) -> tuple[np.ndarray, list[float]]:
    """The CEM loop. mean, std (T, 2) → (final mean (T, 2), best G of every iteration)."""
    mean = np.asarray(mean, np.float64).copy()
    std = np.asarray(std, np.float64).copy()
    history: list[float] = []
    for _ in range(iterations):
        # 1. sample, inside the velocity limits
        cand = np.clip(mean + std * rng.standard_normal((samples, *mean.shape)), low, high)
        # 2. score every sample by its EFE
        g = np.asarray(score(cand.astype(np.float32)), np.float64).reshape(-1)
        if g.shape != (samples,):
            raise ValueError(f"score must return ({samples},) values, got {g.shape}")
        # 3. refit to the elites (lowest G)
        elites = cand[np.argsort(np.where(np.isnan(g), np.inf, g))[:num_elites]]
        mean = elites.mean(0)
        std = np.maximum(elites.std(0), min_std)
        history.append(float(np.nanmin(g)))
    return np.clip(mean, low, high).astype(np.float32), history


class CEMPolicy:
    """The CEM baseline behind the policy interface; ``scorer`` asks the world model for G."""

    kind = "cem"

    def __init__(self, cfg: CEMConfig, scorer: EfeScorer | None = None) -> None:
        self.cfg = cfg
        self.scorer = scorer
        self.last_history: list[float] = []

    def propose(self, images, past_actions, num_candidates: int, seed: int | None = None,
                n: int = 0) -> np.ndarray:
        """→ (1, 2 + T_F, 2): the final CEM mean after the past actions."""
        if self.scorer is None:
            raise RuntimeError("CEM needs an EFE scorer (the world model) to propose")
        past = check_past(past_actions, self.cfg.past_steps)
        t = self.cfg.future_steps
        mean = np.broadcast_to(np.asarray(self.cfg.init_mean, np.float64), (t, 2))
        std = np.broadcast_to(np.asarray(self.cfg.init_std, np.float64), (t, 2))
        rng = np.random.default_rng(seed)
        scorer = self.scorer
        best, self.last_history = cem(lambda c: scorer(c, n), mean, std, self.cfg.samples,
                                      self.cfg.num_elites, self.cfg.iterations, rng,
                                      self.cfg.min_std)
        return np.concatenate([past, best], 0)[None].astype(np.float32)  # (1, 2 + T_F, 2)
