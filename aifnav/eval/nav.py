"""``aifnav eval nav``: navigation trials in the simulated room, the paper's Tables II–IV.

Settings (paper Sections IV-G, IV-J):
- ``main``: the 18 cases (3 start locations × {interior, wall} × 3 goals) × ``--trials``.
- ``main-b``: the held-out 18 of the same structure at other starts and goals
  (``patterns.CASES_B``), never tuned on; final tables report both sets.
- ``random``: random free start pose and a goal image taken at a random free pose, ``--trials``
  trials in all (the paper's 36).
- ``unseen``: two cases with stools in view, four conditions (unknown start / unknown goal / both /
  known with only the unseen obstacle) × ``--trials``.
- ``aliased`` (issue 21): 18 cases of the same structure in the aliased room, whose two halves
  are alike but for one cue (``patterns.CASES_ALIASED``): from the wall-facing (Exp) starts the
  view cannot tell which half the robot is in, and a wrong guess leads to the goal's bare twin.
- ``aliased-sign`` (issue 21): 18 cases in the signpost room (``patterns.CASES_SIGN``), its two
  cues off the natural paths: from the Exp starts only a deliberate look at a niche in a side
  wall tells the halves apart, and the two halves put the goal on opposite sides.
- ``aliased-square`` (issue 21): 18 cases in the square room (``patterns.CASES_SQUARE``), four
  places alike to camera and LiDAR: from the Exp starts in its middle only a look into a niche
  tells them apart; its own step limit, 500 (``SETTING_MAX_STEPS``).

Each trial drives the running services over Zenoh (or a stack this command launches with
``--launch``), sim in lockstep, 1000-step limit (or the setting's own; ``--max-steps``, written
in every row), success = goal area entered. Results append to
``trials.jsonl`` as they finish (with every decision: its step, the true pose, the chosen
candidate, per-candidate EFE terms and G); the arrays behind each decision (candidates, per-step
terms) go to ``decisions/case_<case>_<trial>.npz`` beside it. A rerun skips finished trials.

Every trial draws from its own seed, a function of ``--seed``, the case and the trial alone
(``trial_seed``: the sim's noise, the proposals, the EFE samples, the belief's posterior samples),
so a lockstep run repeats bit for bit, resumed or not. A trial that fails for reasons of the
infrastructure (a query timed out or refused, the services stopped making progress) is run again
with the same seed, at most twice; each row lists its retries and the tables count them.

Bounds (``--method random|oracle|render``, sim only; ``aifnav.eval.bounds``): the same candidates
and the same selector, scored by a uniform pick, by ground truth, or by the paper's terms on
frames rendered along the true paths (``render-extrinsic``: the extrinsic term alone, the
selector in mode only-extrinsic); ``belief`` / ``belief-extrinsic``: a pose belief with a perfect
camera model (``aifnav.eval.belief``), full EFE or its path-distance term alone, the bound on
what exploration is worth. ``<out>/table-<setting>.md`` holds every method run under
``--out`` for that setting, the bounds beside them.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import logging
import signal
import time
import zlib
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from aifnav import presets, protocol, transport

# eval nav drives the running services exactly as a user would, through the client
from aifnav.client import open_client
from aifnav.eval.trial import (
    TrialRecorder,
    TrialSpec,
    decision_arrays,
    render_goal,
    run_with_retries,
)
from aifnav.method import METHODS as OVERLAYS
from aifnav.method import MethodConfig, resolve
from aifnav.method_cli import add_method_args, method_from_args
from aifnav.sim import patterns as pt
from aifnav.sim.plot import draw_room
from aifnav.sim.room import CONTACT_MODELS, DEFAULT_CONTACT, Room
from aifnav.stack import Stack, StackSpec

log = logging.getLogger("aifnav.eval.nav")

METHODS = tuple(OVERLAYS)  # every method and bound a stack can run, in table order
# the bounds, as every table labels them (never methods: they read the sim's truth)
BOUNDS = {"random": "bound: random pick among the candidates",
          "render": "bound: paper's EFE on rendered frames (perfect imagination)",
          "render-extrinsic": "bound: the extrinsic term alone on rendered frames",
          "render-bump": "bound: paper's EFE + the true bump term on rendered frames",
          "render-extrinsic-bump": "bound: the extrinsic term + the true bump term on rendered "
                                   "frames",
          "oracle": "bound: ground-truth shortest-path scoring",
          "belief": "bound: information about the pose + expected path distance over a pose "
                    "belief (perfect camera model)",
          "belief-extrinsic": "bound: the expected path distance over the pose belief alone"}
SETTINGS = ("main", "main-b", "random", "unseen", "aliased", "aliased-sign", "aliased-square")
MAX_STEPS = 1000  # the step limit of a trial (the paper's), unless its setting has its own
# a setting's own step limit, where exploring pays only against a budget: in the square room a
# robot that does not look wanders in the middle, where nothing tells the four places apart,
# and would find its goal by chance given the paper's 1000 steps; a look and the trip to the
# goal fit in SETTING_MAX_STEPS (results/nav/aliased-square/README.md)
SETTING_MAX_STEPS = {"aliased-square": 500}


def max_steps_of(setting: str, max_steps: int | None = None) -> int:
    """The step limit of a trial of ``setting``: ``max_steps`` (--max-steps) when given, else
    the setting's own (SETTING_MAX_STEPS), else MAX_STEPS."""
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be ≥ 1, got {max_steps}")
    return max_steps if max_steps is not None else SETTING_MAX_STEPS.get(setting, MAX_STEPS)


