"""``aifnav eval policy``: the paper's Fig. 6 and a diversity table (Section V-A).

Three held-out frames are picked: (a) a clear path ahead, (b) an obstacle ahead, (c) approaching a
corner of the room. With ground-truth poses and the simulated room, the free floor is a grid
(``Room.free_grid``) and each frame gets its free distance straight ahead and its distance and
bearing to the nearest room corner; without them, the operator's future motion decides (long
straight drive = clear; a collision or an in-place turn soon after = obstacle; the largest turn =
corner). ``--frames clear=I,obstacle=J,corner=K`` overrides the choice.

For every scene and policy, 8 candidates are drawn and integrated with unicycle kinematics
(x += v cos θ dt, y += v sin θ dt, θ += w dt) into x-y paths from the robot's pose, drawn over the
room map with the operator's own future path. Diversity is the spread of the candidates' end
points: mean pairwise distance and √(trace cov), over the three scenes and over
``--diversity-frames`` random held-out frames.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from itertools import combinations
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import torch

from aifnav.data.dataset import Dataset
from aifnav.data.windows import split_episodes
from aifnav.models.checkpoint import load_policy, read_meta
from aifnav.models.policy.actions import integrate_unicycle

log = logging.getLogger(__name__)

SCENES = ("clear", "obstacle", "corner")
TITLES = {"clear": "(a) clear path", "obstacle": "(b) obstacle ahead", "corner": "(c) corner"}


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--checkpoint", required=True, help="diffusion policy checkpoint")
    parser.add_argument("--gsp", default=None, help="GSP checkpoint to compare with")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--frames", default="", help="clear=I,obstacle=J,corner=K (dataset idx)")
    parser.add_argument("--num-candidates", type=int, default=8)
    parser.add_argument("--diversity-frames", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)


# --------------------------------------------------------------------------- metrics


def diversity(paths: np.ndarray, gt: np.ndarray | None = None, geometry=None,
              steps: int = 32) -> dict[str, float]:
    """paths (C, T + 1, 2) → end-point spread and mean path length (m); with the operator's path
    ``gt`` (T + 1, 2) also best-of-C average / final displacement (minADE, minFDE); with the free
    grid, the fraction of candidates whose first ``steps`` (T_a) poses stay on free floor."""
    ends = paths[:, -1]
    pair = [float(np.linalg.norm(a - b)) for a, b in combinations(ends, 2)]
    out = {"pairwise_m": float(np.mean(pair)) if pair else 0.0,
           "std_m": float(np.sqrt(np.trace(np.cov(ends.T)))) if len(ends) > 1 else 0.0,
           "length_m": float(np.linalg.norm(np.diff(paths, axis=1), axis=-1).sum(1).mean())}
    if gt is not None:
        err = np.linalg.norm(paths - gt[None], axis=-1)  # (C, T + 1)
        out["min_ade_m"] = float(err.mean(1).min())
        out["min_fde_m"] = float(err[:, -1].min())
    if geometry is not None:
        out["free_frac"] = free_fraction(paths[:, : steps + 1], *geometry[:2])
    return out


def free_fraction(paths: np.ndarray, grid: np.ndarray, res: float) -> float:
    """Fraction of paths (C, T, 2) whose every pose is on free floor (footprint clear)."""
    i = np.floor(paths[..., 0] / res).astype(int)
    j = np.floor(paths[..., 1] / res).astype(int)
    inside = (i >= 0) & (i < grid.shape[1]) & (j >= 0) & (j < grid.shape[0])
    free = np.zeros(i.shape, bool)
    free[inside] = grid[j[inside], i[inside]]
    return float(free.all(1).mean())


def image_use(policy, ds, frames: np.ndarray, hw, num: int, n_frames: int = 60,
              seed: int = 0) -> dict[str, float]:
    """Does the camera matter? Best-of-``num`` ADE to the operator's path with the true image pair
    vs. the pair of another random held-out frame (same past actions). Equal values mean the
    candidates ignore the images. (A loss gap would understate this for ε-prediction, whose loss
    barely depends on the condition at high noise.)"""
    imgs_all = ds.frames(hw)
    rng = np.random.default_rng(seed)
    ts = rng.choice(frames, size=min(n_frames, len(frames)), replace=False)
    res: dict[str, list[float]] = {"min_ade_true_images_m": [], "min_ade_other_images_m": []}
    for i, (t, o) in enumerate(zip(ts, rng.permutation(ts), strict=True)):
        gt = integrate_unicycle(ds.actions[t:t + 64])
        for key, src in (("min_ade_true_images_m", t), ("min_ade_other_images_m", o)):
            cand = policy.propose(list(imgs_all[[src - 1, src]]), ds.actions[[t - 2, t - 1]], num,
                                  seed=seed + i)
            paths = integrate_unicycle(cand[:, 2:])
            res[key].append(float(np.linalg.norm(paths - gt[None], axis=-1).mean(1).min()))
    return {k: float(np.mean(v)) for k, v in res.items()}


# --------------------------------------------------------------------------- scene choice


def _room_geometry():
    """(free grid (ny, nx) bool, resolution, room extent) or None without the simulator."""
    try:
        from aifnav.sim.layout import ROOM_L, ROOM_W
        from aifnav.sim.room import Room
    except Exception as exc:  # noqa: BLE001 - eval works without the simulator
        log.info("no simulated room (%s): scenes from the operator's motion", exc)
        return None
    room = Room()
    try:
        return room.free_grid(0.05), 0.05, (ROOM_W, ROOM_L)
    finally:
        room.close()


def free_ahead(grid: np.ndarray, res: float, pose, max_dist: float = 3.0) -> float:
    """Distance the footprint can drive straight ahead from ``pose`` on the free grid."""
    x, y, yaw = pose
    for d in np.arange(res, max_dist, res / 2):
        i, j = int((x + d * math.cos(yaw)) / res), int((y + d * math.sin(yaw)) / res)
        if not (0 <= j < grid.shape[0] and 0 <= i < grid.shape[1]) or not grid[j, i]:
            return float(d - res / 2)
    return max_dist


def pick_scenes(ds, frames: np.ndarray, geometry, rng: np.random.Generator) -> dict[str, int]:
    """Scene name → dataset index among ``frames`` (see module doc)."""
    if geometry is not None and ds.pose_gt is not None:
        grid, res, (w, h) = geometry
        poses = ds.pose_gt[frames]
        ahead = np.array([free_ahead(grid, res, p) for p in poses])
        corners = np.array([[0, 0], [w, 0], [0, h], [w, h]])
        rel = corners[None] - poses[:, None, :2]  # (F, 4, 2)
        dist = np.linalg.norm(rel, axis=-1)
        near = dist.argmin(1)
        cd = dist[np.arange(len(frames)), near]
        bearing = np.arctan2(rel[np.arange(len(frames)), near, 1],
                             rel[np.arange(len(frames)), near, 0])
        facing = np.abs(np.angle(np.exp(1j * (bearing - poses[:, 2])))) < math.radians(30)
        # Approaching, not already touching: some free floor left before the corner.
        corner_score = np.where(facing & (ahead >= 0.3) & (ahead < 1.2), cd, np.inf)
        if not np.isfinite(corner_score).any():
            corner_score = np.where(facing, cd, cd + 10.0)
        obstacle_score = np.where((cd > 1.6) & (ahead > 0.15), np.abs(ahead - 0.45),
                                  10.0 + ahead)
        clear_score = -ahead + 0.01 * rng.random(len(frames))
        picks = {"clear": clear_score, "obstacle": obstacle_score, "corner": corner_score}
        return {k: int(frames[int(np.argmin(v))]) for k, v in picks.items()}
    # Without geometry: what the operator did next tells what was ahead.
    a = ds.actions
    fwd = np.array([a[t:t + 32, 0].sum() for t in frames])
    turn = np.array([np.abs(a[t:t + 32, 1].sum()) for t in frames])
    soon = np.array([ds.collision[t:t + 10].any() for t in frames])
    in_place = np.array([(np.abs(a[t:t + 8, 1]) > 0.3).all() and a[t:t + 8, 0].mean() < 0.05
                         for t in frames])
    return {"clear": int(frames[np.argmax(fwd - 2 * turn)]),
            "obstacle": int(frames[np.argmax(soon * 10 + in_place * 5 - fwd)]),
            "corner": int(frames[np.argmax(turn - fwd)])}


def parse_frames(text: str) -> dict[str, int]:
    out = {}
    for part in filter(None, text.split(",")):
        name, _, idx = part.partition("=")
        if name not in SCENES or not idx.strip().lstrip("-").isdigit():
            raise ValueError(f"--frames entries must be <scene>=<index> with scene in {SCENES}, "
                             f"got {part!r}")
        out[name] = int(idx)
    return out


# --------------------------------------------------------------------------- figure


def draw(out: Path, ds, scenes: dict[str, int], results: dict, geometry, hw) -> None:
    matplotlib.use("Agg")
    kinds = list(results)
    fig, axes = plt.subplots(1 + len(kinds), len(scenes), figsize=(4.2 * len(scenes),
                                                                    3.4 + 4.0 * len(kinds)),
                             squeeze=False, gridspec_kw={"height_ratios": [3] + [4] * len(kinds)})
    frames = ds.frames(hw)
    for c, (name, t) in enumerate(scenes.items()):
        axes[0, c].imshow(frames[t])
        axes[0, c].set_title(f"{TITLES[name]}  (frame {t})")
        axes[0, c].axis("off")
        for r, kind in enumerate(kinds, start=1):
            ax = axes[r, c]
            res = results[kind][name]
            paths, gt, start = res["paths"], res["gt_path"], res["start"]
            if geometry is not None and ds.pose_gt is not None:
                grid, g, (w, h) = geometry
                ax.imshow(~grid, origin="lower", extent=(0, w, 0, h), cmap="Greys", vmin=0,
                          vmax=1.6, alpha=0.9)
                span = 2.2
                ax.set_xlim(start[0] - span, start[0] + span)
                ax.set_ylim(start[1] - span, start[1] + span)
            for p in paths:
                ax.plot(p[:, 0], p[:, 1], "-", lw=1.4, alpha=0.85)
                ax.plot(p[-1, 0], p[-1, 1], "o", ms=3, color="k")
            ax.plot(gt[:, 0], gt[:, 1], "k--", lw=1.2, label="operator")
            ax.arrow(start[0], start[1], 0.25 * math.cos(start[2]), 0.25 * math.sin(start[2]),
                     width=0.03, color="r", zorder=5)
            ax.set_aspect("equal")
            d = res["diversity"]
            free = f", {100 * d['free_frac']:.0f}% stay free" if "free_frac" in d else ""
            ax.set_title(f"{kind}: end-point spread {d['pairwise_m']:.2f} m{free}", fontsize=9)
            if c == 0:
                ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fig6_candidates.png", dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- run


def evaluate(ds, policies: dict, frames: np.ndarray, scenes: dict[str, int], num: int,
             diversity_frames: int, seed: int, hw, geometry=None) -> tuple[dict, dict]:
    imgs_all = ds.frames(hw)
    has_gt = ds.pose_gt is not None

    def propose(policy, t: int, s: int) -> np.ndarray:
        imgs = imgs_all[[max(t - 1, 0), t]]
        past = ds.actions[[max(t - 2, 0), max(t - 1, 0)]]
        return policy.propose(list(imgs), past, num, seed=s)

    def start_pose(t: int):
        return tuple(float(v) for v in ds.pose_gt[t]) if has_gt else (0.0, 0.0, 0.0)

    results = {k: {} for k in policies}
    for kind, policy in policies.items():
        for name, t in scenes.items():
            cand = propose(policy, t, seed)
            pose = start_pose(t)
            paths = integrate_unicycle(cand[:, 2:], pose=pose)
            gt = integrate_unicycle(ds.actions[t:t + cand.shape[1] - 2], pose=pose)
            results[kind][name] = {"frame": t, "paths": paths, "gt_path": gt, "start": pose,
                                   "diversity": diversity(paths, gt, geometry),
                                   "candidates": cand}
    rng = np.random.default_rng(seed)
    sample = rng.choice(frames, size=min(diversity_frames, len(frames)), replace=False)
    overall = {}
    for kind, policy in policies.items():
        rows = []
        for i, t in enumerate(sample):
            cand, pose = propose(policy, int(t), seed + i), start_pose(int(t))
            gt = integrate_unicycle(ds.actions[t:t + cand.shape[1] - 2], pose=pose)
            rows.append(diversity(integrate_unicycle(cand[:, 2:], pose=pose), gt, geometry))
        overall[kind] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    gt_rows = [diversity(integrate_unicycle(ds.actions[None, t:t + 64], pose=start_pose(int(t))),
                         None, geometry) for t in sample]
    overall["operator"] = {k: float(np.mean([r[k] for r in gt_rows])) for k in gt_rows[0]}
    return results, overall


def table(results: dict, overall: dict, n_frames: int) -> str:
    cols = [("pairwise_m", "end-point mean pairwise dist. (m)"),
            ("std_m", "end-point spread √tr cov (m)"), ("length_m", "path length (m)"),
            ("min_ade_m", "minADE vs operator (m)"), ("min_fde_m", "minFDE vs operator (m)"),
            ("free_frac", "on free floor for T_a")]
    have = [c for c in cols if any(c[0] in overall[k] for k in results)]

    def cells(d: dict) -> str:
        return " | ".join(f"{d[c]:.3f}" if c in d else "–" for c, _ in have)

    lines = ["| policy | scene | " + " | ".join(t for _, t in have) + " |",
             "|---|---|" + "---|" * len(have)]
    for kind, per in results.items():
        for name, r in per.items():
            lines.append(f"| {kind} | {name} (frame {r['frame']}) | {cells(r['diversity'])} |")
        lines.append(f"| {kind} | mean over {n_frames} held-out frames | {cells(overall[kind])} |")
    op = {k: v for k, v in overall["operator"].items() if k not in ("pairwise_m", "std_m")}
    lines.append(f"| operator | mean over {n_frames} held-out frames | {cells(op)} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = Dataset.open(args.data)
    policies = {"diffusion": load_policy(args.checkpoint)}
    if args.gsp:
        policies["gsp"] = load_policy(args.gsp)
    train_meta = read_meta(args.checkpoint).get("train") or {}
    _, held = split_episodes(ds, int(train_meta.get("held_out", 1)))
    horizon = policies["diffusion"].cfg.future_steps
    frames = np.concatenate([np.arange(s + 2, e - horizon) for s, e in ds.episodes[held]])
    hw = policies["diffusion"].cfg.image_hw
    geometry = _room_geometry() if ds.pose_gt is not None else None
    rng = np.random.default_rng(args.seed)
    scenes = pick_scenes(ds, frames, geometry, rng)
    scenes.update(parse_frames(args.frames))
    log.info("scenes: %s", scenes)
    results, overall = evaluate(ds, policies, frames, scenes, args.num_candidates,
                                args.diversity_frames, args.seed, hw, geometry)
    uses = {k: image_use(p, ds, frames, hw, args.num_candidates, seed=args.seed)
            for k, p in policies.items()}
    draw(out, ds, scenes, results, geometry, hw)
    text = table(results, overall, min(args.diversity_frames, len(frames)))
    text += ("\n\nImage use: best-of-candidates ADE to the operator's 64-step path (m)\n\n"
             "| policy | true image pair | another frame's image pair |\n|---|---|---|\n")
    text += "\n".join(f"| {k} | {u['min_ade_true_images_m']:.3f} | "
                      f"{u['min_ade_other_images_m']:.3f} |" for k, u in uses.items())
    (out / "diversity.md").write_text(text + "\n")
    summary = {"scenes": scenes, "overall": overall, "image_use": uses,
               "per_scene": {k: {n: r["diversity"] for n, r in per.items()}
                             for k, per in results.items()},
               "checkpoints": {"diffusion": args.checkpoint, "gsp": args.gsp}}
    (out / "diversity.json").write_text(json.dumps(summary, indent=1))
    np.savez(out / "candidates.npz", **{f"{k}_{n}": r["candidates"]
                                        for k, per in results.items() for n, r in per.items()})
    print(text)
    log.info("wrote %s", out)
    return 0
