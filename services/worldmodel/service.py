"""``aifnav serve worldmodel``: the belief, the goal, and the EFE terms (paper Section III-E).

Per robot id it keeps the MTRSSM posterior up to date from ``aif/<robot>/obs`` (reset on
``episode`` and on a bridge reset, i.e. step 0), holds the goal feature f(o_g) from
``aif/<robot>/goal``, and answers ``aif/<robot>/worldmodel/efe`` with the per-step epistemic and
extrinsic terms of each candidate and ``infer_ms``.

Zenoh callbacks only enqueue; one worker thread owns the model, so observations are folded in
order and an EFE query that asks for a belief at step ``min_belief_step`` waits (without blocking
anything) until that observation has been folded in. At most ``MAX_PENDING`` EFE queries wait per
robot; more are refused at once with ``reply_err`` naming the cap. The worker survives any
exception: it is logged and answered as ``reply_err`` to the query it came from.

It holds the goal message too and answers it on ``goal`` (beside the selector), and asks for it
when it starts, so a restart of either one loses no goal.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import zenoh

from aifnav import protocol, transport
from aifnav.episodes import EpisodeGate
from aifnav.models.worldmodel.engine import Engine
from aifnav.models.worldmodel.registry import WORLD_MODELS

log = logging.getLogger("aifnav.worldmodel")


@dataclass
class RobotState:
    belief: object = None  # aifnav.models.worldmodel.belief.Belief, batch 1
    step: int = -1
    gate: EpisodeGate = field(default_factory=EpisodeGate)  # current None: just started
    goal_feature: object = None  # (D,) tensor
    goal_name: str = ""
    goal: object = None  # the protocol.Goal it came from (answered on ``goal``)
    pending: list = field(default_factory=list)  # (deadline, query, request, goal image)


MAX_PENDING = 32  # EFE queries waiting per robot (the selector has one, CEM one at a time)


class WorldModelService:
    def __init__(self, session: zenoh.Session, engine, robots: list[str], kind: str) -> None:
        self.session = session
        self.engine = engine
        self.kind = kind
        self.robots = {r: RobotState(belief=engine.initial()) for r in robots}
        self.inbox: queue.Queue = queue.Queue()
        self._load_lock = threading.Lock()
        self._efe_load = dict.fromkeys(robots, 0)  # EFE queries queued or pending, per robot
        self.stop = threading.Event()
        self._decls = []
        for r in robots:
            self._decls += [
                session.declare_subscriber(protocol.key_obs(r), self._enqueue("obs", r)),
                session.declare_subscriber(protocol.key_goal(r), self._enqueue("goal", r)),
                session.declare_subscriber(protocol.key_episode(r), self._enqueue("episode", r)),
                session.declare_queryable(protocol.key_efe(r), self._enqueue("efe", r)),
                session.declare_queryable(protocol.key_goal(r), self._goal_query(r)),
                transport.declare_alive(session, r, "worldmodel", kind),
            ]
        self.thread = threading.Thread(target=self._work, name="worldmodel", daemon=True)

    def start(self) -> WorldModelService:
        for r in self.robots:  # a restarted world model takes the goal from who holds it
            goal = transport.recover_goal(self.session, r, timeout=0.5)
            if goal is not None:
                self.inbox.put(("goal", r, goal))
        self.thread.start()
        log.info("world model %s up for robots %s on %s", self.kind, list(self.robots),
                 self.engine.device)
        return self

    def close(self) -> None:
        self.stop.set()
        self.inbox.put(None)
        self.thread.join(timeout=10.0)
        for d in reversed(self._decls):
            d.undeclare()

    def _enqueue(self, what: str, robot: str):
        def put(item) -> None:
            if what == "efe":
                with self._load_lock:
                    load = self._efe_load[robot]
                    if load >= MAX_PENDING:
                        item.reply_err(f"EfeRequest: refused, {load} EFE queries already wait "
                                       f"for robot {robot} (cap {MAX_PENDING})".encode())
                        return
                    self._efe_load[robot] = load + 1
            self.inbox.put((what, robot, item))
        return put

    def _goal_query(self, robot: str):
        def answer(query: zenoh.Query) -> None:
            goal = self.robots[robot].goal
            if goal is None:
                query.reply_err(b"no goal set")
            else:
                query.reply(query.key_expr, goal.encode())
        return answer

    def _done_efe(self, robot: str) -> None:
        with self._load_lock:
            self._efe_load[robot] -= 1

    # ------------------------------------------------------------------ worker

    def _work(self) -> None:
        while not self.stop.is_set():
            try:
                item = self.inbox.get(timeout=0.1)
            except queue.Empty:
                item = ()
            if item is None:
                break
            if item:
                self._handle(*item)
            item = None  # not holding on to a query: that would keep its caller's get open
            for robot, state in self.robots.items():
                try:
                    self._serve_pending(robot, state)
                except Exception:  # noqa: BLE001 - _serve_pending answers each query itself
                    log.exception("serving pending EFE queries failed")

    def _handle(self, what: str, robot: str, obj) -> None:
        try:
            getattr(self, f"_on_{what}")(self.robots[robot], obj)
        except Exception as exc:  # noqa: BLE001 - one bad message must not kill the service
            log.exception("failed to handle %s for %s", what, robot)
            if what == "efe":
                self._fail(robot, obj, exc)

    def _fail(self, robot: str, query, exc: Exception) -> None:
        """Answer ``query`` with the exception that befell it (it must not simply time out)."""
        self._refuse(robot, query, f"EfeRequest: world model failed: {type(exc).__name__}: "
                                   f"{str(exc)[:300]}")

    def _refuse(self, robot: str, query, why: str) -> None:
        try:
            query.reply_err(why.encode())
            query.drop()
        except Exception:  # noqa: BLE001 - the query may be gone already
            log.exception("could not answer an EFE query")
        finally:
            self._done_efe(robot)

    def _on_obs(self, state: RobotState, sample: zenoh.Sample) -> None:
        try:
            obs = protocol.decode(protocol.Observation, transport.payload_bytes(sample))
            image = obs.image.to_array("obs.image")
        except protocol.ProtocolError as exc:
            log.error("dropped malformed observation: %s", exc)
            return
        seen = state.gate.on_obs(obs.episode)
        if seen == "stale":
            return
        if seen == "switched" or obs.step == 0 or obs.step <= state.step:
            # a new episode, a bridge reset, or time going backwards: start from the prior
            state.belief = self.engine.initial()
        elif obs.step != state.step + 1:
            log.warning("observation gap: step %d after %d", obs.step, state.step)
        state.belief = self.engine.observe(state.belief, obs.action, image)
        state.step = obs.step

    def _on_goal(self, state: RobotState, sample) -> None:
        try:
            goal = (sample if isinstance(sample, protocol.Goal)
                    else protocol.decode(protocol.Goal, transport.payload_bytes(sample)))
            image = goal.image.to_array("goal.image")
        except protocol.ProtocolError as exc:
            log.error("dropped malformed goal: %s", exc)
            return
        state.goal_feature, state.goal_name = self.engine.feature(image), goal.name
        state.goal = goal
        log.info("goal set: %s", goal.name or "(unnamed)")

    def _on_episode(self, state: RobotState, sample: zenoh.Sample) -> None:
        try:
            ep = protocol.decode(protocol.Episode, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            log.error("dropped malformed episode message: %s", exc)
            return
        if state.gate.on_episode(ep.episode):
            state.belief, state.step = self.engine.initial(), -1

    def _on_efe(self, state: RobotState, query: zenoh.Query) -> None:
        robot = next(r for r, s in self.robots.items() if s is state)
        try:
            req = protocol.decode(protocol.EfeRequest, transport.payload_bytes(query))
            goal = None if req.goal is None else req.goal.to_array("goal.image")
        except protocol.ProtocolError as exc:
            self._refuse(robot, query, str(exc))
            return
        if goal is None and state.goal_feature is None:
            self._refuse(robot, query, "EfeRequest.goal: none given and no goal set on this robot")
            return
        state.pending.append((time.monotonic() + 30.0, query, req, goal))

    def _serve_pending(self, robot: str, state: RobotState) -> None:
        """Answer the queries whose belief is ready.

        A query waits until the belief holds its episode's observation ``min_belief_step``; the
        episode message or that observation may still be in flight. A service that has just
        started (episode unknown) answers at once from the prior: in lockstep no observation
        would come until a plan runs, and the next observations then fold into the belief.
        """
        keep = []
        for deadline, query, req, goal in state.pending:
            fresh = state.gate.current is None
            same = req.episode is None or req.episode == state.gate.current
            if not fresh and not (same and state.step >= req.min_belief_step):
                if time.monotonic() < deadline:
                    keep.append((deadline, query, req, goal))
                else:
                    self._refuse(robot, query, f"EfeRequest.min_belief_step: step "
                                 f"{req.min_belief_step} of episode {req.episode} never reached "
                                 f"(belief at step {state.step} of episode {state.gate.current})")
                continue
            t0 = time.perf_counter()
            try:
                goal_feature = state.goal_feature if goal is None else self.engine.feature(goal)
                prefix = req.prefix
                if prefix is not None:  # the belief may already hold some of its steps
                    prefix = prefix[max(0, state.step - req.min_belief_step):]
                epistemic, extrinsic, bump = self.engine.efe(
                    state.belief, req.candidates, goal_feature, req.M, req.N, req.seed, prefix,
                    with_bump=True)
                reply = protocol.EfeReply(epistemic=epistemic, extrinsic=extrinsic, bump=bump,
                                          world_model=self.kind, belief_step=state.step,
                                          infer_ms=(time.perf_counter() - t0) * 1e3)
                query.reply(query.key_expr, reply.encode())
                # finalize now: a reference left in a traceback or a loop variable would hold the
                # caller's get open until its timeout
                query.drop()
            except Exception as exc:  # noqa: BLE001 - e.g. a T_F the model cannot take
                log.exception("EFE failed")
                self._fail(robot, query, exc)
                continue
            self._done_efe(robot)
            log.debug("EFE of %d candidates × %d × %d in %.0f ms", len(req.candidates), req.M,
                      req.N, reply.infer_ms)
        state.pending = keep


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default="mtrssm", choices=list(WORLD_MODELS))
    parser.add_argument("--checkpoint", required=True, help="world model checkpoint directory")
    parser.add_argument("--feature", required=True, help="feature encoder f checkpoint directory")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--robot", action="append", default=None,
                        help="robot id to serve (repeatable; default tb4)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    engine = Engine.load(args.checkpoint, args.feature, args.device, args.threads)
    if engine.kind != args.model:
        raise SystemExit(f"--model {args.model} but {args.checkpoint} holds a {engine.kind}")
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        service = WorldModelService(session, engine, args.robot or [protocol.DEFAULT_ROBOT],
                                    engine.kind).start()
        transport.serve_until(stop, [service.thread])
        service.close()
    return 0