# trials a case when --trials is not given: the paper's 36 trials of a setting, i.e. 2 a case of
# the 18 (main, its kin) and the 8 of unseen (16), and random's 36 cases of one trial each
SETTING_TRIALS = {"random": 36}
DEFAULT_TRIALS = 2


def trials_of(setting: str, trials: int | None = None) -> int:
    """Trials a case of ``setting``: ``trials`` (--trials) when given, else the setting's own
    (SETTING_TRIALS), else DEFAULT_TRIALS."""
    if trials is not None and trials < 1:
        raise ValueError(f"trials must be ≥ 1, got {trials}")
    return trials if trials is not None else SETTING_TRIALS.get(setting, DEFAULT_TRIALS)


def monitor_of(cfg: MethodConfig, monitor: bool | None = None) -> bool:
    """Whether the launched bridge runs its collision monitor: ``monitor`` (--monitor /
    --no-monitor) when given, else on for a method that reads the LiDAR (its range modality), as
    a TurtleBot 4 runs it, and off for a camera-only one (services/robot_bridge/service.py says
    why the twin's default is off)."""
    return bool(cfg.range.enabled) if monitor is None else bool(monitor)


def trial_seed(seed: int, case_id: str, trial: int) -> int:
    """The seed of trial ``trial`` of case ``case_id`` under ``--seed``: a function of the three
    alone (not of the order trials run in, nor of which ran before), so a resumed or retried
    trial draws exactly what it would have drawn."""
    return zlib.crc32(f"{seed}/{case_id}/{trial}".encode()) & 0x7FFFFFFF


def random_specs(n: int, rng_seed: int, prefix: str) -> list[TrialSpec]:
    """``n`` specs ``<prefix>-<k>``: a random free start and a random goal view each, drawn
    from ``rng_seed`` (the random setting; ``collect own``'s tasks, from seeds apart)."""
    rng = np.random.default_rng(rng_seed)
    room = Room()
    try:
        return [TrialSpec(f"{prefix}-{k}", tuple(pt.random_free_pose(rng, room)),
                          tuple(pt.random_goal_pose(rng, room)), False, trial=0)
                for k in range(n)]
    finally:
        room.close()


KIDNAP_STREAM = 31  # the put-down pose of a kidnapped trial: default_rng([seed, KIDNAP_STREAM])


def trial_specs(setting: str, trials: int, seed: int = 0, policy_kind: str = "diffusion",
                kidnap: int | None = None) -> list[TrialSpec]:
    """Every TrialSpec of a setting, in a fixed order (the resume key is case_id + trial), each
    with its seed (``trial_seed``). ``kidnap``: each trial's robot is lifted at that step and
    put down at a free pose drawn from the trial's seed (the robot does not know where)."""
    specs = _specs(setting, trials, seed, policy_kind)
    rooms: dict[str, Room] = {}
    try:
        for s in specs:
            s.seed = trial_seed(seed, s.case_id, s.trial)
            if kidnap is not None:
                room = rooms.setdefault(s.variant, Room(s.variant))
                s.kidnap_step = int(kidnap)
                s.kidnap_pose = tuple(pt.random_free_pose(
                    np.random.default_rng([s.seed, KIDNAP_STREAM]), room, clearance=0.1))
    finally:
        for room in rooms.values():
            room.close()
    return specs


