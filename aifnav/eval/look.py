"""What an epistemic value says a look is worth, in the square room (issue 21, item 3).

From each Exp start of ``aliased-square`` (the middle of the square, where nothing tells the
four places apart) the belief is built from a few stationary frames, and three candidates of
T_F steps are valued:

- ``look``: drive to the nearest signpost niche and face into it (its mat names the place:
  ‖Δ‖² > 2 to the three twin views, ``tests/test_aliased_square.py``);
- ``turn``: a full turn in place (no view of a mat: ‖Δ‖² < 0.05 at every heading);
- ``wander``: drive towards the nearest corner of the square, keeping more than 0.8 m from
  every niche (no mat in view either).

A value that pays for a look rates ``look`` above both others. Beside it, what the goal
preference sees: the feature distance from each goal image to the same view in the three other
places (``--feature`` and each of ``--compare-features``): a goal preference that cannot tell
them apart cannot reward the right niche over its twins. Each named epistemic value
(``imagine.EPISTEMIC``) is computed twice: imagined by the world model from the belief
(``Engine.efe``, what the robot computes) and while the model filters the frames rendered along
the candidate's true path (``truth.rendered_terms``, perfect imagination: the formula alone).

    python -m aifnav.eval.look --model mtrssm-square --out results/nav/aliased-square/look
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from aifnav.eval.truth import rendered_terms, rollout
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.imagine import EPISTEMIC
from aifnav.paths import MODELS
from aifnav.sim import patterns as pt
from aifnav.sim.layout import SQUARE_CENTRE, SQUARE_SIGN_X, turn_pose
from aifnav.sim.room import Room

DT = 0.2  # s a step (5 Hz)
V, W = 0.25, 0.8  # m/s and rad/s the candidates drive and turn at (within the policy's range)
LOOK_Y = 1.05  # m: where a look stands before the south signpost niche, facing in


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def drive_to(start, target, t_f: int) -> np.ndarray:
    """(T_F, 2): turn to face ``target``'s point, drive to it, turn to its heading, then stand
    (cut at T_F steps)."""
    x, y, yaw = start
    tx, ty, tyaw = target
    heading = math.atan2(ty - y, tx - x)
    rows: list[tuple[float, float]] = []
    for delta, v in ((_wrap(heading - yaw), 0.0), (None, V), (_wrap(tyaw - heading), 0.0)):
        if delta is None:
            rows += [(V, 0.0)] * round(math.hypot(tx - x, ty - y) / (V * DT))
        else:
            n = round(abs(delta) / (W * DT))
            rows += [(v, math.copysign(abs(delta) / (n * DT), delta) if n else 0.0)] * n
    rows = (rows + [(0.0, 0.0)] * t_f)[:t_f]
    return np.asarray(rows, np.float32)


def candidates(start, t_f: int) -> dict[str, np.ndarray]:
    cx, cy = SQUARE_CENTRE
    looks = [turn_pose((SQUARE_SIGN_X, LOOK_Y, -math.pi / 2), k) for k in range(4)]
    look = min(looks, key=lambda p: math.hypot(p[0] - start[0], p[1] - start[1]))
    # the corner of the square nearest the start, 1.1 m from the centre along the diagonal
    sx, sy = math.copysign(1, start[0] - cx) or 1.0, math.copysign(1, start[1] - cy) or 1.0
    corner = (cx + 0.78 * sx, cy + 0.78 * sy, math.atan2(sy, sx))
    spin = np.tile([[0.0, 2 * math.pi / (t_f * DT)]], (t_f, 1)).astype(np.float32)
    return {"look": drive_to(start, look, t_f), "turn": spin,
            "wander": drive_to(start, corner, t_f)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", default=str(MODELS), help="checkpoints (default: %(default)s)")
    p.add_argument("--model", default="mtrssm-square")
    p.add_argument("--feature", default="feature-square")
    p.add_argument("--observe", type=int, default=8, help="stationary frames before valuing")
    p.add_argument("--M", type=int, default=2)
    p.add_argument("--N", type=int, default=2)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--horizon", type=int, default=64, help="T_F")
    p.add_argument("--compare-features", nargs="*", default=["feature"],
                   help="other feature encoders whose goal distances to show")
    p.add_argument("--out", default="results/nav/aliased-square/look")
    args = p.parse_args()
    torch.set_num_threads(1)
    models = Path(args.models)
    engines = {e: Engine.load(models / args.model, models / args.feature, "cpu", epistemic=e)
               for e in EPISTEMIC}
    eng = engines["lower-kl"]
    starts = [pt.pattern(c.start) for c in pt.CASES_SQUARE[::3] if c.exploration]
    rows = []
    with Room("aliased-square") as room:
        goal = eng.feature(np.zeros((240, 320, 3), np.uint8))  # the epistemic term ignores it
        for pat in starts:
            cands = candidates(pat.pose, args.horizon)
            names, acts = list(cands), np.stack(list(cands.values()))
            frames = np.stack([rollout(room, pat.pose, a, eng.hw).frames for a in acts])
            for seed in range(args.seeds):
                room.reset(pat.pose)
                torch.manual_seed(seed)
                belief = eng.initial()
                for _ in range(args.observe):
                    belief = eng.observe(belief, (0.0, 0.0), room.render())
                for e, engine in engines.items():
                    imagined, _ = engine.efe(belief, acts, goal, args.M, args.N, seed)
                    with torch.inference_mode():
                        rendered, _ = rendered_terms(engine.model, engine.feature_net, belief,
                                                     acts, frames, goal, seed, e)
                    for i, name in enumerate(names):
                        rows.append({"start": pat.name, "candidate": name, "epistemic": e,
                                     "seed": seed,
                                     "imagined": float(np.mean(imagined[i])),
                                     "rendered": float(rendered[i].mean())})
        ends = {n: rollout(room, starts[0].pose, a).poses[-1].round(2).tolist()
                for n, a in candidates(starts[0].pose, args.horizon).items()}
        goals = {f: goal_twin_distances(room, Engine.load(models / args.model, models / f, "cpu"))
                 for f in [args.feature, *args.compare_features]}
    write(rows, args, ends, goals)


def goal_twin_distances(room, engine) -> dict[int, list[float]]:
    """For each goal pattern, f's distance from its view to the same view turned 90°, 180°
    and 270° about the square's centre (the other three places)."""
    out = {}
    for gid in pt.GOAL_PATTERNS_SQUARE:
        g = pt.pattern(gid)
        fg = engine.feature(room.render(g.pose))
        out[gid] = [float(engine.feature_net.distance(engine.feature(room.render(
            turn_pose(g.pose, k))), fg.view(1, -1)).squeeze()) for k in (1, 2, 3)]
    return out


