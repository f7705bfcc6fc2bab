"""``aifnav data show``: what a dataset holds, at a glance.

Prints a summary (steps, episodes, frame sizes, duration, action statistics, turning in place,
collisions, training windows, coverage) and writes into ``--out`` (default ``<dataset>/show``):

- ``contact_sheet.png`` — frames sampled evenly over the dataset, labelled with step and episode;
- ``coverage.png`` — a 2-D histogram of where the robot was: ground-truth pose on the room's
  extent (DESIGN §5: x ∈ [0, 4.7], y ∈ [0, 6.3]) when the dataset has it (sim), else odometry, one
  panel per episode (odometry restarts per episode and is in the robot's own frame);
- ``summary.json`` — the printed summary.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from aifnav.data.dataset import Dataset
from aifnav.data.windows import POLICY_WINDOWS, WORLD_MODEL_WINDOWS, WindowView

log = logging.getLogger(__name__)

ROOM_X = (0.0, 4.7)  # m, DESIGN §5
ROOM_Y = (0.0, 6.3)
COVERAGE_CELL = 0.25  # m, cell size of the "cells visited" figure
STILL_V = 0.02  # m/s: below this the robot is not translating
TURN_W = 0.1  # rad/s: above this it is turning


def _stats(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {"mean": 0.0, "std": 0.0, "min": 0.0, "max": 0.0}
    return {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
            "max": float(x.max())}


def room_coverage(pose: np.ndarray, cell: float = COVERAGE_CELL) -> float:
    """Fraction of the room's ``cell``-sized squares that some pose (N, 3) falls in."""
    nx = int(np.ceil((ROOM_X[1] - ROOM_X[0]) / cell))
    ny = int(np.ceil((ROOM_Y[1] - ROOM_Y[0]) / cell))
    hist, _, _ = np.histogram2d(pose[:, 0], pose[:, 1], bins=(nx, ny),
                                range=((ROOM_X[0], ROOM_X[0] + nx * cell),
                                       (ROOM_Y[0], ROOM_Y[0] + ny * cell)))
    return float((hist > 0).mean())


def summarize(ds: Dataset) -> dict:
    """The numbers ``data show`` prints, as a dict."""
    n = len(ds)
    dt = float(ds.meta.get("dt", 0.2))
    v, w = ds.actions[:, 0], ds.actions[:, 1]
    still = np.abs(v) < STILL_V
    lengths = (ds.episodes[:, 1] - ds.episodes[:, 0]).tolist()
    out = {
        "root": str(ds.root), "steps": n, "episodes": len(ds.episodes),
        "episode_steps": {"min": int(min(lengths, default=0)), "max": int(max(lengths, default=0)),
                          "mean": float(np.mean(lengths)) if lengths else 0.0},
        "sizes": [f"{h}x{w_}" for h, w_ in ds.sizes], "dt": dt, "duration_s": n * dt,
        "v": _stats(v), "w": _stats(w),
        "turning_in_place": float((still & (np.abs(w) >= TURN_W)).mean()) if n else 0.0,
        "stationary": float((still & (np.abs(w) < TURN_W)).mean()) if n else 0.0,
        "collisions": int(ds.collision.sum()),
        "collisions_per_1000_steps": float(ds.collision.sum() * 1000.0 / n) if n else 0.0,
        "policy_windows": len(WindowView(ds, POLICY_WINDOWS)),
        "world_model_windows": len(WindowView(ds, WORLD_MODEL_WINDOWS)),
        "pose_source": "pose_gt" if ds.pose_gt is not None else "odom",
        "source": ds.meta.get("source", ""),
    }
    if ds.pose_gt is not None and n:
        out["room_cells_visited"] = room_coverage(ds.pose_gt)
    if "coverage" in ds.meta:
        out["coverage_meta"] = ds.meta["coverage"]
    return out


def format_summary(s: dict) -> str:
    ep = s["episode_steps"]
    lines = [
        f"dataset            {s['root']}",
        f"steps              {s['steps']}  ({s['duration_s']:.1f} s at dt={s['dt']} s)",
        f"episodes           {s['episodes']}  (steps min {ep['min']} / mean {ep['mean']:.0f} / "
        f"max {ep['max']})",
        f"frame sizes        {', '.join(s['sizes'])}",
    ]
    for key, unit in (("v", "m/s"), ("w", "rad/s")):
        st = s[key]
        lines.append(f"{key} [{unit}]".ljust(19) + f"mean {st['mean']:+.3f}  std {st['std']:.3f}  "
                     f"min {st['min']:+.3f}  max {st['max']:+.3f}")
    lines += [
        f"turning in place   {100 * s['turning_in_place']:.1f} % of steps "
        f"(|v| < {STILL_V}, |w| >= {TURN_W}); stationary {100 * s['stationary']:.1f} %",
        f"collisions         {s['collisions']}  ({s['collisions_per_1000_steps']:.2f} per 1000 "
        "steps)",
        f"training windows   policy {s['policy_windows']} (128/32), world model "
        f"{s['world_model_windows']} (600/100)",
    ]
    if "room_cells_visited" in s:
        lines.append(f"room covered       {100 * s['room_cells_visited']:.1f} % of "
                     f"{COVERAGE_CELL} m cells (pose_gt)")
    if "coverage_meta" in s:
        lines.append(f"coverage (meta)    {s['coverage_meta']}")
    return "\n".join(lines)


def sheet_steps(n: int, count: int = 24) -> list[int]:
    """``count`` steps spread evenly over [0, n), first and last included."""
    return sorted(set(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist()))