def _specs(setting: str, trials: int, seed: int, policy_kind: str) -> list[TrialSpec]:
    specs = []
    if setting in pt.CASE_SETS:
        cases = pt.CASE_SETS[setting]
        if policy_kind == "cem":  # the paper ran CEM on the nine no-uncertainty cases
            cases = [c for c in cases if not c.exploration]
        variant = pt.CASE_VARIANTS[setting]
        for c in cases:
            s, g = pt.pattern(c.start), pt.pattern(c.goal)
            for k in range(trials):
                specs.append(TrialSpec(str(c.case_id), (s.x, s.y, s.yaw), (g.x, g.y, g.yaw),
                                       c.exploration, variant=variant, goal_variant=variant,
                                       goal_pattern=c.goal, trial=k))
    elif setting == "random":
        specs = random_specs(trials, 10_000 + seed, "random")
    elif setting == "unseen":
        for case_id, swap in pt.UNSEEN_CASES.items():
            c = next(c for c in pt.CASES if c.case_id == case_id)
            s, g = pt.PATTERNS[c.start], pt.PATTERNS[c.goal]
            swapped = f"main+swap:{swap['stool']}={swap['swap']}"
            conditions = {"start-unknown": (swapped, "main"), "goal-unknown": ("main", swapped),
                          "both-unknown": (swapped, swapped), "obstacle-only": ("unseen", "main")}
            for cond, (variant, goal_variant) in conditions.items():
                for k in range(trials):
                    specs.append(TrialSpec(f"{case_id}-{cond}", (s.x, s.y, s.yaw),
                                           (g.x, g.y, g.yaw), c.exploration, variant=variant,
                                           goal_variant=goal_variant, goal_pattern=c.goal,
                                           trial=k))
    else:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
    return specs


def in_goal_fn(spec):
    if spec.goal_pattern is not None:
        return lambda pose: pt.in_goal_area(pose, spec.goal_pattern)
    return lambda pose: pt.in_pose_area(pose, spec.goal)


def load_done(path: Path) -> dict[tuple[str, int], dict]:
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                done[(row["spec"]["case_id"], row["spec"]["trial"])] = row
    return done


def summarize(rows: list[dict]) -> dict:
    def rate(sel):
        return 100.0 * np.mean([r["success"] for r in sel]) if sel else float("nan")

    def mean(key):
        vals = [r[key] for r in rows if key in r]
        return float(np.mean(vals)) if vals else float("nan")

    exp = [r for r in rows if r["spec"]["exploration"]]
    noexp = [r for r in rows if not r["spec"]["exploration"]]
    return {"trials": len(rows), "success": rate(rows), "exp": rate(exp), "noexp": rate(noexp),
            "n_exp": len(exp), "n_noexp": len(noexp),
            "collisions": mean("collisions"),
            # steps against an obstacle or under the bump reflex (rows from before: not counted)
            "pressed": mean("pressed"),
            # commands the bridge's collision monitor stopped (rows without it: not counted)
            "monitor_stops": mean("monitor_stops"),
            "retried": sum(len(r.get("retries", [])) for r in rows),
            "steps": mean("steps")}


HEADER = ["| method | success % (all) | Exp | NoExp | collisions / trial | pressed steps / trial "
          "| monitor stops / trial | mean steps | resolved method |",
          "|---|---|---|---|---|---|---|---|---|"]

METHOD_FILE = "method.json"  # the resolved method, beside trials.jsonl
MONITOR = "-monitor"  # the folder suffix of trials run with the bridge's collision monitor on


def table_row(method: str, s: dict, label: str = "") -> str:
    """One row; ``label``: the resolved method it ran (name@digest of its method.json)."""
    def f(v):
        return "–" if v != v else f"{v:.1f}"

    return (f"| {BOUNDS.get(method, method)} | {f(s['success'])} | {f(s['exp'])} ({s['n_exp']}) "
            f"| {f(s['noexp'])} ({s['n_noexp']}) | {s['collisions']:.3f} | {f(s['pressed'])} "
            f"| {f(s.get('monitor_stops', float('nan')))} | {s['steps']:.0f} | {label or '–'} |")


