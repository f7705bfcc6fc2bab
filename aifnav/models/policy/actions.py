"""Action sequences: normalisation to [-1, 1], velocity limits, unicycle integration.

Actions are (v m/s, w rad/s). Models see them normalised per dimension with the training data's
min/max (Diffusion Policy's convention), stored in every checkpoint; candidates leave the policy
un-normalised and clipped to the TurtleBot limits of :mod:`aifnav.presets`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from aifnav import presets
from aifnav.data.dataset import resize

LOW = np.array([presets.MIN_LINEAR, -presets.MAX_ANGULAR], np.float32)  # (2,)
HIGH = np.array([presets.MAX_LINEAR, presets.MAX_ANGULAR], np.float32)  # (2,)


class ActionNormalizer(nn.Module):
    """a ↦ 2 (a − min) / (max − min) − 1 per dimension; min/max are buffers (saved with weights)."""

    def __init__(self, dim: int = 2) -> None:
        super().__init__()
        self.register_buffer("a_min", torch.tensor(LOW[:dim]))
        self.register_buffer("a_max", torch.tensor(HIGH[:dim]))

    def fit(self, actions: np.ndarray) -> None:
        """Set min/max from training actions (N, 2)."""
        actions = np.asarray(actions, np.float32).reshape(-1, self.a_min.numel())
        if len(actions) == 0:
            raise ValueError("actions to fit the normaliser must not be empty, got 0 rows")
        self.a_min.copy_(torch.from_numpy(actions.min(0)))
        self.a_max.copy_(torch.from_numpy(actions.max(0)))

    def _range(self) -> torch.Tensor:
        # A constant dimension (e.g. data without reversing) must not divide by zero.
        return (self.a_max - self.a_min).clamp_min(1e-6)

    def normalize(self, a: torch.Tensor) -> torch.Tensor:
        return 2 * (a - self.a_min) / self._range() - 1

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x + 1) / 2 * self._range() + self.a_min

    def stats(self) -> dict[str, list[float]]:
        return {"min": self.a_min.tolist(), "max": self.a_max.tolist()}


def clip_velocity(a: np.ndarray) -> np.ndarray:
    """(..., 2) → the same clipped to [MIN_LINEAR, MAX_LINEAR] × [−MAX_ANGULAR, MAX_ANGULAR]."""
    return np.clip(a, LOW, HIGH).astype(np.float32)


def integrate_unicycle(actions: np.ndarray, dt: float = presets.DT,
                       pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(..., T, 2) velocities → (..., T + 1, 2) x-y path from ``pose`` (x forward, y left)."""
    actions = np.asarray(actions, np.float64)
    v, w = actions[..., 0], actions[..., 1]
    yaw = pose[2] + np.concatenate([np.zeros_like(w[..., :1]), np.cumsum(w * dt, -1)], -1)
    dx = v * np.cos(yaw[..., :-1]) * dt
    dy = v * np.sin(yaw[..., :-1]) * dt
    zeros = np.zeros_like(dx[..., :1])
    x = pose[0] + np.concatenate([zeros, np.cumsum(dx, -1)], -1)
    y = pose[1] + np.concatenate([zeros, np.cumsum(dy, -1)], -1)
    return np.stack([x, y], -1)


def prepare_images(images, hw: tuple[int, int]) -> np.ndarray:
    """A pair of (H, W, 3) uint8 images → (2, h, w, 3) uint8 at the policy's input size."""
    out = []
    for i, img in enumerate(images):
        img = np.asarray(img)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"images[{i}] must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
        out.append(resize(img, hw))
    return np.stack(out)


def check_past(past_actions, past_steps: int) -> np.ndarray:
    past = np.asarray(past_actions, np.float32)
    if past.shape != (past_steps, 2) or not np.isfinite(past).all():
        raise ValueError(f"past_actions must be finite ({past_steps}, 2), got {past.shape}")
    return past


def propose_inputs(images, past_actions, num_candidates: int, hw: tuple[int, int],
                   past_steps: int, normalizer: ActionNormalizer
                   ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """What every policy's ``propose`` checks and prepares: images (2, h, w, 3) uint8 and the
    normalised past actions (past_steps, 2) on the normaliser's device, and the raw past actions
    (past_steps, 2) that the reply repeats."""
    if num_candidates < 1:
        raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
    past_np = check_past(past_actions, past_steps)
    device = normalizer.a_min.device
    imgs = torch.from_numpy(prepare_images(images, hw)).to(device)
    return imgs, normalizer.normalize(torch.from_numpy(past_np).to(device)), past_np


class ProposeCall(NamedTuple):
    """One robot's propose request as ``propose`` takes it (its arguments, by name)."""

    images: object  # (2, H, W, 3) uint8 [o_{t-1}, o_t]
    past_actions: object  # (2, 2) [a_{t-2}, a_{t-1}]
    num_candidates: int
    seed: int | None = None
    n: int = 0


def batch_inputs(calls: list[ProposeCall], hw: tuple[int, int], past_steps: int,
                 normalizer: ActionNormalizer
                 ) -> tuple[torch.Tensor, torch.Tensor, list[np.ndarray]]:
    """:func:`propose_inputs` of several calls, stacked: images (R, 2, h, w, 3), normalised past
    (R, past_steps, 2), and each call's raw past actions."""
    parts = [propose_inputs(c.images, c.past_actions, c.num_candidates, hw, past_steps,
                            normalizer) for c in calls]
    imgs, past, past_np = zip(*parts, strict=True)
    return torch.stack(imgs), torch.stack(past), list(past_np)


def split_rows(x, counts: list[int]) -> list:
    """(sum(counts), …) → one (count, …) piece per call."""
    bounds = np.cumsum([0, *counts])
    return [x[lo:hi] for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