def sheet_canvas(frames: np.ndarray, steps: list[int], cols: int = 6,
                 pad: int = 2) -> np.ndarray:
    """Frames (N, H, W, 3) → one image with ``steps``' frames on a white grid, row-major."""
    h, w = frames.shape[1:3]
    rows, cols = int(np.ceil(len(steps) / cols)), min(cols, len(steps))
    canvas = np.full((rows * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, np.uint8)
    for j, step in enumerate(steps):
        r, c = divmod(j, cols)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        canvas[y: y + h, x: x + w] = frames[step]
    return canvas


def contact_sheet(ds: Dataset, path: Path, count: int = 24, cols: int = 6) -> list[int]:
    """Write a grid of ``count`` evenly spaced frames (largest size); returns their steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(ds)
    steps = sheet_steps(n, count)
    hw = max(ds.sizes, key=lambda s: s[0] * s[1])
    pad, (h, w) = 2, hw
    canvas = sheet_canvas(ds.frames(hw), steps, cols, pad)
    cols = min(cols, len(steps))
    episode_of = np.searchsorted(ds.episodes[:, 1], steps, side="right")
    scale = max(1.0, 160.0 / w)  # small frames are drawn larger so the labels fit
    fig = plt.figure(figsize=(canvas.shape[1] * scale / 100, canvas.shape[0] * scale / 100 + 0.4),
                     dpi=100)
    ax = fig.add_axes((0, 0, 1, canvas.shape[0] / (canvas.shape[0] + 40 / scale)))
    ax.imshow(canvas, interpolation="nearest")
    for j, step in enumerate(steps):
        r, c = divmod(j, cols)
        ax.text(pad + c * (w + pad) + 2, pad + r * (h + pad) + 2, f"t={step} e{episode_of[j]}",
                color="white", fontsize=7, va="top",
                bbox={"facecolor": "black", "alpha": 0.6, "pad": 1, "linewidth": 0})
    ax.set_axis_off()
    fig.suptitle(f"{ds.root.name}: {len(steps)} of {n} frames ({h}x{w})", fontsize=9)
    fig.savefig(path)
    plt.close(fig)
    return steps


def coverage_map(ds: Dataset, path: Path, bin_m: float = 0.1, max_panels: int = 12) -> str:
    """Write the coverage heat map; returns which pose it used ('pose_gt' or 'odom')."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if ds.pose_gt is not None:
        fig, ax = plt.subplots(figsize=(4.7, 6.3 * 0.9 + 0.6))
        bins = (int(round((ROOM_X[1] - ROOM_X[0]) / bin_m)), int(round((ROOM_Y[1] - ROOM_Y[0])
                                                                       / bin_m)))
        hist, _, _ = np.histogram2d(ds.pose_gt[:, 0], ds.pose_gt[:, 1], bins=bins,
                                    range=(ROOM_X, ROOM_Y))
        im = ax.imshow(np.ma.masked_equal(hist.T, 0), origin="lower", cmap="viridis",
                       extent=(*ROOM_X, *ROOM_Y), aspect="equal")
        fig.colorbar(im, ax=ax, label=f"steps per {bin_m} m cell")
        ax.set(xlabel="x [m]", ylabel="y [m]", xlim=ROOM_X, ylim=ROOM_Y,
               title=f"ground-truth coverage, {len(ds)} steps")
        source = "pose_gt"
    else:
        eps = ds.episodes[:max_panels]
        cols = min(4, len(eps))
        rows = int(np.ceil(len(eps) / cols))
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
        for ax in axes.ravel()[len(eps):]:
            ax.set_axis_off()
        for e, ((s, t), ax) in enumerate(zip(eps, axes.ravel(), strict=False)):
            xy = ds.odom[s:t, :2]
            lo, hi = xy.min(axis=0) - 0.25, xy.max(axis=0) + 0.25
            span = max(hi - lo)  # square panels, equal aspect
            lo = (lo + hi) / 2 - span / 2
            nb = max(1, int(np.ceil(span / bin_m)))
            hist, xe, ye = np.histogram2d(xy[:, 0], xy[:, 1], bins=nb,
                                          range=((lo[0], lo[0] + span), (lo[1], lo[1] + span)))
            ax.imshow(np.ma.masked_equal(hist.T, 0), origin="lower", cmap="viridis",
                      extent=(xe[0], xe[-1], ye[0], ye[-1]), aspect="equal")
            ax.plot(xy[:1, 0], xy[:1, 1], "r^", ms=5)
            ax.set_title(f"episode {e}: {t - s} steps (odom)", fontsize=8)
            ax.tick_params(labelsize=6)
        if len(ds.episodes) > max_panels:
            fig.suptitle(f"first {max_panels} of {len(ds.episodes)} episodes", fontsize=9)
        source = "odom"
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return source


def show(root: str | Path, out: str | Path | None = None) -> dict:
    """Summarise the dataset ``root`` and write the contact sheet and coverage map into ``out``."""
    ds = Dataset.open(root)
    if len(ds) == 0:
        raise ValueError(f"dataset {root} has no steps")
    out = Path(out) if out is not None else ds.root / "show"
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(ds)
    summary["contact_sheet_steps"] = contact_sheet(ds, out / "contact_sheet.png")
    coverage_map(ds, out / "coverage.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", help="dataset directory (meta.json, frames_*.u8, ...)")
    parser.add_argument("--out", default=None, help="where the PNGs go (default <dataset>/show)")


def run(args: argparse.Namespace) -> int:
    try:
        summary = show(args.dataset, args.out)
    except (FileNotFoundError, ValueError) as exc:
        log.error("%s", exc)
        return 1
    print(format_summary(summary))
    out = Path(args.out) if args.out else Path(args.dataset) / "show"
    print(f"wrote {out / 'contact_sheet.png'}, {out / 'coverage.png'}, {out / 'summary.json'}")
    return 0
