"""``aifnav collect``: record roaming tele-operation in the simulated room (paper Section IV-C).

The paper's training data: 15 sequences × 2,000 steps at 5 Hz of unguided roaming that covers
the room. Here each episode starts at a random free pose (random heading) and the
:class:`aifnav.sim.teleop.RoamingTeleop` drives; every step stores the frame, the command a_t
executed from frame t to t+1, the odometry at frame t, whether a contact began during step t,
and (sim only) the ground-truth pose for coverage and evaluation, and the RPLIDAR A1M8's scan at
frame t (:mod:`aifnav.sim.lidar`, ~1.5 ms a scan; its noise has its own stream, so the frames,
actions and odometry are those of a collection without it). The odometry frame restarts at
(0, 0, 0) with every episode, as on the robot.

Frames are stored at the sizes the models read (120×160 policy, 60×80 world model); the
240×320 camera frame only if asked, since 30,000 of them are 7 GB.

Recording from a real TurtleBot 4 goes through a rosbag2 and ``aifnav data import-bag``.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from aifnav.presets import CAMERA_HW, DT, POLICY_HW, WORLD_MODEL_HW

log = logging.getLogger(__name__)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"120x160,60x80"`` → [(120, 160), (60, 80)]."""
    sizes = []
    for part in text.split(","):
        try:
            h, w = (int(v) for v in part.lower().split("x"))
        except ValueError as e:
            raise ValueError(f"--sizes must be HxW[,HxW...], got {text!r}") from e
        if h <= 0 or w <= 0:
            raise ValueError(f"--sizes entries must be positive, got {part!r}")
        sizes.append((h, w))
    return sizes


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("sim",), default="sim",
                        help="where to drive (a real robot: record a rosbag2 and import it)")
    parser.add_argument("--episodes", type=int, default=15)
    parser.add_argument("--steps", type=int, default=2000, help="steps per episode (5 Hz)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, help="dataset directory to write")
    parser.add_argument("--sizes", default=f"{POLICY_HW[0]}x{POLICY_HW[1]},"
                                           f"{WORLD_MODEL_HW[0]}x{WORLD_MODEL_HW[1]}",
                        help="frame sizes to store, HxW,... (add 240x320 for full frames)")
    parser.add_argument("--variant", default="main", help="room variant (aifnav.sim.layout)")
    parser.add_argument("--odom-noise", type=float, default=0.02)
    parser.add_argument("--bump-prob", type=float, default=0.0,
                        help="fraction of careless segments driven into an obstacle (bump data)")
    parser.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=True,
                        help="record the simulated RPLIDAR A1M8's scan at every frame")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")


def collect(out: str | Path, episodes: int = 15, steps: int = 2000, seed: int = 0,
            sizes: list[tuple[int, int]] | None = None, variant: str = "main",
            odom_noise: float = 0.02, progress: bool = True, bump_prob: float = 0.0,
            lidar: bool = True) -> dict:
    """Record ``episodes`` × ``steps`` of roaming into the dataset ``out``; returns its summary."""
    import numpy as np
    from tqdm import tqdm

    from aifnav.data.dataset import DatasetWriter
    from aifnav.sim.coverage import Coverage
    from aifnav.sim.patterns import random_free_pose
    from aifnav.sim.room import Room
    from aifnav.sim.teleop import RoamingTeleop, TeleopConfig

    if episodes <= 0 or steps <= 0:
        raise ValueError(f"episodes and steps must be positive, got {episodes}, {steps}")
    sizes = sizes or [POLICY_HW, WORLD_MODEL_HW]
    # Render at the largest size asked (at least the camera's) and let the writer shrink.
    cam_hw = max([CAMERA_HW, *sizes], key=lambda hw: hw[0] * hw[1])
    room = Room(variant=variant, camera_hw=cam_hw, seed=seed, odom_noise=odom_noise)
    coverage = Coverage(room)
    teleop_cfg = TeleopConfig(bump_prob=bump_prob)
    t0 = time.perf_counter()
    render_s = step_s = 0.0
    collisions = 0
    starts = []
    meta = {"backend": "sim", "variant": variant, "seed": seed, "camera_hw": list(cam_hw),
            "odom_frame": "per episode, (0, 0, 0) at the episode start",
            "odom_noise": odom_noise, "teleop": "aifnav.sim.teleop.RoamingTeleop",
            "teleop_config": {k: v for k, v in vars(teleop_cfg).items()}}
    writer = DatasetWriter(out, sizes, meta=meta, has_pose_gt=True)
    try:
        bar = tqdm(total=episodes * steps, unit="step", disable=not progress, smoothing=0.05)
        for ep in range(episodes):
            rng = np.random.default_rng([seed, ep])
            start = random_free_pose(rng, room)
            starts.append([round(v, 4) for v in start])
            room.reset(start)
            teleop = RoamingTeleop(room, rng, coverage, teleop_cfg)
            writer.begin_episode()
            for _ in range(steps):
                t = time.perf_counter()
                rgb = room.render()
                render_s += time.perf_counter() - t
                pose, odom = room.pose, room.odom
                scan = room.scan() if lidar else None  # at frame t, as the bridge's frames
                v, w = teleop.act()
                t = time.perf_counter()
                onset = room.step(v, w, DT)
                step_s += time.perf_counter() - t
                writer.add(rgb, room.last_command, odom, bool(onset), pose_gt=pose,
                           blocked=room.last_blocked, scan=scan)
                bar.update(1)
            collisions += room.collisions
            writer.end_episode()
            bar.set_postfix(cells=f"{coverage.cell_fraction:.2f}",
                            pairs=f"{coverage.pair_fraction:.2f}", coll=collisions)
        bar.close()
        n = episodes * steps
        summary = {"coverage": coverage.summary(), "collisions": collisions,
                   "seconds": round(time.perf_counter() - t0, 1),
                   "ms_per_frame": round(1e3 * render_s / n, 3),
                   "ms_per_step": round(1e3 * step_s / n, 4), "starts": starts}
        writer.meta.update(summary)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    finally:
        room.close()
    return summary


def run(args: argparse.Namespace) -> int:
    summary = collect(args.out, args.episodes, args.steps, args.seed, parse_sizes(args.sizes),
                      args.variant, args.odom_noise, progress=not args.no_progress,
                      bump_prob=args.bump_prob, lidar=args.lidar)
    cov = summary["coverage"]
    print(f"wrote {args.out}: {args.episodes} episodes × {args.steps} steps "
          f"in {summary['seconds']} s")
    print(f"coverage: {cov['cells_visited']:.1%} of {cov['free_cells']} free "
          f"{cov['cell_m']} m cells, {cov['cell_heading_pairs_visited']:.1%} of "
          f"(cell, {cov['heading_bins']}-heading) pairs")
    print(f"collisions: {summary['collisions']}   render {summary['ms_per_frame']} ms/frame   "
          f"sim step {summary['ms_per_step']} ms")
    log.debug("summary %s", json.dumps(summary))
    return 0
