"""``aifnav serve worldmodel``: the belief, the goal, and the EFE terms (paper Section III-E).

Per robot id it keeps the MTRSSM posterior up to date from ``aif/<robot>/obs`` (reset on
``episode`` and on a bridge reset, i.e. step 0), holds the goal feature f(o_g) from
``aif/<robot>/goal``, and answers ``aif/<robot>/worldmodel/efe`` with the per-step epistemic and
extrinsic terms of each candidate and ``infer_ms``. The episode is the bridge's, as the
selector's is (issue 23, ``aifnav/episodes.py``): an episode message, or
``presets.EPISODE_CONFIRM`` of its observations of a new episode in a row (held meanwhile, then
folded in), never one stray observation; the same observation again is folded in once.

One service serves a fleet (``--robot`` repeated): the EFE requests of several robots that are
ready together are answered by one batched rollout (``Engine.efe_many``), each robot getting the
numbers it would get alone; at most one request per robot a pass, oldest first, at most
``--max-batch`` requests and ``--max-rollouts`` rollouts a pass (by device: batching pays on a
GPU, and on a CPU only while the batch stays in cache), at most ``MAX_PENDING`` waiting per robot
(more are refused with ``reply_err`` naming the cap). The loop, the fairness and the bound:
``worker.py``. ``infer_ms`` is the time of the pass that answered the request.

Admission by cost (issue 23, ``admission.py``): a request costing more than the method's own
decision allows, or one that would queue more than finishes within 2× its decision time, is
refused at once naming its cost and the budget.

It holds the goal message too and answers it on ``goal`` (beside the selector), and asks for it
when it starts, so a restart of either one loses no goal.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import zenoh

from aifnav import method, method_cli, presets, protocol, transport
from aifnav.episodes import EpisodeGate, observe_seed
from aifnav.models.worldmodel.engine import EfeCall, Engine
from services.worldmodel.admission import Budget, budget_of, default_budget
from services.worldmodel.worker import EfeWorker, Waiting, read

log = logging.getLogger("aifnav.worldmodel")


@dataclass
class RobotState:
    belief: object = None  # aifnav.models.worldmodel.belief.Belief, batch 1
    step: int = -1
    stamp: float | None = None  # the last folded observation's (an exact repeat is a no-op)
    # the bridge's episode (issue 23): an episode message, or EPISODE_CONFIRM of its
    # observations in a row, never one stray observation; current None: just started
    gate: EpisodeGate = field(
        default_factory=lambda: EpisodeGate(confirm=presets.EPISODE_CONFIRM))
    goal_feature: object = None  # (D,) tensor
    goal_name: str = ""
    goal: object = None  # the protocol.Goal it came from (answered on ``goal``)
    # the camera frames of the belief's last two steps, oldest first (the outcome model's input)
    frames: list = field(default_factory=list)


# EFE queries waiting per robot: the selector has one, CEM one at a time; the rest are callers
# that gave up. Each holds its payload (≤ 8 MiB) until answered, so 8 bound that to 64 MiB a robot.
MAX_PENDING = 8
MAX_BATCH = 8  # requests (robots) in one batched rollout
# Rollouts (candidates × M × N) in one pass, by device. CUDA: 8 robots at the paper's 8 × 5 × 5,
# ~1,600 images a step (decoder activations ~0.5 GB at 60×80). CPU: batching pays only while the
# activations stay in cache; measured here (cpu preset, 32 rollouts a robot, 1 thread, loaded
# machine), R robots one after another vs one batch: R = 2 1.12× faster batched, R = 4 0.83×,
# R = 8 0.75× (slower). So on CPU a pass holds 2 robots' worth (64 rollouts) at the cpu preset.
MAX_ROLLOUTS = {"cuda": 1600, "cpu": 64}


class WorldModelService(EfeWorker):
    role = "world model"

    def __init__(self, session: zenoh.Session, engine, robots: list[str], kind: str,
                 max_batch: int = MAX_BATCH, max_rollouts: int | None = None,
                 method_label: str = "", budget: Budget | None = None) -> None:
        """``max_rollouts`` None: the device's (``MAX_ROLLOUTS``); ``method_label``: the
        method it was built from (name@digest), carried in every reply; ``budget``: what a
        request may cost (``admission.budget_of`` the method; None: the default method's)."""
        if max_rollouts is None:
            max_rollouts = MAX_ROLLOUTS.get(torch.device(engine.device).type, 64)
        super().__init__(robots, MAX_PENDING, max_batch, max_rollouts,
                         budget or default_budget())
        self.session = session
        self.engine = engine
        self.model_kind = kind
        self.method_label = method_label
        self.robots = {r: RobotState(belief=engine.initial()) for r in robots}
        self._decls = []
        for r in robots:
            self._decls += [
                session.declare_subscriber(protocol.key_obs(r), self.enqueue("obs", r)),
                session.declare_subscriber(protocol.key_goal(r), self.enqueue("goal", r)),
                session.declare_subscriber(protocol.key_episode(r), self.enqueue("episode", r)),
                session.declare_queryable(protocol.key_efe(r), self.enqueue("efe", r)),
                session.declare_queryable(protocol.key_goal(r), self._goal_query(r)),
                transport.declare_alive(session, r, "worldmodel", kind),
            ]

    def start(self) -> WorldModelService:
        for r in self.robots:  # a restarted world model takes the goal from who holds it
            goal = transport.recover_goal(self.session, r, timeout=0.5)
            if goal is not None:
                self.inbox.put("goal", r, goal)
        self.thread.start()
        log.info("world model %s up for robots %s on %s (batches of up to %d; a request may "
                 "cost %d imagined steps, a robot's queue %d)", self.model_kind,
                 list(self.robots), self.engine.device, self.max_batch, self.budget.request,
                 self.budget.queue)
        return self

    def close(self) -> None:
        self.close_worker()
        for d in reversed(self._decls):
            d.undeclare()

    def _goal_query(self, robot: str):
        def answer(query: zenoh.Query) -> None:
            goal = self.robots[robot].goal
            if goal is None:
                query.reply_err(b"no goal set")
            else:
                query.reply(query.key_expr, goal.encode())
        return answer

    # ------------------------------------------------------------------ worker

    def _belief_at(self, robot: str) -> tuple[EpisodeGate, int]:
        state = self.robots[robot]
        return state.gate, state.step

    def _on_obs(self, robot: str, sample: zenoh.Sample) -> None:
        state = self.robots[robot]
        got = read(protocol.Observation, sample, "observation", image=True)
        if got is None:
            return
        obs, image = got
        was = state.gate.candidate
        seen = state.gate.on_obs(obs.episode, obs.step, (obs, image))
        if seen == "held" and was != obs.episode:  # once a run of them
            log.warning("observation of episode %d (step %d) for %s held: the belief stays in "
                        "episode %s until an episode message or %d of them in a row",
                        obs.episode, obs.step, robot, state.gate.current,
                        presets.EPISODE_CONFIRM)
        if seen in ("stale", "held"):
            return
        if seen == "switched":
            self._reset(state)
            for held, held_image in state.gate.take_held():  # its first ones came first
                self._fold(state, held, held_image)
        self._fold(state, obs, image)

    def _reset(self, state: RobotState) -> None:
        state.belief, state.step, state.stamp, state.frames = self.engine.initial(), -1, None, []

    def _fold(self, state: RobotState, obs: protocol.Observation, image) -> None:
        """One observation of the current episode into the belief."""
        if (obs.step, obs.stamp) == (state.step, state.stamp):
            return  # the same one again (a bridge re-announcing its episode)
        if obs.step == 0 or obs.step <= state.step:
            # a bridge reset, or time going backwards: start from the prior
            state.belief, state.frames = self.engine.initial(), []
        elif state.step >= 0 and obs.step != state.step + 1:
            log.warning("observation gap: step %d after %d", obs.step, state.step)
        state.belief = self.engine.observe(state.belief, obs.action, image,
                                          observe_seed(obs.episode, obs.step, obs.seed))
        state.step, state.stamp = obs.step, obs.stamp
        state.frames = [*state.frames[-1:], image]

    def _on_goal(self, robot: str, sample) -> None:
        state = self.robots[robot]
        got = read(protocol.Goal, sample, "goal", image=True)
        if got is None:
            return
        goal, image = got
        state.goal_feature, state.goal_name = self.engine.feature(image), goal.name
        state.goal = goal
        log.info("goal set for %s: %s", robot, goal.name or "(unnamed)")

    def _on_episode(self, robot: str, sample: zenoh.Sample) -> None:
        state = self.robots[robot]
        got = read(protocol.Episode, sample, "episode message")
        if got is None:
            return
        ep = got[0]
        if state.gate.on_episode(ep.episode):
            self._reset(state)
            for held, held_image in state.gate.take_held():  # its first ones came first
                self._fold(state, held, held_image)

    def _on_efe(self, robot: str, w: Waiting) -> None:
        """An admitted request: its own goal's feature now, so it waits holding (D,) numbers,
        not the decoded image."""
        goal = w.request.goal
        try:
            image = None if goal is None else goal.to_array("goal.image")
        except protocol.ProtocolError as exc:
            self.refuse(robot, w, str(exc))
            return
        if image is None and self.robots[robot].goal_feature is None:
            self.refuse(robot, w, "EfeRequest.goal: none given and no goal set on this robot")
            return
        w.goal = None if image is None else self.engine.feature(image)
        self.wait(robot, w)

    def _call(self, robot: str, w: Waiting) -> EfeCall:
        """A ready request → the engine's call, from the robot's belief now."""
        state, req = self.robots[robot], w.request
        goal_feature = state.goal_feature if w.goal is None else w.goal
        prefix = req.prefix
        if prefix is not None:  # the belief may already hold some of its steps
            prefix = prefix[max(0, state.step - req.min_belief_step):]
        return EfeCall(state.belief, req.candidates, goal_feature, req.M, req.N, req.seed, prefix,
                       state.frames, req.imagined)

    def serve(self, batch: list[tuple[str, Waiting]]) -> None:
        """One batched rollout for the batch; a batch that fails is served one by one, so a bad
        request (e.g. a T_F the model cannot take) fails alone."""
        t0 = time.perf_counter()
        calls = []
        for robot, w in batch:
            try:
                calls.append((robot, w, self._call(robot, w)))
            except Exception as exc:  # noqa: BLE001 - answered, never left to time out
                log.exception("EFE request of %s failed", robot)
                self.fail(robot, w, exc)
        try:
            results = self.engine.efe_many([c for _, _, c in calls], with_bump=True)
        except Exception:  # noqa: BLE001
            if len(calls) == 1:
                raise
            log.warning("a batch of %d failed; serving them one by one", len(calls))
            for robot, w, _ in calls:
                try:
                    self.serve([(robot, w)])
                except Exception as exc:  # noqa: BLE001 - this one fails alone
                    log.exception("EFE failed")
                    self.fail(robot, w, exc)
            return
        ms = (time.perf_counter() - t0) * 1e3
        for (robot, w, _), (epistemic, extrinsic, bump, *frames) in zip(calls, results,
                                                                         strict=True):
            try:  # e.g. terms that overflowed: that request fails, the others are answered
                reply = protocol.EfeReply(epistemic=epistemic, extrinsic=extrinsic, bump=bump,
                                          world_model=self.model_kind,
                                          belief_step=self.robots[robot].step, infer_ms=ms,
                                          method=self.method_label,
                                          imagined=imagined_strips(*frames) if frames else None)
            except Exception as exc:  # noqa: BLE001
                self.fail(robot, w, exc)
                continue
            self.answer(robot, w, reply)
        log.debug("EFE of %d robots (%d candidates) in %.0f ms", len(calls),
                  sum(len(c.candidates) for _, _, c in calls), ms)


def imagined_strips(frames, quality: int = 85) -> list[protocol.Image]:
    """(n, k, h, w, 3) uint8 imagined frames → one JPEG strip (h, k·w) per candidate."""
    return [protocol.Image.from_array(np.concatenate(list(f), axis=1), "jpeg", quality)
            for f in frames]


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--robot", action="append", default=None,
                        help="robot id to serve (repeatable; default tb4)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    parser.add_argument("--max-batch", type=int, default=MAX_BATCH,
                        help="EFE requests (one per robot) answered by one batched rollout")
    parser.add_argument("--max-rollouts", type=int, default=None,
                        help="candidates x M x N in one batched rollout (default: cuda 1600, "
                             "cpu 64, as measured; 0: no cap)")
    method_cli.add_method_args(parser, "worldmodel")
    transport.add_zenoh_args(parser)


