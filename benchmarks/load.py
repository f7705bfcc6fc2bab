"""Real-time navigation on a loaded machine (issue 23): does anything stop the robot spuriously?

    python benchmarks/load.py [--minutes 10] [--busy 12] [--max-steps 600] [--out results/load]
                              [--logs out/load] [--method outcome]

The default stack, every service its own process as ``aifnav demo`` starts it (the default
method, the default link lease, the sim bridge in real time: one model step every dt whatever the
planner does), drives the main setting's cases one after another for ``--minutes``, while
``--busy`` processes (``while True: pass``) load the machine beside it. Every service stays
alive throughout, so every plan dropped with the robot stopped is spurious. Counted:

- at the bridge (``BridgeState.safety_stops``): dead-man lapses (no heartbeat for the 0.3 s
  lease), producers' presence tokens lost (a link lease that lapsed), plans disowned by the
  heartbeat;
- in the services' logs: every warning that a service was "not alive", a query that got no
  reply or was cancelled, a lease or a session that dropped;
- lateness (not a safety stop, the fleet issue's measure): the share of steps the robot stood
  idle waiting for its next plan, and the decision times.

The load average is sampled every 5 s; the table gives its minimum and mean over the run.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import statistics
import threading
import time
from pathlib import Path

import numpy as np
from idle import busy_loop, drive

from aifnav import transport
from aifnav.client import Client
from aifnav.eval.plan_runs import idle_causes, runs_of
from aifnav.eval.trial import TrialSpec
from aifnav.method import DEFAULT_METHOD, METHODS, resolve
from aifnav.sim.patterns import CASES, PATTERNS
from aifnav.stack import Stack, StackSpec

# what a service's log says when something it needed went away while every service lived
SPURIOUS = {
    "not alive": re.compile(r"not alive"),
    "no reply / cancelled query": re.compile(r"no reply within|cancel", re.IGNORECASE),
    "presence lost": re.compile(r" gone: robot stopped"),
    "plan disowned": re.compile(r"dropped \(robot stopped\)"),
    # not a safety stop: the method ends a plan at its first bump and plans again (by design)
    "plan ended at a bump": re.compile(r"stop_on_bump"),
    "session / lease": re.compile(r"lease|session closed|transport closed", re.IGNORECASE),
}


class LoadSampler:
    """The 1-minute load average every ``period`` s, on a thread, until closed."""

    def __init__(self, period: float = 5.0) -> None:
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period,), daemon=True)
        self._thread.start()

    def _run(self, period: float) -> None:
        while not self._stop.wait(period):
            self.samples.append(os.getloadavg()[0])

    def close(self) -> list[float]:
        self._stop.set()
        self._thread.join()
        return self.samples


def log_counts(logs: Path, since: float, until: float) -> dict[str, dict[str, int]]:
    """service → pattern → warning/error lines of it in that service's log, logged between
    ``since`` and ``until`` (wall clock): not the start-up's waits nor the shut-down's ends."""
    out: dict[str, dict[str, int]] = {}
    for f in sorted(logs.glob("*.log")):
        counts = collections.Counter()
        for line in f.read_text(errors="replace").splitlines():
            if not re.search(r" (WARNING|ERROR) ", line) and "stop_on_bump" not in line:
                continue
            try:
                t = time.mktime(time.strptime(line[:19], "%Y-%m-%d %H:%M:%S"))
            except ValueError:
                continue  # a traceback's continuation line
            if not since <= t <= until:
                continue
            for name, pat in SPURIOUS.items():
                if pat.search(line):
                    counts[name] += 1
        out[f.stem] = dict(counts)
    return out


def run(minutes: float, busy: int, max_steps: int, logs: Path, method: str) -> dict:
    """Episodes over the main cases, in order, until ``minutes`` have passed."""
    stack_spec = StackSpec(method=resolve(method), lockstep=False)
    seen: dict[tuple[int, int], str] = {}  # (episode, step) → plan id ('' = no plan step)
    lock = threading.Lock()

    def on_obs(obs) -> None:
        with lock:
            seen[(obs.episode, obs.step)] = obs.plan_id

    procs = [busy_loop() for _ in range(busy)]
    sampler = LoadSampler()
    episodes: list[dict] = []
    decisions: list[float] = []
    try:
        with Stack(stack_spec, logs) as stack, transport.open_session(
                transport.local_config(connect=stack.endpoint, mode="client")) as session:
            client = Client(session)
            try:
                client.wait_for(["bridge", "policy", "worldmodel", "selector"], timeout=600)
                client.watch_obs(on_obs)
                since = time.time()
                t_end = time.monotonic() + 60.0 * minutes
                k = 0
                while time.monotonic() < t_end:
                    case = CASES[k % len(CASES)]
                    s, g = PATTERNS[case.start], PATTERNS[case.goal]
                    ep = 2 * k + 1  # drive() ends each episode by starting the next one
                    spec = TrialSpec(str(case.case_id), (s.x, s.y, s.yaw), (g.x, g.y, g.yaw),
                                     case.exploration, goal_pattern=case.goal, episode=ep)
                    t0 = time.monotonic()
                    success, reports = drive(client, spec, max_steps, deadline=t_end)
                    decisions += [r["total"] / 1e3 for r in reports.values() if "total" in r]
                    episodes.append({"case": case.case_id, "episode": ep, "success": success,
                                     "wall_s": time.monotonic() - t0})
                    print(f"case {case.case_id}: {'goal' if success else 'not reached'} "
                          f"({time.monotonic() - t0:.0f} s)", flush=True)
                    k += 1
                state = client.bridge_state(timeout=30.0)
                until = time.time()
            finally:
                client.close()
    finally:
        for p in procs:
            p.terminate()
            p.wait()
        loads = sampler.close()
    waiting = driving = cut = 0
    with lock:
        by_episode = collections.defaultdict(dict)
        for (ep, step), pid in seen.items():
            by_episode[ep][step] = pid
    for e in episodes:
        steps = by_episode.get(e["episode"], {})
        ids = [steps[k] for k in sorted(steps) if k > 0]
        first = next((i for i, pid in enumerate(ids) if pid), len(ids))
        w, stopped = idle_causes(runs_of(ids[first:]))
        e.update(steps=len(ids) - first, waiting=w, stopped=stopped)
        waiting += w
        cut += stopped
        driving += len(ids) - first
    return {"minutes": minutes, "busy": busy, "method": method,
            "load_min": min(loads, default=float("nan")),
            "load_mean": statistics.fmean(loads) if loads else float("nan"),
            "episodes": episodes, "safety_stops": state.safety_stops,
            "logs": log_counts(logs, since, until),
            "driving_steps": driving, "waiting_steps": waiting,
            "idle_pct": 100.0 * waiting / max(1, driving), "idle_after_cut_steps": cut,
            "decision_s": [float(np.percentile(decisions, q)) for q in (50, 90, 100)]
            if decisions else []}


def table(r: dict) -> str:
    stops = r["safety_stops"]
    spurious = sum(stops.values())
    lines = ["| measure | value |", "|---|---|",
             f"| minutes, busy processes | {r['minutes']:g}, {r['busy']} |",
             f"| load average (1 min): min / mean | {r['load_min']:.1f} / {r['load_mean']:.1f} |",
             f"| episodes (goal reached) | {len(r['episodes'])} "
             f"({sum(e['success'] for e in r['episodes'])}) |",
             f"| **safety stops at the bridge** (every service alive) | **{spurious}** "
             f"({', '.join(f'{k} {v}' for k, v in sorted(stops.items())) or 'none'}) |"]
    for svc, counts in r["logs"].items():
        if counts:
            lines.append(f"| {svc} log | " + ", ".join(f"{k}: {v}" for k, v in
                                                       sorted(counts.items())) + " |")
    d = " / ".join(f"{x:.1f}" for x in r["decision_s"]) or "–"
    lines += [f"| idle steps after a plan was cut short (a bump, or a stop) | "
              f"{r['idle_after_cut_steps']} |",
              f"| steps driving, idle waiting for a plan (late, not stopped) | "
              f"{r['driving_steps']}, {r['waiting_steps']} ({r['idle_pct']:.1f} %) |",
              f"| decision p50 / p90 / max (s) | {d} |"]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--busy", type=int, default=12,
                        help="busy processes beside the stack (load ≥ 12 on 2 cores)")
    parser.add_argument("--max-steps", type=int, default=600, help="steps an episode may take")
    parser.add_argument("--method", default=DEFAULT_METHOD, choices=list(METHODS))
    parser.add_argument("--out", default="results/load")
    parser.add_argument("--logs", default="out/load", help="the services' logs")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    r = run(args.minutes, args.busy, args.max_steps, Path(args.logs), args.method)
    md = table(r)
    print(md)
    (out / "load.json").write_text(json.dumps(r, indent=1))
    (out / "table.md").write_text(md + "\n")


if __name__ == "__main__":
    main()
