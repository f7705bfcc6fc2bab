"""What candidates really do in the sim: drive them from a true pose, render what the camera sees
along the way, and the paper's EFE terms on those frames (``eval rank``, the bounds of
``eval nav``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from aifnav.data.dataset import resize
from aifnav.models.worldmodel.belief import kl_categorical
from aifnav.models.worldmodel.imagine import check_epistemic
from aifnav.models.worldmodel.stride import chunk_actions, stride_of
from aifnav.sim.robot import Pose


@dataclass
class Rollout:
    """One action sequence driven in the sim, one row per step."""

    poses: np.ndarray  # (T, 3) true pose after each step
    onsets: np.ndarray  # (T,) contact onsets in each step (0 or 1)
    blocked: np.ndarray  # (T,) the bumper was pressed during the step (0 or 1), as the data's
                         # blocked.u1 records it (the bump modality)
    frames: np.ndarray | None  # (T, h, w, 3) uint8 rendered after each step; None: not asked


def rollout(room, pose: Pose, actions: np.ndarray, hw: tuple[int, int] | None = None,
            in_contact: bool = False) -> Rollout:
    """Reset ``room`` to ``pose`` (``in_contact``: as ``Room.reset``) and drive ``actions``
    (T, 2); with ``hw``, render after every step and shrink as the dataset was
    (``dataset.resize``)."""
    room.reset(pose, in_contact=in_contact)
    poses, onsets, blocked, frames = [], [], [], []
    for v, w in np.asarray(actions, np.float64).reshape(-1, 2):
        onsets.append(room.step(float(v), float(w)))
        blocked.append(room.last_blocked)
        poses.append(room.pose)
        if hw is not None:
            frames.append(resize(room.render(), hw))
    return Rollout(np.asarray(poses, np.float64).reshape(-1, 3), np.asarray(onsets, np.int64),
                   np.asarray(blocked, np.int64),
                   np.stack(frames) if hw is not None and frames else None)


def drive(room, pose, actions, hw) -> tuple[np.ndarray, tuple, int]:
    """Frames (T, h, w, 3) after each step of ``actions`` (T, 2) from ``pose``, the end pose and
    the collision onsets on the way."""
    r = rollout(room, pose, actions, hw)
    return r.frames, room.pose, int(r.onsets.sum())


def to_tensor(frames: np.ndarray) -> torch.Tensor:
    """(…, H, W, 3) uint8 → (…, 3, H, W) float in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).float().div_(255.0)
    return x.movedim(-1, -3)


@torch.no_grad()
def rendered_terms(model, feature, belief, actions: np.ndarray, frames: np.ndarray,
                   goal_f: torch.Tensor, seed: int, epistemic: str = "lower-kl"
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The EFE terms on rendered frames, per step: epistemic KL[q(s^l | d^l, o) ‖ p(s^l | d^l)]
    (``epistemic`` "lower-kl", the paper's) or the slow level's KL[q^h ‖ p^h] ("higher-kl", as
    ``imagine`` computes it open loop) while the model filters ``frames`` (C, T, h, w, 3) with
    ``actions`` (C, T, 2) from ``belief``, and extrinsic MSE(f(o_τ), f(o_g)). → epistemic
    (C, T // k) per model step and extrinsic (C, T) per control step: a strided model (k > 1)
    filters every k-th rendered frame with the chunk means of the actions."""
    check_epistemic(model, epistemic)
    device = goal_f.device
    c, t = np.asarray(actions).shape[:2]
    images = to_tensor(frames).to(device)  # (C, T, 3, H, W)
    ext = feature.distance(feature(images.flatten(0, 1)), goal_f.view(1, -1)).view(c, t)
    gen = torch.Generator(device=device).manual_seed(int(seed))
    stride = stride_of(model)
    b = belief.repeat(c)
    acts = chunk_actions(torch.as_tensor(np.asarray(actions), dtype=torch.float32,
                                         device=device), stride)
    kls = []
    for k in range(t // stride):
        b, st = model.observe(b, acts[:, k], images[:, (k + 1) * stride - 1], gen)
        # q^h of step k conditions on the frame of step k − 1: the slow level's KL says what
        # the frames seen so far tell about the place beyond its own prior
        kls.append(st["kl_l"] if epistemic == "lower-kl"
                   else kl_categorical(st["post_h"], st["prior_h"]))
    return torch.stack(kls, 1), ext