def load_engine(cfg: method.MethodConfig, models: str | Path, device: str = "auto",
                threads: int = 0) -> Engine:
    """The engine the method's world_model section names (bump_preference from its efe)."""
    wm = cfg.world_model
    if wm.bound is not None:
        raise SystemExit(f"method {cfg.name}: world_model.bound {wm.bound!r} is served by "
                         f"'aifnav serve bound', not the world model")
    ckpt = method.checkpoint_dir(models, wm.checkpoint or wm.kind)
    outcome = None if wm.outcome is None else method.checkpoint_dir(models, wm.outcome)
    engine = Engine.load(ckpt, method.checkpoint_dir(models, wm.feature), device, threads,
                         outcome=outcome, bf16=wm.bf16,
                         bump_preference=cfg.efe.bump_preference,
                         epistemic=method.rollout_epistemic(cfg))
    if engine.kind != wm.kind:
        raise SystemExit(f"world_model.kind {wm.kind} but {ckpt} holds a {engine.kind}")
    return engine


def run(args: argparse.Namespace) -> int:
    cfg = method_cli.method_from_args(args)
    engine = load_engine(cfg, args.models, args.device, args.threads)
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        service = WorldModelService(session, engine, args.robot or [protocol.DEFAULT_ROBOT],
                                    engine.kind, max_batch=args.max_batch,
                                    max_rollouts=args.max_rollouts, method_label=cfg.label(),
                                    budget=budget_of(cfg, args.models)).start()
        log.info("method %s: %s", cfg.label(), cfg.model_dump(mode="json"))
        transport.serve_until(stop, [service.thread], [service.progress])
        service.close()
    return 0
