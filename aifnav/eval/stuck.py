"""``aifnav eval stuck``: why a trial that fails stays near its goal, decision by decision.

The honest twin's failed trials end in the step limit, most of them 1–3 m from the goal, not in a
crash. This asks of every logged decision made within ``--near`` m (straight line) of the goal,
trials that failed apart from trials that succeeded:

- **the goal's pull**: the candidate the extrinsic term alone prefers (least mean distance of f,
  the goal preference), and whether the pick differed from it because of the bump term (it had
  the higher predicted bump);
- **where that pull leads**: each candidate is driven from the logged pose in the MuJoCo room
  (``collisions.drive_candidates``: the Create 3 contact model, no rendering), so the sim says
  whether the preferred one truly bumps within the executed steps, and how much nearer to the
  goal each gets along the free floor (``sim.geodesic``: around the furniture) and in a straight
  line (the odometric distance f regresses), the heading folded in at 0.5 m/rad in both;
- **the bounds on the same candidates**: the most free-floor progress among the bump-free ones
  (what the ``oracle`` scores by) and a uniform pick.

A preference that measures the straight line (the paper's f regresses odometric distance) pulls
towards a goal behind furniture through the furniture: the bump term rightly refuses that
candidate, and what is left gains nothing along the free floor. The method's candidates are not
the limit where the best bump-free one still makes progress.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from aifnav.atomic import write_text
from aifnav.eval.bounds import Rooms
from aifnav.eval.collisions import drive_candidates, logged_trials
from aifnav.models.worldmodel.feature import odom_distance
from aifnav.presets import T_A
from aifnav.sim.geodesic import GoalDistance

HEADING_M_PER_RAD = 0.5  # GoalDistance's default, and f's

OUTCOMES = ("failed", "succeeded")


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", nargs="+", required=True,
                        help="method folders of aifnav eval nav (trials.jsonl + decisions/)")
    parser.add_argument("--near", type=float, default=2.0,
                        help="decisions within this straight-line distance of the goal, m")
    parser.add_argument("--steps", type=int, default=T_A, help="executed steps of each plan")
    parser.add_argument("--out", required=True, help="folder for stuck.json / stuck.md")


def _empty() -> dict:
    return {"decisions": 0, "differs": 0, "differs_by_bump": 0, "pull_bumps": 0,
            "pull_free_floor_m": 0.0, "pull_straight_m": 0.0, "chosen_free_floor_m": 0.0,
            "chosen_bumps": 0, "best_free_floor_m": 0.0, "random_free_floor_m": 0.0}


def straight(pose, goal) -> float:
    """The position's straight-line distance to the goal's, m."""
    return math.hypot(pose[0] - goal[0], pose[1] - goal[1])


def odometric(pose, goal) -> float:
    """The straight line with the heading folded in as the free-floor distance folds it (and as
    the paper's f regresses it, ``feature.odom_distance``)."""
    return float(odom_distance(np.asarray(pose, np.float64), np.asarray(goal, np.float64),
                               HEADING_M_PER_RAD))


def analyse_run(run: Path, rooms: Rooms, near: float, steps: int) -> dict:
    """One method folder → the sums of ``_empty`` per trial outcome (``OUTCOMES``)."""
    acc = {k: _empty() for k in OUTCOMES}
    fields: dict = {}
    for row, path in logged_trials(run):
        spec = row["spec"]
        variant, goal = spec.get("variant", "main"), tuple(float(v) for v in spec["goal"])
        room = rooms(variant)
        if (variant, goal) not in fields:
            fields[variant, goal] = GoalDistance(room.free_grid(0.1, 0.04), 0.1, goal)
        dist = fields[variant, goal]

        def line(q, goal=goal):
            return odometric(q, goal)
        a = acc[OUTCOMES[bool(row["success"])]]
        with np.load(path) as d:
            for k in range(len(d["chosen"])):
                pose = d["pose"][k]
                if not np.isfinite(pose).all() or straight(pose, goal) > near:
                    continue
                ext = d["precision"][k] * d["extrinsic"][k].mean(-1)
                bump = d["bump"][k].mean(-1) if "bump" in d.files else np.zeros_like(ext)
                chosen, pull = int(d["chosen"][k]), int(np.argmin(ext))
                hits, progress = drive_candidates(room, pose, d["candidates"][k], steps, dist)
                # the same drive of the pull, its gain measured in a straight line
                _, line_gain = drive_candidates(room, pose, d["candidates"][k][pull:pull + 1],
                                                steps, line)
                a["decisions"] += 1
                a["differs"] += chosen != pull
                a["differs_by_bump"] += chosen != pull and bump[pull] > bump[chosen]
                a["pull_bumps"] += hits[pull] > 0
                a["pull_free_floor_m"] += progress[pull]
                a["pull_straight_m"] += line_gain[0]
                a["chosen_free_floor_m"] += progress[chosen]
                a["chosen_bumps"] += hits[chosen] > 0
                free = progress[hits == 0]
                a["best_free_floor_m"] += free.max() if free.size else progress.max()
                a["random_free_floor_m"] += progress.mean()
    return {"run": str(run), **acc}


def table(entries: list[dict], near: float) -> str:
    lines = [f"Decisions within {near:g} m of the goal (`aifnav eval stuck`); progress: metres "
             "nearer the goal over the executed steps, a decision's mean", "",
             "| run | trials | decisions | pick ≠ the goal's pull | … because of the bump term "
             "| the pull bumps | the pull's progress: straight line / free floor "
             "| chosen: progress, bumps | bound: best bump-free | bound: random pick |",
             "|" + "---|" * 10]
    for e in entries:
        for outcome in OUTCOMES:
            a = e[outcome]
            n = max(a["decisions"], 1)
            lines.append(
                f"| {Path(e['run']).name} | {outcome} | {a['decisions']} "
                f"| {100 * a['differs'] / n:.0f} % | {100 * a['differs_by_bump'] / n:.0f} % "
                f"| {100 * a['pull_bumps'] / n:.0f} % "
                f"| {a['pull_straight_m'] / n:+.3f} / {a['pull_free_floor_m'] / n:+.3f} "
                f"| {a['chosen_free_floor_m'] / n:+.3f}, {100 * a['chosen_bumps'] / n:.0f} % "
                f"| {a['best_free_floor_m'] / n:+.3f} | {a['random_free_floor_m'] / n:+.3f} |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    if not args.near > 0:
        raise SystemExit(f"--near must be > 0 m, got {args.near}")
    rooms = Rooms()
    try:
        entries = [analyse_run(Path(r), rooms, args.near, args.steps) for r in args.runs]
    finally:
        rooms.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "stuck.json",  # the sums are numpy scalars
               json.dumps(entries, indent=2, default=lambda v: v.item()) + "\n")
    md = table(entries, args.near)
    write_text(out / "stuck.md", md)
    print(md)
    return 0
