"""Epistemic value of the same 180° turn from aliased and from distinct starts (paper Sec. V-C).

For each start location the belief is built from a few stationary frames at the wall-facing
(aliased) and at the interior-facing (distinct) orientation; then one candidate — turning in place
by 180° over T_F steps — is imagined and its epistemic value KL[q(s^l|d^l, ô) ‖ p(s^l|d^l)] is
averaged over the rollout. The paper's claim: it is higher from the aliased views, where turning
around tells the robot where it is. ``--epistemic higher-kl`` values the turn by the slow level's
KL on latents instead (the method option ``efe.epistemic``, ``imagine.py``).

    python -m aifnav.eval.aliasing --models models --out results/aliasing [--epistemic higher-kl]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.imagine import EPISTEMIC
from aifnav.paths import MODELS
from aifnav.sim.patterns import PATTERNS
from aifnav.sim.room import Room


def turn_candidate(t_f: int = 64, dt: float = 0.2) -> np.ndarray:
    """(1, T_F, 2): w such that T_F steps turn by π, no translation."""
    return np.tile([[0.0, math.pi / (t_f * dt)]], (1, t_f, 1)).astype(np.float32)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", default=str(MODELS), help="checkpoints (default: %(default)s)")
    p.add_argument("--model", default="mtrssm")
    p.add_argument("--observe", type=int, default=8, help="stationary frames before imagining")
    p.add_argument("--M", type=int, default=5)
    p.add_argument("--N", type=int, default=5)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--epistemic", choices=EPISTEMIC, default="lower-kl",
                   help="the epistemic value (method option efe.epistemic)")
    p.add_argument("--out", default="results/aliasing")
    args = p.parse_args()
    torch.set_num_threads(1)
    models = Path(args.models)
    engine = Engine.load(models / args.model, models / "feature", "cpu",
                         epistemic=args.epistemic)
    room = Room()
    goal = engine.feature(np.zeros((240, 320, 3), np.uint8))  # unused by the epistemic term
    rows = []
    for loc, (interior, wall) in zip("ABC", [(1, 2), (3, 4), (5, 6)], strict=True):
        for pid in (wall, interior):
            pat = PATTERNS[pid]
            vals = []
            for seed in range(args.seeds):
                room.reset((pat.x, pat.y, pat.yaw))
                belief = engine.initial()
                torch.manual_seed(seed)
                for _ in range(args.observe):
                    belief = engine.observe(belief, (0.0, 0.0), room.render())
                epi, _ = engine.efe(belief, turn_candidate(), goal, args.M, args.N, seed)
                vals.append(float(epi.mean()))
            rows.append({"location": loc, "pattern": pid, "view": pat.role,
                         "epistemic": float(np.mean(vals)), "std": float(np.std(vals))})
    room.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"Epistemic value ({args.epistemic}) of a 180° turn in place ({args.model}, "
             f"M×N = {args.M}×{args.N}, {args.seeds} seeds, belief from {args.observe} "
             f"stationary frames)", "",
             "| location | wall-facing (aliased) | interior-facing (distinct) | ratio |",
             "|---|---|---|---|"]
    for loc in "ABC":
        w = next(r for r in rows if r["location"] == loc and r["view"] == "wall")
        i = next(r for r in rows if r["location"] == loc and r["view"] == "interior")
        ratio = w["epistemic"] / i["epistemic"]
        lines.append(f"| {loc} | {w['epistemic']:.3f} ± {w['std']:.3f} | "
                     f"{i['epistemic']:.3f} ± {i['std']:.3f} | {ratio:.2f} |")
    text = "\n".join(lines) + "\n"
    (out / "aliasing.md").write_text(text)
    (out / "aliasing.json").write_text(json.dumps(rows, indent=1))
    print(text)


if __name__ == "__main__":
    main()