def method_label(folder: Path) -> str:
    """name@digest of the method a results folder ran ('' for folders from before the
    method file)."""
    path = folder / METHOD_FILE
    return resolve(path).label() if path.exists() else ""


def table_markdown(cfg: MethodConfig, setting: str, s: dict, monitor: bool = False) -> str:
    name = cfg.name + (" + collision monitor" if monitor else "")
    return "\n".join([f"### {name} — {setting} setting ({s['trials']} trials, "
                      f"{s['retried']} retried)", "", *HEADER, table_row(name, s, cfg.label()), ""])


def tables_markdown(out: Path, setting: str, kidnap: str = "") -> str:
    """Every method run under ``out`` for ``setting`` in one table: methods first, then the
    bounds (random, render, oracle), each over the trials it has; ``kidnap`` ("-kidnapSTEP"):
    the runs of kidnapped trials."""
    ends = [f"-{setting}{kidnap}{sfx}" for sfx in ("", MONITOR)]

    def folders(methods):
        return [(m, out / f"{m}{end}") for m in methods for end in ends]

    named = folders(m for m in METHODS if m not in BOUNDS)
    bounds = folders(BOUNDS)
    # methods run from a file (--method FILE.json5) are rows too, after the named ones
    known = {folder for _, folder in named + bounds}
    files = sorted((f.name.removesuffix(end), f) for f in (out.iterdir() if out.is_dir() else ())
                   for end in ends if f.name.endswith(end) and f not in known
                   and f.name != end and (f / "method.json").is_file())
    rows = []
    for method, folder in named + files + bounds:
        done = load_done(folder / "trials.jsonl")
        if done:
            monitored = all(r.get("monitor", False) for r in done.values())
            name = method + (" + collision monitor" if monitored else "")
            rows.append(table_row(name, summarize(list(done.values())), method_label(folder)))
    what = f"{setting} setting{', kidnapped at step ' + kidnap[7:] if kidnap else ''}"
    return "\n".join([f"### {what}: the methods, then the bounds (sim only; trials "
                      f"in parentheses)", "", *HEADER, *rows, ""])