def write(rows: list[dict], args, ends: dict, goals: dict) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "look.json").write_text(json.dumps({"rows": rows, "goal_twins": goals}, indent=1))
    lines = [f"Epistemic value of a look, a turn and a wander from the Exp starts of "
             f"aliased-square ({args.model}, M×N = {args.M}×{args.N}, {args.seeds} seeds, belief "
             f"from {args.observe} stationary frames, T_F = {args.horizon}); mean over the "
             f"rollout's steps, mean over seeds. Ratio: look / the larger of turn and wander "
             f"(> 1: the value pays for the look)", "",
             f"End poses from {rows[0]['start']}: {ends}", "",
             "| start | epistemic value | on | look | turn | wander | ratio |",
             "|---|---|---|---|---|---|---|"]
    for start in dict.fromkeys(r["start"] for r in rows):
        for e in EPISTEMIC:
            for on in ("imagined", "rendered"):
                v = {c: float(np.mean([r[on] for r in rows if r["start"] == start
                                       and r["epistemic"] == e and r["candidate"] == c]))
                     for c in ("look", "turn", "wander")}
                ratio = v["look"] / max(v["turn"], v["wander"], 1e-12)
                lines.append(f"| {start} | {e} | {on} | {v['look']:.4f} | {v['turn']:.4f} | "
                             f"{v['wander']:.4f} | {ratio:.2f} |")
    lines += ["", "The goal preference: f's distance from each goal image to the same view in "
              "the other three places (turned 90° / 180° / 270°; the goal's own is 0)", "",
              "| feature encoder | " + " | ".join(f"goal {g}" for g in pt.GOAL_PATTERNS_SQUARE)
              + " |", "|---|" + "---|" * len(pt.GOAL_PATTERNS_SQUARE)]
    for f, d in goals.items():
        lines.append(f"| {f} | " + " | ".join(" / ".join(f"{v:.3f}" for v in d[g])
                                               for g in pt.GOAL_PATTERNS_SQUARE) + " |")
    text = "\n".join(lines) + "\n"
    (out / "look.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
