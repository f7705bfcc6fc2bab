"""How much of a real-time navigation episode the robot stands idle between plans (issue 12).

    python benchmarks/idle.py [--case 4] [--max-steps 1000] [--load idle busy]
                              [--overlap old adaptive] [--out results/idle] [--logs out/idle]
                              [--lease-ms 300]

For each load and each overlap rule, one navigation episode with the default stack (every service
its own process, as ``aifnav demo`` starts it, at the ``cpu`` preset: M × N = 2 × 2, the committed
models) on the sim bridge in real time (``--realtime``: the sim clock is the wall clock, one model
step every dt whatever the planner does). Measured from the bridge: every observation carries the
id of the plan whose step ended with it, '' when no plan step was due (the robot idle). Idle % is
the share of steps with no plan step from the first plan step to the end of the episode; the wait
for the very first plan (the robot starts at rest) is reported apart. Idle steps are split by what
came before them: a plan that ran all its T_a steps (the next plan was late: what overlap is
for), a plan that ended at its own contact onset (``stop_on_bump``: the re-plan from where the
reflex left the robot, by design), or another plan cut short (the bridge dropped it: the
dead-man's 0.3 s heartbeat lease lapsed, or a producer's liveliness token went) and the decision
that follows.

``old``: ``--overlap 0``, the next decision starts when the running plan has ended, so the robot
waits for every decision. ``adaptive``: the default, the next decision starts while the running
plan still has as many steps left as recent decisions took (``services/selector/overlap.py``).
``busy`` keeps one more core busy with a ``while True: pass`` process this script starts and stops
(beside whatever else the machine runs). ``--lease-ms`` sets every service's Zenoh link lease
(default 300 ms): on a starved machine the 300 ms lease flaps the services' liveliness, which
stops the robot (by design) and hides what overlap does.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from aifnav import presets, transport
from aifnav.client import Client
from aifnav.eval.nav import in_goal_fn
from aifnav.eval.plan_runs import bump_ends, idle_by_cause, runs_of
from aifnav.eval.plan_runs import complete as _complete
from aifnav.eval.trial import TrialSpec, render_goal
from aifnav.method import DEFAULT_METHOD, METHODS, resolve
from aifnav.sim.patterns import CASES, PATTERNS
from aifnav.stack import Stack, StackSpec

# planning.overlap of the method: the old fixed 0 (plan after the plan ends) vs adaptive
OVERLAPS = {"old": {"planning": {"overlap": 0}}, "adaptive": {}}
LOADS = ("idle", "busy")


def drive(client: Client, spec: TrialSpec, max_steps: int, poll_s: float = 0.25,
          timeout: float = 10.0, deadline: float = float("inf")) -> tuple[bool, dict[int, dict]]:
    """``run_trial``'s episode, tolerant of slow replies on a machine this loaded: the episode
    runs until the goal area is entered, ``max_steps`` pass or the clock (monotonic) reaches
    ``deadline``; returns (success, timings by n)."""
    in_goal = in_goal_fn(spec)
    goal = render_goal(spec.goal)
    client.reset_episode(spec.episode)
    time.sleep(0.2)  # let every service see the new episode before the bridge's first frame
    client.bridge_reset(spec.start, spec.episode, spec.variant, timeout=timeout)
    # the goal last: the real-time bridge streams frames all along, and a first decision made on
    # the frames before the reset would hold the world model until its EFE deadline (30 s)
    client.set_goal(goal, name=f"case {spec.case_id}")
    reports: dict[int, dict] = {}
    since, success = 0, False
    while True:
        time.sleep(poll_s)
        try:
            rep = client.plan_report(timeout=timeout)
            if rep.status == "ok" and rep.episode == spec.episode:
                reports[rep.n] = rep.timings_ms
            state = client.bridge_state(since_step=since, timeout=timeout)
        except (TimeoutError, RuntimeError):
            continue  # the answer is late, not lost: the episode goes on at the bridge
        rows = state.path.tolist() if state.path is not None else []
        since = int(rows[-1][0]) + 1 if rows else since
        if any(r[0] <= max_steps and in_goal(tuple(r[1:])) for r in rows):
            success = True
            break
        if state.step >= max_steps or time.monotonic() >= deadline:
            break
    client.reset_episode(spec.episode + 1)  # stops the robot: the plan belongs to the old episode
    return success, reports


def episode(overlap: str, case_id: int, max_steps: int, models: str | None, logs: Path,
            lease_ms: int | None = None, name: str = DEFAULT_METHOD) -> dict:
    """One real-time episode; the idle steps as the bridge's observations tell them."""
    case = next(c for c in CASES if c.case_id == case_id)
    s, g = PATTERNS[case.start], PATTERNS[case.goal]
    spec = TrialSpec(str(case.case_id), (s.x, s.y, s.yaw), (g.x, g.y, g.yaw), case.exploration,
                     goal_pattern=case.goal, episode=1)
    stack_spec = StackSpec(method=resolve(name, overrides=OVERLAPS[overlap]), lockstep=False,
                           lease_ms=lease_ms).with_(models=models)
    seen: dict[int, tuple[str, bool]] = {}  # step → (plan id, '' = none ran; contact onset)
    lock = threading.Lock()

    def on_obs(obs) -> None:
        if obs.episode == spec.episode:
            with lock:
                seen[obs.step] = (obs.plan_id, bool(obs.collision))

    with Stack(stack_spec, logs) as stack, transport.open_session(
            transport.local_config(connect=stack.endpoint, mode="client")) as session:
        client = Client(session)
        try:
            client.wait_for(["bridge", "policy", "worldmodel", "selector"], timeout=300)
            client.watch_obs(on_obs)
            success, reports = drive(client, spec, max_steps)
        finally:
            client.close()
    with lock:
        steps = sorted(k for k in seen if k > 0)  # obs k: the step k-1 → k
        ids = [seen[k][0] for k in steps]
        bumps = [seen[k][1] for k in steps]
    first = next((i for i, pid in enumerate(ids) if pid), len(ids))
    driving = ids[first:]
    runs = runs_of(driving)
    # a plan that ended at its own contact onset (stop_on_bump) is re-planned from where the
    # reflex left the robot: counted apart, it is neither late nor a safety stop
    causes = idle_by_cause(runs, bump_ends(driving, bumps[first:]))
    waiting, stopped, after_bump = causes["waiting"], causes["stopped"], causes["after_bump"]
    timings = [reports[n] for n in sorted(reports)]
    totals = [t["total"] / 1e3 for t in timings]
    ahead = [t.get("ahead", 0.0) / 1e3 / presets.DT for t in timings]
    return {"overlap": overlap, "case": case_id, "success": success,
            "steps": len(driving), "idle_steps": waiting + stopped + after_bump,
            "idle_pct": 100.0 * (waiting + stopped + after_bump) / max(1, len(driving)),
            "waiting_steps": waiting, "waiting_pct": 100.0 * waiting / max(1, len(driving)),
            "stopped_steps": stopped, "after_bump_steps": after_bump,
            "cut_plans": sum(1 for pid, n in runs[:-1]
                                if pid and (pid.startswith("stop-") or n < presets.T_A)),
            "longest_wait_steps": max((n for i, (pid, n) in enumerate(runs)
                                       if not pid and i and _complete(runs[i - 1])), default=0),
            "plan_ids": runs,
            "first_plan_s": first * presets.DT, "decisions": len(totals),
            "obs_missing": int(steps[-1] - len(steps)) if steps else 0,
            "decision_s": [float(np.percentile(totals, q)) for q in (50, 90, 100)]
            if totals else [],
            "ahead_steps_median": float(np.median(ahead[1:])) if len(ahead) > 1 else 0.0}


