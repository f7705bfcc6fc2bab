"""``aifnav eval preference``: does a goal preference measure progress? (sim data only)

The extrinsic term scores a frame by its distance to the goal image under a feature encoder f.
It can only lead the robot to the goal if that distance falls as the robot *drives* closer, around
the furniture. This measures it on real (rendered, recorded) frames, no imagination involved:

- frames of a recorded dataset with ground-truth poses (``pose_gt``), every ``--every``-th;
- goals: the main setting's goal patterns and ``--random-goals`` random goal poses from ``--seed``;
- per goal, the Spearman rank correlation over the frames between f's distance to the goal
  image and the free-floor path distance of the frame's pose to the goal pose (heading folded in,
  ``sim.geodesic.GoalDistance``, what the oracle bound scores by); all frames, and the frames
  within ``--near`` metres of the goal, where the last metres of a trial are decided.

Beside every f, its bound: the straight-line pose distance (``feature.odom_distance`` on the true
poses), i.e. what the paper's f regresses, were it perfect. Writes ``preference.json``,
``preference.md`` and ``scatter.png`` (f's distance against the path distance, one goal a panel).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from aifnav.atomic import write_atomic
from aifnav.data.dataset import Dataset
from aifnav.models.checkpoint import load_feature
from aifnav.models.worldmodel.engine import image_tensor
from aifnav.models.worldmodel.feature import odom_distance, spearman
from aifnav.sim import patterns
from aifnav.sim.geodesic import GoalDistance
from aifnav.sim.render import render_pose
from aifnav.sim.room import Room

log = logging.getLogger(__name__)

BOUND = "bound: straight-line pose distance"


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--features", nargs="+", required=True, help="feature encoder dirs")
    parser.add_argument("--data", required=True, help="dataset with pose_gt (sim)")
    parser.add_argument("--every", type=int, default=5, help="use every k-th frame")
    parser.add_argument("--random-goals", type=int, default=12)
    parser.add_argument("--seed", type=int, default=5151, help="draws the random goals")
    parser.add_argument("--near", type=float, default=2.0, help="metres: the 'near' subset")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", required=True)


def goal_poses(seed: int, n_random: int) -> list[tuple[str, tuple]]:
    """(name, pose) of the main setting's goal patterns, then ``n_random`` random goals."""
    goals = [(f"pattern {p}", patterns.pattern(p).pose) for p in patterns.GOAL_PATTERNS]
    rng = np.random.default_rng(seed)
    with Room("main") as room:
        goals += [(f"random {k}", patterns.random_goal_pose(rng, room)) for k in range(n_random)]
    return goals


@torch.inference_mode()
def distances(feature, frames: np.ndarray, goal_rgb: np.ndarray, batch: int = 512) -> np.ndarray:
    """f's distance of every frame (N, h, w, 3) uint8 to the goal frame. (N,)"""
    hw = tuple(feature.cfg.image_hw)
    g = feature(image_tensor(goal_rgb, hw, "cpu"))
    out = []
    for k in range(0, len(frames), batch):
        x = torch.from_numpy(np.array(frames[k:k + batch])).permute(0, 3, 1, 2)
        out.append(feature.distance(feature(x.float().div_(255.0)), g).numpy())
    return np.concatenate(out)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = Dataset.open(args.data)
    if ds.pose_gt is None:
        raise ValueError(f"--data must have ground-truth poses (pose_gt.f4), got {args.data}")
    idx = np.arange(0, len(ds.pose_gt), max(1, args.every))
    poses = ds.pose_gt[idx]
    feats = {str(p): load_feature(p) for p in args.features}
    goals = goal_poses(args.seed, args.random_goals)
    with Room("main") as room:
        free = room.free_grid(0.1, 0.04)
    names = [BOUND, *feats]
    per_goal: dict[str, list[dict]] = {n: [] for n in names}
    scatter: dict[str, list] = {n: [] for n in feats}
    frames_by_hw: dict[tuple, np.ndarray] = {}
    for gname, gpose in tqdm(goals, desc="goals"):
        path = GoalDistance(free, 0.1, gpose)
        truth = np.array([path(tuple(p)) for p in poses])
        near = truth <= args.near
        goal_rgb = render_pose(gpose)
        values = {BOUND: odom_distance(poses, np.asarray(gpose)[None], 0.5)}
        for name, f in feats.items():
            hw = tuple(f.cfg.image_hw)
            if hw not in frames_by_hw:
                frames_by_hw[hw] = np.asarray(ds.frames(hw)[idx])
            values[name] = distances(f, frames_by_hw[hw], goal_rgb)
            if len(scatter[name]) < 3:
                scatter[name].append((gname, truth, values[name]))
        for name, v in values.items():
            per_goal[name].append({"goal": gname, "all": spearman(v, truth),
                                   "near": spearman(v[near], truth[near]) if near.sum() > 2
                                   else float("nan"), "near_frames": int(near.sum())})
    summary = {n: {k: float(np.nanmean([g[k] for g in rows])) for k in ("all", "near")}
               | {f"{k}_sd": float(np.nanstd([g[k] for g in rows])) for k in ("all", "near")}
               for n, rows in per_goal.items()}
    result = {"data": str(args.data), "frames": int(len(idx)), "goals": len(goals),
              "seed": args.seed, "near_m": args.near, "summary": summary, "per_goal": per_goal}
    write_atomic(out / "preference.json",
                 lambda tmp: Path(tmp).write_text(json.dumps(result, indent=1)))
    write_atomic(out / "preference.md", lambda tmp: Path(tmp).write_text(table(result)))
    plot_scatter(out / "scatter.png", scatter, args.near)
    print(table(result))
    return 0


def table(result: dict) -> str:
    lines = [f"Spearman of each preference's distance to the goal image against the free-floor "
             f"path distance to the goal pose: {result['frames']} frames of `{result['data']}`, "
             f"{result['goals']} goals (the 3 goal patterns + random goals, seed "
             f"{result['seed']}); mean ± sd over goals.", "",
             f"| preference | all frames | frames within {result['near_m']:g} m |",
             "|---|---|---|"]
    for name, s in result["summary"].items():
        lines.append(f"| {name} | {s['all']:.3f} ± {s['all_sd']:.3f} | "
                     f"{s['near']:.3f} ± {s['near_sd']:.3f} |")
    return "\n".join(lines) + "\n"


def plot_scatter(path: Path, scatter: dict, near: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [n for n in scatter if scatter[n]]
    cols = max(len(v) for v in scatter.values()) if rows else 1
    fig, axes = plt.subplots(len(rows), cols, figsize=(4 * cols, 3.2 * len(rows)), squeeze=False)
    for r, name in enumerate(rows):
        for c, (gname, truth, value) in enumerate(scatter[name]):
            ax = axes[r][c]
            ax.scatter(truth, value, s=2, alpha=0.3)
            ax.axvline(near, color="grey", lw=0.5)
            ax.set_title(f"{Path(name).name}: {gname}", fontsize=9)
            ax.set_xlabel("path distance to goal (m)")
            ax.set_ylabel("f distance")
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=90))
    plt.close(fig)
