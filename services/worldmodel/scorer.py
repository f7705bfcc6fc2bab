"""``aifnav serve bound``: the bounds' stand-in for the world model (sim only, issue 9).

It answers the world model's ``aif/<robot>/worldmodel/efe`` with an ``EfeReply`` of the same
shape, scored by a bound of ``aifnav.eval.bounds`` (``random`` pick, ground-truth ``oracle``,
``render``: the EFE terms on frames rendered along each candidate's true path), and holds the
liveliness token ``alive/worldmodel/bound-<kind>``: the selector, the policy and the bridge run
unchanged, so the same candidates are chosen among by the same selector, only the scoring
differs. ``aifnav eval nav --method random|oracle|render --launch`` starts it in place of the
world model (``aifnav.stack.METHODS``).

The true pose comes from the sim bridge's ground truth (``bridge/state``: the path row of the
belief's step); the goal's true pose and the trial's room from the goal message's sim-only
``truth`` field, which ``aifnav eval nav`` fills. ``render`` keeps the world model's belief
exactly as the world-model service does (the same ``Engine``), so its epistemic term is the KL
of filtering the rendered frames from the belief the real world model would hold.

As in the world-model service (the same loop, ``worker.py``), callbacks only enqueue, one worker
owns the bound (and its MuJoCo rooms), and an EFE query waits until the observation
``min_belief_step`` of its episode has arrived; the steps of the request's ``prefix`` the robot has
already executed are skipped. One robot, one request a pass (the bounds are not batched).
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np
import zenoh

from aifnav import method, method_cli, presets, protocol, transport
from aifnav.episodes import EpisodeGate, observe_seed
from aifnav.eval.bounds import Decision, build_bound
from aifnav.sim.room import CONTACT_MODELS, DEFAULT_CONTACT
from services.worldmodel.worker import EfeWorker, Waiting, read

log = logging.getLogger("aifnav.bound")

MAX_PENDING = 32  # EFE queries waiting (the selector has one)
BRIDGE_TIMEOUT_S = 5.0


class BoundService(EfeWorker):
    role = "bound"

    def __init__(self, session: zenoh.Session, bound, robot: str = protocol.DEFAULT_ROBOT,
                 engine=None, method_label: str = "") -> None:
        """``engine`` (``render``): the world model whose belief follows the observations;
        ``method_label``: the method it was built from, carried in every reply."""
        if bound.needs_belief and engine is None:
            raise ValueError(f"bound {bound.kind!r} needs a world model engine")
        super().__init__([robot], MAX_PENDING)
        self.session, self.bound, self.robot, self.engine = session, bound, robot, engine
        self.kind = f"bound-{bound.kind}"
        self.method_label = method_label
        # the bridge's episode, as the world model's (issue 23: never one stray observation);
        # current None: just started
        self.gate: EpisodeGate = EpisodeGate(confirm=presets.EPISODE_CONFIRM)
        self.step = -1  # the last observation step folded in
        self.stamp: float | None = None  # and its stamp (an exact repeat is a no-op)
        self.belief = engine.initial() if engine is not None else None
        self.goal: protocol.Goal | None = None
        self.goal_feature = None
        r = robot
        self._decls = [
            session.declare_subscriber(protocol.key_obs(r), self.enqueue("obs", r)),
            session.declare_subscriber(protocol.key_goal(r), self.enqueue("goal", r)),
            session.declare_subscriber(protocol.key_episode(r), self.enqueue("episode", r)),
            session.declare_queryable(protocol.key_efe(r), self.enqueue("efe", r)),
            session.declare_queryable(protocol.key_goal(r), self._on_goal_query),
            transport.declare_alive(session, r, "worldmodel", self.kind),
        ]

    def start(self) -> BoundService:
        goal = transport.recover_goal(self.session, self.robot, timeout=0.5)
        if goal is not None:
            self.inbox.put("goal", self.robot, goal)
        self.thread.start()
        log.info("bound %s up for robot %s", self.kind, self.robot)
        return self

    def close(self) -> None:
        self.close_worker()
        for d in reversed(self._decls):
            d.undeclare()

    def _on_goal_query(self, query: zenoh.Query) -> None:
        goal = self.goal
        if goal is None:
            query.reply_err(b"no goal set")
        else:
            query.reply(query.key_expr, goal.encode())

    # ------------------------------------------------------------------ worker

    def finish(self) -> None:
        if hasattr(self.bound, "close"):
            self.bound.close()

    def _belief_at(self, robot: str) -> tuple[EpisodeGate, int]:
        return self.gate, self.step

    def _on_obs(self, robot: str, sample: zenoh.Sample) -> None:
        got = read(protocol.Observation, sample, "observation",
                   image=self.engine is not None or self.bound.needs_obs)
        if got is None:
            return
        obs, image = got
        seen = self.gate.on_obs(obs.episode, obs.step, (obs, image))
        if seen in ("stale", "held"):
            return
        if seen == "switched":
            self._reset()
            for held, held_image in self.gate.take_held():  # its first ones came first
                self._fold(held, held_image)
        self._fold(obs, image)

    def _reset(self) -> None:
        self.step, self.stamp = -1, None
        if self.engine is not None:
            self.belief = self.engine.initial()
        if self.bound.needs_obs:
            self.bound.reset()

    def _fold(self, obs: protocol.Observation, image) -> None:
        """One observation of the current episode (``render``: into the belief)."""
        if (obs.step, obs.stamp) == (self.step, self.stamp):
            return  # the same one again (a bridge re-announcing its episode)
        if self.engine is not None:
            if obs.step == 0 or obs.step <= self.step:
                self.belief = self.engine.initial()  # a bridge reset, time going backwards
            self.belief = self.engine.observe(self.belief, obs.action, image,
                                              observe_seed(obs.episode, obs.step, obs.seed))
        if self.bound.needs_obs:  # ``belief``: its own pose belief, from odometry and frames
            if obs.step == 0 or obs.step <= self.step:
                self.bound.reset()
            self.bound.observe((obs.odom.x, obs.odom.y, obs.odom.yaw), image)
        self.step, self.stamp = obs.step, obs.stamp

    def _on_goal(self, robot: str, sample) -> None:
        got = read(protocol.Goal, sample, "goal", image=True)
        if got is None:
            return
        goal, image = got
        if self.engine is not None:
            self.goal_feature = self.engine.feature(image)
        self.goal = goal
        log.info("goal set: %s (truth %s)", goal.name or "(unnamed)", goal.truth)

    def _on_episode(self, robot: str, sample: zenoh.Sample) -> None:
        got = read(protocol.Episode, sample, "episode message")
        if got is None:
            return
        ep = got[0]
        if self.gate.on_episode(ep.episode):
            self._reset()
            for held, held_image in self.gate.take_held():  # its first ones came first
                self._fold(held, held_image)

    def _on_efe(self, robot: str, w: Waiting) -> None:
        self.wait(robot, w)  # decoded on admission (worker.py)

    def serve(self, batch: list[tuple[str, Waiting]]) -> None:
        for robot, w in batch:
            t0 = time.perf_counter()
            try:
                terms = self.bound.score(self._decision(w.request))
                reply = protocol.EfeReply(epistemic=terms.epistemic, extrinsic=terms.extrinsic,
                                          bump=terms.bump,
                                          world_model=self.kind, belief_step=self.step,
                                          infer_ms=(time.perf_counter() - t0) * 1e3,
                                          method=self.method_label)
            except Exception as exc:  # noqa: BLE001 - answered, never left to time out
                log.exception("bound failed")
                self.refuse(robot, w, f"EfeRequest: bound {self.kind} failed: "
                                      f"{type(exc).__name__}: {str(exc)[:300]}")
                continue
            self.answer(robot, w, reply)

    def _decision(self, req: protocol.EfeRequest) -> Decision:
        """The request with the sim's truth at the belief's step beside it."""
        prefix = np.zeros((0, 2), np.float32) if req.prefix is None else req.prefix
        if req.min_belief_step >= 0:  # the steps the robot has executed since are done
            prefix = prefix[max(0, self.step - req.min_belief_step):]
        d = Decision(candidates=req.candidates, prefix=prefix, seed=req.seed)
        if self.bound.needs_truth:
            truth = self.goal.truth if self.goal is not None else None
            if truth is None:
                raise ValueError("Goal.truth: the oracle and render bounds need the goal's true "
                                 "pose (aifnav eval nav sets it; sim only)")
            d.goal = (truth.pose.x, truth.pose.y, truth.pose.yaw)
            d.room = truth.room
            d.pose = self._true_pose(self.step, req.episode)
        if self.bound.needs_belief:
            goal = self.goal_feature if req.goal is None else \
                self.engine.feature(req.goal.to_array("goal.image"))
            if goal is None:
                raise ValueError("EfeRequest.goal: none given and no goal set on this robot")
            d.belief, d.goal_feature = self.belief, goal
        return d

    def _true_pose(self, step: int, episode: int | None) -> tuple[float, float, float]:
        """The robot's ground-truth pose at observation ``step`` (-1: now) from the sim bridge."""
        state = transport.request(self.session, protocol.key_bridge_state(self.robot),
                                  protocol.BridgeStateRequest(since_step=max(step, 0)),
                                  protocol.BridgeState, BRIDGE_TIMEOUT_S)
        if state.pose is None:
            raise ValueError(f"bridge/state: backend {state.backend!r} reports no true pose "
                             f"(the bounds are sim only)")
        if episode is not None and state.episode != episode:
            raise ValueError(f"bridge/state: the bridge is in episode {state.episode}, the "
                             f"request in {episode}")
        if step < 0 or state.step == step:
            return state.pose.x, state.pose.y, state.pose.yaw
        rows = [r for r in (state.path if state.path is not None else []) if int(r[0]) == step]
        if not rows:
            raise ValueError(f"bridge/state: no true pose at step {step} (bridge at step "
                             f"{state.step})")
        return tuple(float(v) for v in rows[0][1:])


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--seed", type=int, default=0, help="random: mixed into each request's")
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    parser.add_argument("--contact", choices=CONTACT_MODELS, default=DEFAULT_CONTACT,
                        help="the sim bridge's contact model: candidates are driven as the robot "
                             "will drive them (default %(default)s)")
    method_cli.add_method_args(parser, "bound")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    cfg = method_cli.method_from_args(args)
    wm = cfg.world_model
    if wm.bound is None:
        raise SystemExit(f"method {cfg.name} names no bound (world_model.bound): run 'aifnav "
                         f"serve worldmodel'")
    engine = None
    if wm.bound == "render":
        from aifnav.models.worldmodel.engine import Engine

        engine = Engine.load(method.checkpoint_dir(args.models, wm.checkpoint or wm.kind),
                             method.checkpoint_dir(args.models, wm.feature), args.device,
                             args.threads)
    bound = build_bound(wm.bound, engine, args.seed, wm.true_bump, args.contact,
                        wm.belief_res, wm.belief_headings, cfg.efe.epistemic)
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        service = BoundService(session, bound, args.robot, engine, cfg.label()).start()
        transport.serve_until(stop, [service.thread], [service.progress])
        service.close()
    return 0