def busy_loop() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def table(rows: list[dict]) -> str:
    head = ("| load | overlap | steps | idle % | waiting for a plan: steps (%) | longest wait "
            "(steps) | plans cut short: count, idle steps after | … of them after the plan's own "
            "bump | first plan after (s) | decisions "
            "| decision p50 / p90 / max (s) | started ahead (median steps) | load avg start / "
            "end |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        d = " / ".join(f"{x:.2f}" for x in r["decision_s"]) or "–"
        lines.append(f"| {r['load']} | {r['overlap']} | {r['steps']} | {r['idle_pct']:.1f} | "
                     f"{r['waiting_steps']} ({r['waiting_pct']:.1f}) | "
                     f"{r['longest_wait_steps']} | {r['cut_plans']}, "
                     f"{r['stopped_steps'] + r.get('after_bump_steps', 0)} | "
                     f"{r.get('after_bump_steps', '–')} | "
                     f"{r['first_plan_s']:.1f} | {r['decisions']} | {d} | "
                     f"{r['ahead_steps_median']:.0f} | {r['loadavg_1min_start']:.1f} / "
                     f"{r['loadavg_1min_end']:.1f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--case", type=int, default=4, help="one of the 18 cases")
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--load", nargs="+", choices=LOADS, default=list(LOADS))
    parser.add_argument("--overlap", nargs="+", choices=list(OVERLAPS), default=list(OVERLAPS))
    parser.add_argument("--models", default=None, help="checkpoints (default: models/)")
    parser.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS))
    parser.add_argument("--out", default="results/idle")
    parser.add_argument("--logs", default="out/idle", help="the services' logs")
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="every service's link lease (default: the stack's, 300 ms)")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for load in args.load:
        busy = busy_loop() if load == "busy" else None
        try:
            for overlap in args.overlap:
                t0 = time.monotonic()
                load_start = os.getloadavg()[0]
                row = {"load": load, "loadavg_1min_start": load_start,
                       **episode(overlap, args.case, args.max_steps, args.models,
                                 Path(args.logs) / f"{load}-{overlap}", args.lease_ms,
                                 args.method)}
                row["loadavg_1min_end"] = os.getloadavg()[0]  # the machine is shared
                rows.append(row)
                (out / "idle.json").write_text(json.dumps(rows, indent=1))  # as they finish
                print(f"{load}/{overlap}: idle {row['idle_pct']:.1f} % of {row['steps']} steps "
                      f"({time.monotonic() - t0:.0f} s)", flush=True)
        finally:
            if busy is not None:
                busy.terminate()
                busy.wait()
    md = table(rows)
    print(md)
    (out / "idle.json").write_text(json.dumps(rows, indent=1))
    (out / "table.md").write_text(md + "\n")


if __name__ == "__main__":
    main()
