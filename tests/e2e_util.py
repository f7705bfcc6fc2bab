"""Tiny trained checkpoints for multi-process tests: a short roaming dataset, then each trainer
at its ``tiny`` preset through the real CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from aifnav import cli
from aifnav.data.dataset import DatasetWriter


def tiny_dataset(out: Path, episodes: int = 2, steps: int = 160, seed: int = 0) -> Path:
    """Smooth random driving in the MuJoCo room (no teleop heuristics needed for a test)."""
    from aifnav.sim.room import Room

    rng = np.random.default_rng(seed)
    sizes = [(120, 160), (60, 80)]
    # rendered at the largest size stored, not the camera's 240 × 320: the software renderer's
    # cost goes with the pixels (a quarter of them here), and nothing larger is kept
    room = Room(seed=seed, camera_hw=sizes[0])
    with DatasetWriter(out, sizes, has_pose_gt=True) as w:
        for _ in range(episodes):
            room.reset((2.8, 1.2, rng.uniform(-math.pi, math.pi)))
            w.begin_episode()
            v, om = 0.1, 0.0
            for _ in range(steps):
                v = float(np.clip(v + rng.normal(0, 0.05), 0.0, 0.3))
                om = float(np.clip(om + rng.normal(0, 0.2), -1.0, 1.0))
                img, pose, odom = room.render(), room.pose, room.odom
                room.step(v, om, 0.2)
                w.add(img, (v, om), odom, pose_gt=pose)
    room.close()
    return out


def tiny_models(root: Path) -> Path:
    """The paper method's checkpoints (mtrssm, feature, diffusion), trained on a tiny dataset:
    two episodes of one 128-step policy window each (one to train on, one held out), two
    updates (one checkpoint) of the world model and of f."""
    data = tiny_dataset(root / "data", steps=128)
    models = root / "models"
    for argv in (
        ["train", "worldmodel", "--model", "mtrssm", "--updates", "2",
         "--out", str(models / "mtrssm")],
        ["train", "feature", "--updates", "2", "--out", str(models / "feature")],
        ["train", "policy", "--kind", "diffusion", "--out", str(models / "diffusion")],
    ):
        assert cli.main([*argv, "--data", str(data), "--preset", "tiny"]) == 0
    return models
