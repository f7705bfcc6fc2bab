"""How many robots one host serves: N simulated robots against one world model and one policy.

    python benchmarks/fleet.py [--robots 1 2 4 8 16] [--method NAME|FILE] [--seconds 60]
                               [--preset cpu|paper|tiny] [--device cpu|cuda] [--no-render]
                               [--out results/fleet] [--logs out/fleet] [--threads 1]
                               [--max-batch 8]

The fleet as it would run (issue 24: ``--robots 8`` and no other flag is the target run): for
each N, a router, one world-model service and one policy service, each its own process (as
``aifnav.stack`` starts them, serving robots r0 … r{N-1}), and in this process N sim bridges in
real time (one model step every dt whatever the planner does) and N selectors, all over Zenoh
(shared memory off, so loopback resembles a link; every session's lease the preset's unless
``--lease-ms``). The method is ``--method`` (default ``aifnav.method.DEFAULT_METHOD``) at the
preset's sizes; its label goes into the table and ``fleet.json``, the resolved method into
``method.json``. Every sim renders every step: every method's world model filters the frames,
and the outcome model reads the two latest, so a frame that repeats the start view is not what a
robot sends (``--no-render``: the view at the start pose, every step, for the services' cost
alone; the renderers then take no core here). Robots start at the nine patterns' poses in turn,
each with its own goal image.

Measured once every robot has had its first plan, for ``--seconds`` of wall clock:
- decisions per second (all robots), p50 / p99 decision latency (propose + EFE + select, as the
  selector times it);
- the fraction of plans that arrived before the robot ran out of plan: from the bridges'
  observations, a plan is in time when it follows the running plan with no idle step
  (``aifnav.eval.plan_runs.plan_arrivals``; an idle step at the end of the window counts as late);
- each robot's idle share: the fraction of its steps in the window with no plan step running,
  split into waiting for a late plan and stopped by the safety rules
  (``aifnav.eval.plan_runs.idle_by_cause``; idle at the window's start is neither); the table
  gives the worst robot's and the mean;
- "in time": every robot got a next plan and none came late.

Weights: ``--preset cpu`` the committed ``models/``; ``paper`` and ``tiny``: random weights of
those sizes, in the folders the method names (written under ``--logs``), since the cost does not
depend on them.
Writes ``fleet.json``, ``table.md``, ``method.json`` and ``fleet.png`` (decisions/s, latency and
the worst robot's idle share vs N) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aifnav import method, presets, protocol, transport
from aifnav.eval.plan_runs import bump_ends, idle_by_cause, late_runs, plan_arrivals, runs_of
from aifnav.eval.trial import render_goal
from aifnav.paths import MODELS
from aifnav.sim.patterns import PATTERNS
from aifnav.stack import Stack, StackSpec

ROBOTS = [1, 2, 4, 8, 16]  # the curve to N = 16 (issue 24)


def folders(cfg: method.MethodConfig) -> dict[str, str]:
    """The checkpoint folders the method's services load (relative to ``--models``), by the
    kind of model each holds; CEM proposes without one."""
    wm, p = cfg.world_model, cfg.policy
    out = {wm.kind: wm.checkpoint or wm.kind, "feature": wm.feature}
    if p.kind != "cem":
        out[p.kind] = p.checkpoint or p.kind
    if wm.outcome is not None:
        out["outcome"] = wm.outcome
    return out


def random_models(preset: str, out: Path, cfg: method.MethodConfig | None = None) -> Path:
    """Checkpoints of ``preset``'s sizes with random weights, one in each folder method ``cfg``
    names (None: the default method's at ``preset``): world model, f, policy and, where the
    method reads one, the outcome model."""
    import torch

    from aifnav.models import checkpoint
    from aifnav.models.policy.config import model_config
    from aifnav.models.policy.registry import POLICIES
    from aifnav.models.worldmodel.config import FeatureConfig, OutcomeConfig, world_model_config
    from aifnav.models.worldmodel.feature import FeatureEncoder
    from aifnav.models.worldmodel.outcome import OutcomeModel
    from aifnav.models.worldmodel.registry import build_world_model

    cfg = cfg or method.resolve(method.DEFAULT_METHOD, preset)
    names = folders(cfg)
    if absolute := [f for f in names.values() if Path(f).is_absolute()]:
        raise SystemExit(f"method {cfg.name} names checkpoint folders outside --models "
                         f"({absolute}): random weights are written only under {out}")
    torch.manual_seed(0)
    fcfg = presets.apply_preset(FeatureConfig(), presets.FEATURE_PRESETS, preset)
    real = MODELS / names["feature"] / "config.json"
    if real.is_file() and checkpoint.read_meta(real.parent)["model"].get("distance") == "head":
        fcfg = fcfg.model_copy(update={"distance": "head"})  # as the method's f reads distances
    feature = FeatureEncoder(fcfg)
    models = {"feature": feature}
    for kind in names:
        if kind == "outcome":
            models[kind] = OutcomeModel(OutcomeConfig(feature_dim=feature.cfg.out_dim))
        elif kind in POLICIES:
            models[kind] = POLICIES[kind](model_config(kind, preset))
        elif kind != "feature":
            models[kind] = build_world_model(world_model_config(kind, preset))
    for kind, model in models.items():
        checkpoint.save(out / names[kind], model, {"kind": kind, "model": model.cfg.model_dump(
            mode="json")}, step=0)
    return out


class Services(Stack):
    """Router + one world model + one policy serving ``robots`` (no bridge, no selector)."""

    def __init__(self, robots: list[str], cfg: method.MethodConfig, models: Path,
                 log_dir: Path, device: str, threads: int, max_batch: int,
                 lease_ms: int | None) -> None:
        super().__init__(StackSpec(method=cfg, models=models, lease_ms=lease_ms), log_dir)
        self.robots, self.device, self.threads, self.max_batch = robots, device, threads, max_batch

    def commands(self) -> dict[str, list[str]]:
        z = [*self._zenoh(), "--no-shm"]
        robots = [a for r in self.robots for a in ("--robot", r)]
        common = ["--method", str(self.method_file()), "--models", str(self.spec.models),
                  *robots, "--device", self.device, "--threads", str(self.threads),
                  "--max-batch", str(self.max_batch), *z]
        cmds = {
            "router": ["router", *self._zenoh(listen=True)],
            "worldmodel": ["serve", "worldmodel", *common],
            "policy": ["serve", "policy", *common],
        }
        if self.spec.lease_ms is not None:
            cmds = {k: [*v, "--lease-ms", str(self.spec.lease_ms)] for k, v in cmds.items()}
        return cmds

    def start(self) -> Services:
        self.start_one("router")
        self.wait_router()
        self.start_one("worldmodel")
        self.start_one("policy")
        return self


class Robot:
    """One simulated robot: a real-time sim bridge and a selector, in this process."""

    def __init__(self, session, robot: str, k: int, cfg: method.MethodConfig, render: bool,
                 goals: dict) -> None:
        from aifnav.client import Client
        from services.robot_bridge.service import Bridge, BridgeConfig
        from services.robot_bridge.sim import SimBackend
        from services.selector.service import Selector, SelectorConfig

        p = PATTERNS[1 + k % len(PATTERNS)]
        self.robot, self.start = robot, (p.x, p.y, p.yaw)
        goal = PATTERNS[1 + (k + 4) % len(PATTERNS)]
        if goal.name not in goals:
            goals[goal.name] = render_goal((goal.x, goal.y, goal.yaw))
        self.goal = goals[goal.name]
        # (time, step, plan id, contact onset) of each observation
        self.ids: list[tuple[float, int, str, bool]] = []
        self.client = Client(session, robot)
        self.backend = SimBackend(start=self.start, render=render)
        self.bridge = Bridge(session, self.backend, BridgeConfig(robot=robot, lockstep=False))
        self.selector = Selector(session, SelectorConfig(robot=robot, method=cfg, seed=k))
        self.client.watch_obs(self._on_obs)

    def _on_obs(self, obs: protocol.Observation) -> None:
        if obs.episode == 1:
            self.ids.append((time.monotonic(), obs.step, obs.plan_id, obs.collision))

    def begin(self) -> None:
        self.bridge.start()
        self.selector.start()
        self.client.wait_for(["worldmodel", "policy", "selector", "bridge"], timeout=120)
        self.client.reset_episode(1)
        time.sleep(0.2)  # every service sees the episode before the bridge's first frame
        self.client.bridge_reset(self.start, 1, timeout=30)
        self.client.set_goal(self.goal, name=self.robot, confirm=30)

    def first_plan(self) -> bool:
        return any(pid for _, _, pid, _ in list(self.ids))

    def close(self) -> None:
        self.selector.close()
        self.bridge.close()
        self.client.close()


def percentile(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def idle_share(ids: list[str], bumps: list[bool] | None = None, since: int = 0) -> dict:
    """One robot's steps in the window (its plan id per step, '' = no plan step ran; ``bumps``:
    the contact onset each step ended with): how many, the share idle, and the idle steps by
    cause (``idle_by_cause``: waiting for a late plan, stopped by the safety rules; after a plan
    that ended at its contact onset (``planning.stop_on_bump``): the re-plan from where the
    bump left the robot, which needs the frame after it; idle before the first plan is none of
    them). ``idle_between_plans``: the late and the
    stopped share, what a plan in time avoids. ``since``: the window's first step; the steps
    before it only tell the causes (a plan the window cuts at its start is whole). No step in
    the window: the robot did nothing, idle share 1."""
    runs = runs_of(ids)
    bumped = bump_ends(ids, bumps) if bumps is not None else set()
    c = idle_by_cause(runs, bumped, since)
    idle = sum(1 for pid in ids[since:] if not pid)
    steps = len(ids) - since
    return {"steps": steps, "idle_steps": idle,
            "idle_share": idle / steps if steps > 0 else 1.0,
            "idle_between_plans": ((c["waiting"] + c["stopped"]) / steps
                                   if steps > 0 else 1.0),
            "idle_waiting": c["waiting"], "idle_stopped": c["stopped"],
            "idle_after_bump": c["after_bump"]}


def fleet(n: int, args, cfg: method.MethodConfig, models: Path, bar: tqdm) -> dict:
    """One run with ``n`` robots running method ``cfg``; the row of the table."""
    robots = [f"r{i}" for i in range(n)]
    logs = Path(args.logs) / f"n{n}"
    with Services(robots, cfg, models, logs, args.device, args.threads, args.max_batch,
                  args.lease_ms) as stack, transport.open_session(transport.make_config(
                      mode="client", connect=[stack.endpoint], multicast_scouting=False,
                      shared_memory=False, lease_ms=args.lease_ms or presets.ZENOH_LEASE_MS)
                  ) as session:
        goals: dict = {}
        fleet_ = [Robot(session, r, k, cfg, args.render, goals) for k, r in enumerate(robots)]
        try:
            starters = [threading.Thread(target=r.begin) for r in fleet_]
            for t in starters:
                t.start()
            for t in starters:
                t.join()
            deadline = time.monotonic() + args.warmup
            while not all(r.first_plan() for r in fleet_):
                stack.check()
                if time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            bar.set_postfix_str(f"N={n}")
            t0, wall0 = time.monotonic(), time.time()
            while (left := t0 + args.seconds - time.monotonic()) > 0:
                time.sleep(min(1.0, left))
                bar.update(min(1.0, left))
                stack.check()
            t1, wall1 = time.monotonic(), time.time()
            reports = [(r.robot, list(r.selector.history)) for r in fleet_]
            # every step up to the window's end, and where the window begins: what came before
            # it tells what the window's first idle steps followed
            steps = [(r.robot, [(pid, bump) for t, _, pid, bump in list(r.ids) if t < t1],
                      sum(1 for t, *_ in list(r.ids) if t < t0)) for r in fleet_]
        finally:
            for r in fleet_:
                r.close()
            for r in fleet_:
                r.backend.close()
    made = [rep for _, hist in reports for rep in hist if rep.plan is not None]
    decisions = [rep for rep in made if wall0 <= rep.plan.stamp < wall1]
    latency = [rep.timings_ms["total"] / 1e3 for rep in decisions]
    ids = {robot: [pid for pid, _ in seq] for robot, seq, _ in steps}
    bumps = {robot: [b for _, b in seq] for robot, seq, _ in steps}
    since = {robot: k for robot, _, k in steps}
    arrivals = {robot: plan_arrivals(runs_of(ids[robot]), bump_ends(ids[robot], bumps[robot]),
                                     since[robot]) for robot in ids}
    # where each late plan came, and the decision that made the plan the robot waited for: its
    # time, how far ahead of the running plan's end it began, and when it was sent
    sent = {rep.plan.plan_id: rep for rep in made}
    late_at = []
    for robot in ids:
        for lr in late_runs(runs_of(ids[robot]), since[robot]):
            rep = sent.get(lr["next"])
            late_at.append({"robot": robot, **lr, "window_steps": len(ids[robot]),
                            "decision_ms": None if rep is None else {
                                k: round(rep.timings_ms[k]) for k in
                                ("total", "propose", "efe", "ahead")}})
    in_time = sum(a["in_time"] for a in arrivals.values())
    late = sum(a["late"] for a in arrivals.values())
    stopped = sum(a["after_stop"] for a in arrivals.values())
    after_bump = sum(a["after_bump"] for a in arrivals.values())
    starved = [robot for robot, a in arrivals.items()
               if a["in_time"] + a["late"] + a["after_bump"] == 0]
    idle = {robot: idle_share(ids[robot], bumps[robot], since[robot]) for robot in ids}
    shares = [v["idle_share"] for v in idle.values()]
    between = [v["idle_between_plans"] for v in idle.values()]
    return {"robots": n, "method": cfg.label(), "render": args.render,
            # the methods the run's decisions (the window's and those before it) say ran (the
            # selector's), and any the world model or the policy said they ran instead
            "methods_seen": sorted({rep.method for rep in made}),
            "method_mismatch": sorted({f"{k}: {v}" for rep in made
                                       for k, v in rep.method_mismatch.items()}),
            "seconds": t1 - t0, "decisions": len(decisions),
            "decisions_per_s": len(decisions) / (t1 - t0),
            "latency_p50_s": percentile(latency, 50), "latency_p99_s": percentile(latency, 99),
            "latency_max_s": max(latency, default=float("nan")),
            "plans_in_time": in_time, "plans_late": late, "plans_after_stop": stopped,
            "plans_after_bump": after_bump, "late_at": late_at,
            "in_time_frac": in_time / max(1, in_time + late), "starved": starved,
            "all_in_time": late == 0 and stopped == 0 and not starved,
            "idle": idle, "idle_share_max": max(shares, default=1.0),
            "idle_between_plans_max": max(between, default=1.0),
            "idle_share_mean": float(np.mean(shares)) if shares else 1.0,
            "efe_infer_ms_p50": percentile([rep.timings_ms["efe_infer"] for rep in decisions],
                                           50),
            "loadavg_1min": os.getloadavg()[0]}


def table(rows: list[dict], args, cfg: method.MethodConfig) -> str:
    head = ("| robots | decisions/s | decision p50 / p99 (s) | plans in time | late | after a "
            "safety stop | after a bump | every robot in time | idle between plans, worst robot "
            "| idle share, worst robot / mean | EFE pass p50 (ms) | load avg |")
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(f"| {r['robots']} | {r['decisions_per_s']:.2f} | {r['latency_p50_s']:.2f} / "
                     f"{r['latency_p99_s']:.2f} | {100 * r['in_time_frac']:.1f} % "
                     f"({r['plans_in_time']}) | {r['plans_late']} | {r['plans_after_stop']} | "
                     f"{r.get('plans_after_bump', 0)} | "
                     f"{'yes' if r['all_in_time'] else 'no'} | "
                     f"{100 * r.get('idle_between_plans_max', r['idle_share_max']):.1f} % | "
                     f"{100 * r['idle_share_max']:.1f} % / {100 * r['idle_share_mean']:.1f} % | "
                     f"{r['efe_infer_ms_p50']:.0f} | {r['loadavg_1min']:.1f} |")
    ok = [r["robots"] for r in rows if r["all_in_time"]]
    lease = f"{args.lease_ms} ms" if args.lease_ms else f"the preset's {presets.ZENOH_LEASE_MS} ms"
    lines += ["", f"Largest N with every robot's next plan in time: "
                  f"{max(ok) if ok else 'none'} (method {cfg.label()}, preset {args.preset}, "
                  f"device {args.device}, frames {'rendered' if args.render else 'not rendered'}"
                  f", lease {lease}, {args.seconds:.0f} s a run, plan T_a = {presets.T_A} steps "
                  f"× {presets.DT} s). Idle share: a robot's steps in the window with no plan "
                  f"step running; between plans: waiting for a late plan or stopped by the "
                  f"safety rules, not the re-plan after a plan that ended at its bump."]
    return "\n".join(lines)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["robots"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(n, [r["decisions_per_s"] for r in rows], "o-", label="decisions/s")
    demand = [k / (presets.T_A * presets.DT) for k in n]
    ax.plot(n, demand, "--", color="grey", label="needed: N / 6.4 s")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("robots N")
    ax.set_ylabel("decisions per second")
    ax2 = ax.twinx()
    ax2.plot(n, [r["latency_p50_s"] for r in rows], "s:", color="C3", label="p50 latency (s)")
    ax2.set_ylabel("decision latency p50 (s)", color="C3")
    for r in rows:
        if not r["all_in_time"]:
            ax.plot(r["robots"], r["decisions_per_s"], "x", color="red", ms=10)
    # the worst robot's idle share, on a third axis (0–100 %)
    ax3 = ax.twinx()
    ax3.spines["right"].set_position(("axes", 1.15))
    ax3.plot(n, [100 * r["idle_share_max"] for r in rows], "^-.", color="C2",
             label="idle share, worst robot (%)", clip_on=False)
    ax3.set_ylim(0, 100)
    ax3.set_ylabel("idle share, worst robot (%)", color="C2")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    lines3 = ax3.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0] + lines3[0], lines[1] + lines2[1] + lines3[1],
              loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", type=int, nargs="+", default=ROBOTS)
    parser.add_argument("--method", default=method.DEFAULT_METHOD,
                        help=f"a method name ({', '.join(method.METHODS)}) or a json5 file "
                             f"(default: {method.DEFAULT_METHOD})")
    parser.add_argument("--seconds", type=float, default=60.0, help="measured, per N")
    parser.add_argument("--warmup", type=float, default=120.0,
                        help="at most this long for every robot's first plan")
    parser.add_argument("--preset", choices=list(method.METHOD_PRESETS), default="cpu")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=1, help="torch threads per service")
    parser.add_argument("--max-batch", type=int, default=8)
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="every session's link lease (default: the preset's 300 ms)")
    parser.add_argument("--render", action=argparse.BooleanOptionalAction, default=True,
                        help="render every step (default); --no-render: every frame repeats "
                             "the view at the start pose")
    parser.add_argument("--models", default=None,
                        help="checkpoints (default: models/ at cpu, random weights otherwise)")
    parser.add_argument("--out", default="results/fleet")
    parser.add_argument("--logs", default="out/fleet")
    args = parser.parse_args(argv)
    cfg = method.resolve(args.method, args.preset)
    # a SIGTERM (or a timeout) unwinds the with-blocks, so the services' processes stop too
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    Path(args.logs).mkdir(parents=True, exist_ok=True)
    # the in-process bridges' and selectors' logs, away from the progress bar
    logging.basicConfig(filename=Path(args.logs) / "robots.log", level=logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.models:
        models = Path(args.models)
    elif args.preset == "cpu":
        models = MODELS
    else:
        models = random_models(args.preset, Path(args.logs) / f"models-{args.preset}", cfg)
    if missing := [str(method.checkpoint_dir(models, f)) for f in folders(cfg).values()
                   if not (method.checkpoint_dir(models, f) / "config.json").is_file()]:
        raise SystemExit(f"method {cfg.name} needs checkpoints that are not there: {missing}")
    cfg.write(out / "method.json")  # the resolved method beside its numbers
    rows = []
    with tqdm(total=args.seconds * len(args.robots), unit="s", desc="fleet") as bar:
        for n in args.robots:
            row = fleet(n, args, cfg, models, bar)
            rows.append(row)
            (out / "fleet.json").write_text(json.dumps(rows, indent=1))  # as they finish
            tqdm.write(f"N={n}: {row['decisions_per_s']:.2f} decisions/s, p50 "
                       f"{row['latency_p50_s']:.2f} s, in time {100 * row['in_time_frac']:.0f} %, "
                       f"idle (worst robot) {100 * row['idle_share_max']:.0f} %")
    md = table(rows, args, cfg)
    print(md)
    (out / "table.md").write_text(md + "\n")
    plot(rows, out / "fleet.png", f"one world model + one policy, method {cfg.name}, preset "
                                  f"{args.preset}, {args.device}")


if __name__ == "__main__":
    main()
