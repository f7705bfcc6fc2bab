"""A tiny synthetic dataset for the world-model tests: a robot integrating random (v, w) in a
box, with a 60×80 'view' whose colour bands move with its heading and position (learnable, and
deterministic given the seed), plus a little pixel noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aifnav.data.dataset import DatasetWriter


def view(x: float, y: float, yaw: float, rng: np.random.Generator) -> np.ndarray:
    h, w = 60, 80
    cols = np.arange(w)[None, :] / w
    rows = np.arange(h)[:, None] / h
    img = np.empty((h, w, 3), np.float32)
    img[..., 0] = 0.5 + 0.5 * np.sin(2 * np.pi * cols + 2 * yaw)
    img[..., 1] = 0.5 + 0.5 * np.cos(3 * rows + x)
    img[..., 2] = 0.5 + 0.4 * np.sin(2 * np.pi * (cols + rows) + y + yaw)
    img += rng.normal(0, 0.03, img.shape)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def make_dataset(root: Path, episodes: int = 3, steps: int = 48, seed: int = 0,
                 circle: bool = False) -> Path:
    """``circle``: constant (v, w) = (0.2, 0.5), a closed loop every ~63 steps."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(root, sizes=[(60, 80)], has_pose_gt=True) as w:
        for _ in range(episodes):
            w.begin_episode()
            x, y, yaw = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)
            for _ in range(steps):
                a = (0.2, 0.5) if circle else (rng.uniform(0, 0.3), rng.uniform(-1, 1))
                w.add(view(x, y, yaw, rng), a, (x, y, yaw), False, (x, y, yaw))
                yaw += 0.2 * a[1]
                x += 0.2 * a[0] * np.cos(yaw)
                y += 0.2 * a[0] * np.sin(yaw)
            w.end_episode()
    return Path(root)


def tiny_engine():
    """An untrained tiny MTRSSM and f behind the world-model service's Engine (seed 0)."""
    import torch

    from aifnav import presets
    from aifnav.models.worldmodel.config import FeatureConfig, world_model_config
    from aifnav.models.worldmodel.engine import Engine
    from aifnav.models.worldmodel.feature import FeatureEncoder
    from aifnav.models.worldmodel.registry import build_world_model

    torch.manual_seed(0)
    wm = build_world_model(world_model_config("mtrssm", "tiny"))
    f = FeatureEncoder(presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, "tiny"))
    return Engine(wm, f, torch.device("cpu"))
