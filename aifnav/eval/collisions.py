"""``aifnav eval collisions``: where a navigation run's collisions come from, decision by decision.

A collision in a trial begins inside the executed part of some plan. Each decision's log
(``<run>/decisions/case_<case>_<trial>.npz``: the true pose, the 8 candidates, the chosen one and
every term) lets the sim answer, for every candidate, whether its executed steps would have
bumped: each is driven from the logged pose in a MuJoCo room of the trial's variant (no
rendering, the Create 3 contact model), as the ``oracle`` bound drives them. Per decision this
splits a bump of the chosen plan into

- **unavoidable:** every candidate would have bumped;
- **model miss:** a bump-free candidate existed, but the predicted bump term of the chosen one was
  no higher than the least of the bump-free ones (imagination did not see the difference);
- **traded:** the model did predict the chosen one riskier than a bump-free one, and the rest of G
  (the extrinsic and epistemic terms) outweighed it (the objective chose the bump). By how much
  (the chosen one's predicted bump term over the executed steps minus the least of the bump-free
  ones, nats) says whether the model saw the risk clearly or only just.

A method without a bump term (the paper's EFE) has no risk to compare: its avoidable bumps all
count as misses.

**What a stronger preference would pick** (``--preferences``): the bump term enters G as the mean
per-step expected surprise, p(bump)·(−log ε) for small ε, beside per-step terms of other scales
(the MTRSSM's KL is ~4 nats a step). For each ε the logged decision is re-scored: p is read back
from the logged term under the run's ε (``--logged-preference``), G gains the difference, and the
new argmin's true bump and progress (free-floor distance to the goal gained over the executed
steps, ``sim.geodesic``) are counted. One decision at a time from the logged states, not a new
closed-loop run: a lead for one, not a result.

Beside them, the bounds on the same candidates: the bumped fraction of a uniform pick and of the
least-bumping pick. The true onsets of the chosen plans are summed against the trials' counted
collisions, which checks the re-drive (a trial that ends in the goal area cuts its last plan
short, so the re-drive may count a few more).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from aifnav.atomic import write_text
from aifnav.eval.bounds import Rooms, place
from aifnav.eval.truth import rollout
from aifnav.models.worldmodel.bump import bump_probability, expected_surprise
from aifnav.presets import T_A
from aifnav.sim.geodesic import GoalDistance

log = logging.getLogger(__name__)

KINDS = ("free", "unavoidable", "model miss", "traded")


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", nargs="+", required=True,
                        help="method folders of aifnav eval nav (trials.jsonl + decisions/)")
    parser.add_argument("--steps", type=int, default=T_A, help="executed steps of each plan")
    parser.add_argument("--preferences", nargs="*", type=float, default=[],
                        help="p(bump | C) values to re-score every logged decision with")
    parser.add_argument("--logged-preference", type=float, default=0.01,
                        help="the p(bump | C) the runs were made with")
    parser.add_argument("--out", required=True, help="folder for collisions.json/.md")


def classify(bumped: np.ndarray, risk: np.ndarray | None, chosen: int) -> str:
    """One decision: ``bumped`` (C,) true onsets of each candidate's executed steps, ``risk`` (C,)
    its predicted bump term (None: the method had none) → one of ``KINDS``."""
    if bumped[chosen] == 0:
        return "free"
    free = np.flatnonzero(bumped == 0)
    if free.size == 0:
        return "unavoidable"
    if risk is None or risk[chosen] <= risk[free].min():
        return "model miss"
    return "traded"


def drive_candidates(room, pose, candidates: np.ndarray, steps: int,
                     dist: GoalDistance | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """True contact onsets (C,) of each candidate's first ``steps`` future actions from ``pose``
    (``candidates`` (C, 2 + T_F, 2): the policy's two past actions first). A pose inside the
    touching band is taken as still in the contact the robot made there: the trial counted that
    one already (the log does not say whether the robot touched, only where it stood). With
    ``dist``, each candidate's progress (C,) too: the distance to the goal it gains, m (else
    None)."""
    start = place(room, tuple(float(v) for v in pose))
    touching = room.query.min_dist(start) < room.query.margin
    paths = [rollout(room, start, c[2:2 + steps], in_contact=touching) for c in candidates]
    hits = np.asarray([r.onsets.sum() for r in paths])
    if dist is None:
        return hits, None
    return hits, np.asarray([dist(start) - dist(tuple(r.poses[-1])) for r in paths])


def rescore(G: np.ndarray, bump: np.ndarray, logged: float, eps: float) -> np.ndarray:
    """G (C,) with the bump term (C, T) of preference ``logged`` replaced by that of ``eps``."""
    p = np.clip(bump_probability(bump, logged), 0.0, 1.0)
    return G - bump.mean(-1) + expected_surprise(p, eps).mean(-1)


def logged_trials(run: Path):
    """Each trial row of method folder ``run`` with its decision log's path; a trial without
    one is left out, with a warning."""
    for line in (run / "trials.jsonl").read_text().splitlines():
        row = json.loads(line)
        spec = row["spec"]
        path = run / "decisions" / f"case_{spec['case_id']}_{spec['trial']}.npz"
        if not path.exists():
            log.warning("%s: no decision log %s, trial left out", run, path.name)
            continue
        yield row, path


def analyse_run(run: Path, rooms: Rooms, steps: int, preferences=(),
                logged: float = 0.01) -> dict:
    """Every decision of one method folder → counts per kind, bounds, the re-drive check and, per
    preference in ``preferences``, what the re-scored pick bumps and gains."""
    counts = dict.fromkeys(KINDS, 0)
    fields: dict = {}
    sweep = {eps: [0.0, 0.0] for eps in preferences}  # ε → [bumped, progress] summed
    gained = [0.0, 0.0, 0.0]  # progress of the logged pick, a uniform pick, the best free one
    margins = []  # traded decisions: predicted bump of the chosen minus the safest bump-free
    picked = random = least = counted = onsets = 0.0
    decisions = 0
    for row, path in logged_trials(run):
        spec = row["spec"]
        counted += row["collisions"]
        variant = spec.get("variant", "main")
        room = rooms(variant)
        dist = None
        if preferences:
            goal = tuple(float(v) for v in spec["goal"])
            if (variant, goal) not in fields:
                fields[variant, goal] = GoalDistance(room.free_grid(0.1, 0.04), 0.1, goal)
            dist = fields[variant, goal]
        with np.load(path) as d:
            bump = d["bump"][..., :steps].sum(-1) if "bump" in d.files else None
            for k in range(len(d["chosen"])):
                if not np.isfinite(d["pose"][k]).all():
                    continue
                hits, progress = drive_candidates(room, d["pose"][k], d["candidates"][k],
                                                  steps, dist)
                chosen = int(d["chosen"][k])
                if progress is not None and bump is not None:
                    for eps, acc in sweep.items():
                        pick = int(np.argmin(rescore(d["G"][k], d["bump"][k], logged, eps)))
                        acc[0] += hits[pick] > 0
                        acc[1] += progress[pick]
                    free = progress[hits == 0]
                    gained[0] += progress[chosen]
                    gained[1] += progress.mean()
                    gained[2] += free.max() if free.size else progress.max()
                kind = classify(hits, None if bump is None else bump[k], chosen)
                counts[kind] += 1
                if kind == "traded":
                    margins.append(float(bump[k][chosen] - bump[k][hits == 0].min()))
                decisions += 1
                onsets += hits[chosen]
                picked += hits[chosen] > 0
                random += (hits > 0).mean()
                least += hits.min() > 0
    n = max(decisions, 1)
    return {"run": str(run), "decisions": decisions,
            "kinds": {k: v / n for k, v in counts.items()},
            "bumped": {"chosen": picked / n, "random pick": random / n, "least": least / n},
            "traded_margin_nats": np.percentile(margins, [25, 50, 75]).tolist() if margins else [],
            "onsets_redriven": onsets, "collisions_counted": counted,
            "progress_m": {"chosen": gained[0] / n, "random pick": gained[1] / n,
                           "best bump-free": gained[2] / n} if sweep else {},
            "rescored": [{"preference": eps, "bumped": b / n, "progress_m": g / n}
                         for eps, (b, g) in sweep.items()]}


def table(entries: list[dict]) -> str:
    head = ("| run | decisions | chosen plan bumps | unavoidable | model miss | traded "
            "| traded by (nats, quartiles) | random pick bumps | least bumps "
            "| onsets re-driven / counted |")
    lines = [head, "|" + "---|" * 10]
    for e in entries:
        k, b = e["kinds"], e["bumped"]
        lines.append(
            f"| {Path(e['run']).name} | {e['decisions']} | {100 * b['chosen']:.1f} % "
            f"| {100 * k['unavoidable']:.1f} % | {100 * k['model miss']:.1f} % "
            f"| {100 * k['traded']:.1f} % "
            f"| {' / '.join(f'{m:.2f}' for m in e['traded_margin_nats']) or '–'} "
            f"| {100 * b['random pick']:.1f} % "
            f"| {100 * b['least']:.1f} % | {e['onsets_redriven']:.0f} / "
            f"{e['collisions_counted']:.0f} |")
    return "\n".join(lines) + "\n"


def sweep_table(entries: list[dict]) -> str:
    lines = ["| run | pick | chosen plan bumps | progress a decision (m) |", "|---|---|---|---|"]
    for e in entries:
        name, p = Path(e["run"]).name, e["progress_m"]
        lines.append(f"| {name} | logged (ε as run) | {100 * e['bumped']['chosen']:.1f} % "
                     f"| {p['chosen']:.3f} |")
        lines += [f"| {name} | re-scored, ε = {r['preference']:g} | {100 * r['bumped']:.1f} % "
                  f"| {r['progress_m']:.3f} |" for r in e["rescored"]]
        lines.append(f"| {name} | bound: random pick | {100 * e['bumped']['random pick']:.1f} % "
                     f"| {p['random pick']:.3f} |")
        lines.append(f"| {name} | bound: most progress among the bump-free "
                     f"| {100 * e['bumped']['least']:.1f} % | {p['best bump-free']:.3f} |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    for name, eps in [("--preferences", e) for e in args.preferences] + [
            ("--logged-preference", args.logged_preference)]:
        if not 0.0 < eps < 1.0:
            raise SystemExit(f"{name} must be in (0, 1), got {eps}")
    if args.preferences and args.logged_preference == 0.5:
        raise SystemExit("--logged-preference 0.5: a flat preference logs no predicted bump "
                         "to re-score")
    rooms = Rooms()
    try:
        entries = [analyse_run(Path(r), rooms, args.steps, args.preferences,
                               args.logged_preference) for r in args.runs]
    finally:
        rooms.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "collisions.json", json.dumps(entries, indent=2) + "\n")
    md = (f"Decisions whose executed {args.steps} steps bump, by cause (share of all decisions; "
          "`aifnav eval collisions`)\n\n" + table(entries))
    if any(e["rescored"] for e in entries):
        md += ("\nEach logged decision re-scored with another preference p(bump | C) = ε "
               "(one decision at a time, not a closed-loop run)\n\n" + sweep_table(entries))
    write_text(out / "collisions.md", md)
    print(md)
    return 0