def plot_trial(result, out: Path) -> None:
    matplotlib.use("Agg")
    fig, ax = plt.subplots(figsize=(4.2, 5.4))
    draw_room(ax, variant=result.spec.variant)
    p = np.asarray(result.path).reshape(-1, 4)
    if len(p):
        ax.plot(p[:, 1], p[:, 2], "-", color="tab:blue", lw=1.5)
        ax.plot(p[0, 1], p[0, 2], "o", color="tab:green")
        ax.plot(p[-1, 1], p[-1, 2], "x", color="tab:red")
    gx, gy, gyaw = result.spec.goal
    ax.arrow(gx, gy, 0.3 * np.cos(gyaw), 0.3 * np.sin(gyaw), width=0.04, color="gold")
    ax.set_title(f"case {result.spec.case_id} #{result.spec.trial}: "
                 f"{'success' if result.success else 'fail'} ({result.steps} steps)", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _interrupt(*_) -> None:
    raise KeyboardInterrupt


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--setting", choices=SETTINGS, default="main")
    parser.add_argument("--trials", type=int, default=None,
                        help=f"trials per case (default: the setting's own, {SETTING_TRIALS}, "
                             f"else {DEFAULT_TRIALS}: the paper's 36 a setting)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help=f"a trial's step limit (default: the setting's own, "
                             f"{SETTING_MAX_STEPS}, else {MAX_STEPS}); written in every row")
    parser.add_argument("--out", default="results/nav")
    parser.add_argument("--launch", action="store_true",
                        help="start the method's whole stack as processes (else use running ones)")
    parser.add_argument("--limit", type=int, default=None, help="run at most this many trials")
    parser.add_argument("--cases", default=None, metavar="ID,ID,...",
                        help="run only these case ids of the setting (a quick check)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--contact", default=DEFAULT_CONTACT, choices=CONTACT_MODELS,
                        help="--launch: the sim's contact model (aifnav.sim.room; reflex: the "
                             "Create 3's bump reflex and backup limit); written in every row")
    parser.add_argument("--monitor", action=argparse.BooleanOptionalAction, default=None,
                        help="--launch: the bridge's collision monitor, as on a real robot "
                             "(default: on for a method with the range modality, off for a "
                             "camera-only one, services/robot_bridge/service.py says why); its "
                             "trials go to METHOD-SETTING-monitor")
    parser.add_argument("--ir", action=argparse.BooleanOptionalAction, default=True,
                        help="--launch: the sim's Create 3 IR obstacle readings (for the "
                             "monitor and the range term); --no-ir runs the twin as before them "
                             "(rows record it, a folder holds one kind)")
    parser.add_argument("--kidnap", type=int, default=None, metavar="STEP",
                        help="sim: lift the robot at STEP of every trial and put it down at a "
                             "free pose drawn from the trial's seed (a new episode: it must "
                             "find out where it is again); its trials go to "
                             "METHOD-SETTING-kidnapSTEP")
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    parser.add_argument("--record", default=None, metavar="DIR",
                        help="record every trial as DIR/case_<case>_<trial>.mcap (Foxglove)")
    add_method_args(parser, "stack")
    transport.add_zenoh_args(parser)


def launch_lease_ms(lease_ms: int) -> int:
    """The link lease of a launched lockstep stack: the robot's default becomes
    ``presets.LOCKSTEP_LEASE_MS``; a lease given with --lease-ms is kept."""
    return presets.LOCKSTEP_LEASE_MS if lease_ms == presets.ZENOH_LEASE_MS else lease_ms


@contextlib.contextmanager
def services(args: argparse.Namespace, cfg: MethodConfig, log_dir: Path, launch: bool = True):
    """(client, stack) of the services a run drives: a stack of ``cfg`` this process launches
    (``--launch``, when ``launch``), else the running ones ``args``' Zenoh flags reach. The
    running selector must report ``cfg``; everything is closed after."""
    stack = None
    # SIGTERM unwinds like Ctrl-C, so a launched stack is shut down with us, not orphaned.
    signal.signal(signal.SIGTERM, _interrupt)
    if args.launch and launch:
        # the launched stack is lockstep and needs no dead-man: unless --lease-ms says otherwise,
        # it and this client advertise presets.LOCKSTEP_LEASE_MS, as a starved service (two
        # evaluations on 2 cores) dropped out of the robot's 300 ms lease and aborted its plan
        args.lease_ms = launch_lease_ms(args.lease_ms)
        spec = StackSpec(method=cfg, robot=args.robot, seed=args.seed, models=Path(args.models),
                         lease_ms=args.lease_ms, contact=args.contact,
                         monitor=getattr(args, "monitor", None), ir=getattr(args, "ir", True))
        stack = Stack(spec, log_dir).start()
        args.connect, args.mode, args.no_multicast_scouting = [stack.endpoint], "client", True
    session, client = open_client(args)
    try:
        client.wait_for(["bridge", "policy", "worldmodel", "selector"], timeout=180.0)
        running = client.plan_report().method
        if running != cfg.label():
            raise SystemExit(f"the running selector runs method {running or '(unnamed)'}, not "
                             f"{cfg.label()}: start it with --method FILE (the method.json "
                             f"this run writes)")
        yield client, stack
    finally:
        client.close()
        session.close()
        if stack is not None:
            stack.close()


def method_of_folder(out: Path, cfg: MethodConfig) -> None:
    """Write the resolved method beside trials.jsonl; a folder holding another method's trials
    is refused (a rerun resumes only the same method)."""
    path = out / METHOD_FILE
    if path.exists():
        had = resolve(path)
        if had != cfg:
            raise SystemExit(f"{out} holds trials of method {had.label()}, not {cfg.label()}: "
                             f"use another --out or the same method")
        return
    cfg.write(path)


def run(args: argparse.Namespace) -> int:
    cfg = method_from_args(args)
    args.monitor = monitor_of(cfg, args.monitor)  # services() launches the bridge with it
    kidnap = "" if args.kidnap is None else f"-kidnap{args.kidnap}"
    out = Path(args.out) / f"{cfg.name}-{args.setting}{kidnap}{MONITOR if args.monitor else ''}"
    (out / "plots").mkdir(parents=True, exist_ok=True)
    method_of_folder(out, cfg)
    jsonl = out / "trials.jsonl"
    done = load_done(jsonl)
    had = {bool(r.get("monitor", False)) for r in done.values()}  # rows before it: off
    if had and had != {bool(args.monitor)}:
        raise SystemExit(f"{out} holds trials with the collision monitor "
                         f"{'on' if True in had else 'off'}: use --{'' if True in had else 'no-'}"
                         f"monitor or another --out")
    # rows from before the IR sensors ran without them
    had_ir = {bool(r.get("ir", False)) for r in done.values()}
    ir = getattr(args, "ir", True)
    if had_ir and had_ir != {bool(ir)}:
        on = True in had_ir
        raise SystemExit(f"{out} holds trials with the IR sensors {'on' if on else 'off'}: use "
                         f"--{'' if on else 'no-'}ir or another --out")
    max_steps = max_steps_of(args.setting, args.max_steps)
    # rows from before the limit was written ran under the paper's MAX_STEPS unless told
    # otherwise: only rows that name theirs are checked
    limits = {int(r["max_steps"]) for r in done.values() if "max_steps" in r}
    if limits and limits != {max_steps}:
        raise SystemExit(f"{out} holds trials with a step limit of {sorted(limits)}, not "
                         f"--max-steps {max_steps}: use that limit or another --out")
    specs = trial_specs(args.setting, trials_of(args.setting, args.trials), args.seed,
                        cfg.policy.kind, args.kidnap)
    todo = [s for s in specs if (s.case_id, s.trial) not in done]
    if args.cases is not None:
        wanted = {c.strip() for c in args.cases.split(",") if c.strip()}
        unknown = wanted - {s.case_id for s in specs}
        if unknown:
            raise SystemExit(f"--cases: no case {sorted(unknown)} in setting {args.setting!r}")
        todo = [s for s in todo if s.case_id in wanted]
    if args.limit is not None:
        todo = todo[: args.limit]
    log.info("%s/%s: %d trials, %d done, %d to run", cfg.label(), args.setting, len(specs),
             len(done), len(todo))
    if cfg.world_model.bound == "belief" and todo:
        # the belief bound's view lattice costs minutes to render: here, with a progress bar
        # and into the cache the bound service loads, not inside its first EFE query's timeout
        from aifnav.eval.belief import ViewLattice

        for variant in sorted({s.variant for s in todo}):
            ViewLattice.build(variant, cfg.world_model.belief_res,
                              cfg.world_model.belief_headings, progress=True)
    with services(args, cfg, out / "logs", launch=bool(todo)) as (client, stack):
        recorder = TrialRecorder(client, args.record) if args.record else None
        # episode ids only name an attempt on the wire (each new, so no service mistakes it
        # for one it has left); what a trial draws comes from its seed (trial_seed)
        ids = itertools.count(int(time.time()) % 1_000_000 * 100, 2)
        for spec in tqdm(todo, desc=f"{cfg.name}/{args.setting}", unit="trial"):
            if stack is not None:
                stack.check()
            goal_rgb = render_goal(spec.goal, spec.goal_variant)
            result = run_with_retries(client, spec, goal_rgb, lambda: next(ids),
                                      max_steps, in_goal_fn(spec), recorder=recorder)
            row = {**result.row(), "method": cfg.name, "method_label": cfg.label(),
                   "setting": args.setting, "contact": args.contact, "monitor": args.monitor,
                   "ir": ir,
                   "seed": args.seed, "max_steps": max_steps,
                   "reports": result.reports}
            with jsonl.open("a") as fh:
                fh.write(json.dumps(row) + "\n")
            np.save(out / "plots" / f"path_{spec.case_id}_{spec.trial}.npy",
                    np.asarray(result.path, np.float32))
            arrays = decision_arrays(result)
            if arrays:
                (out / "decisions").mkdir(exist_ok=True)
                np.savez_compressed(out / "decisions" / f"case_{spec.case_id}_{spec.trial}.npz",
                                    **arrays)
            plot_trial(result, out / "plots" / f"case_{spec.case_id}_{spec.trial}.png")
            log.info("case %s trial %d: %s in %d steps, %d collisions, %d pressed, %.0f s%s",
                     spec.case_id, spec.trial, "success" if result.success else "fail",
                     result.steps, result.collisions, result.pressed, result.wall_s,
                     f" ({len(result.retries)} retries)" if result.retries else "")
    rows = list(load_done(jsonl).values())
    summary = summarize(rows)
    md = table_markdown(cfg, args.setting, summary, args.monitor)
    (out / "table.md").write_text(md)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    every = tables_markdown(Path(args.out), args.setting, kidnap)
    (Path(args.out) / f"table-{args.setting}{kidnap}.md").write_text(every)
    print(md)
    print(every)
    return 0
