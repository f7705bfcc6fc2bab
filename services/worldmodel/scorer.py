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

As in the world-model service, callbacks only enqueue, one worker owns the bound (and its MuJoCo
rooms), and an EFE query waits until the observation ``min_belief_step`` of its episode has
arrived; the steps of the request's ``prefix`` the robot has already executed are skipped.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time

import numpy as np
import zenoh

from aifnav import protocol, transport
from aifnav.episodes import EpisodeGate
from aifnav.eval.bounds import BOUNDS, Decision, build_bound

log = logging.getLogger("aifnav.bound")

MAX_PENDING = 32  # EFE queries waiting (the selector has one)
WAIT_S = 30.0  # an EFE query waits this long for its observation step
BRIDGE_TIMEOUT_S = 5.0


class BoundService:
    def __init__(self, session: zenoh.Session, bound, robot: str = protocol.DEFAULT_ROBOT,
                 engine=None) -> None:
        """``engine`` (``render``): the world model whose belief follows the observations."""
        if bound.needs_belief and engine is None:
            raise ValueError(f"bound {bound.kind!r} needs a world model engine")
        self.session, self.bound, self.robot, self.engine = session, bound, robot, engine
        self.kind = f"bound-{bound.kind}"
        self.gate = EpisodeGate()  # current None: just started
        self.step = -1  # the last observation step folded in
        self.belief = engine.initial() if engine is not None else None
        self.goal: protocol.Goal | None = None
        self.goal_feature = None
        self.pending: list = []  # (deadline, query, request)
        self.inbox: queue.Queue = queue.Queue()
        self.stop = threading.Event()
        self._load = 0
        self._load_lock = threading.Lock()
        r = robot
        self._decls = [
            session.declare_subscriber(protocol.key_obs(r), self._enqueue("obs")),
            session.declare_subscriber(protocol.key_goal(r), self._enqueue("goal")),
            session.declare_subscriber(protocol.key_episode(r), self._enqueue("episode")),
            session.declare_queryable(protocol.key_efe(r), self._enqueue("efe")),
            session.declare_queryable(protocol.key_goal(r), self._on_goal_query),
            transport.declare_alive(session, r, "worldmodel", self.kind),
        ]
        self.thread = threading.Thread(target=self._work, name="bound", daemon=True)

    def start(self) -> BoundService:
        goal = transport.recover_goal(self.session, self.robot, timeout=0.5)
        if goal is not None:
            self.inbox.put(("goal", goal))
        self.thread.start()
        log.info("bound %s up for robot %s", self.kind, self.robot)
        return self

    def close(self) -> None:
        self.stop.set()
        self.inbox.put(None)
        self.thread.join(timeout=10.0)
        for d in reversed(self._decls):
            d.undeclare()

    def _enqueue(self, what: str):
        def put(item) -> None:
            if what == "efe":
                with self._load_lock:
                    if self._load >= MAX_PENDING:
                        item.reply_err(f"EfeRequest: refused, {self._load} EFE queries already "
                                       f"wait (cap {MAX_PENDING})".encode())
                        return
                    self._load += 1
            self.inbox.put((what, item))
        return put

    def _on_goal_query(self, query: zenoh.Query) -> None:
        goal = self.goal
        if goal is None:
            query.reply_err(b"no goal set")
        else:
            query.reply(query.key_expr, goal.encode())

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
                what, obj = item
                try:
                    getattr(self, f"_on_{what}")(obj)
                except Exception as exc:  # noqa: BLE001 - one bad message must not kill it
                    log.exception("failed to handle %s", what)
                    if what == "efe":
                        self._answer_err(obj, f"EfeRequest: bound failed: {exc}")
            item = obj = None  # hold no query: that would keep its caller's get open
            self._serve_pending()
        if hasattr(self.bound, "close"):
            self.bound.close()

    def _on_obs(self, sample: zenoh.Sample) -> None:
        try:
            obs = protocol.decode(protocol.Observation, transport.payload_bytes(sample))
            image = obs.image.to_array("obs.image") if self.engine is not None else None
        except protocol.ProtocolError as exc:
            log.error("dropped malformed observation: %s", exc)
            return
        seen = self.gate.on_obs(obs.episode)
        if seen == "stale":
            return
        if self.engine is not None:
            if seen == "switched" or obs.step == 0 or obs.step <= self.step:
                self.belief = self.engine.initial()  # new episode, bridge reset, time backwards
            self.belief = self.engine.observe(self.belief, obs.action, image)
        self.step = obs.step

    def _on_goal(self, sample) -> None:
        try:
            goal = (sample if isinstance(sample, protocol.Goal)
                    else protocol.decode(protocol.Goal, transport.payload_bytes(sample)))
            image = goal.image.to_array("goal.image")
        except protocol.ProtocolError as exc:
            log.error("dropped malformed goal: %s", exc)
            return
        if self.engine is not None:
            self.goal_feature = self.engine.feature(image)
        self.goal = goal
        log.info("goal set: %s (truth %s)", goal.name or "(unnamed)", goal.truth)

    def _on_episode(self, sample: zenoh.Sample) -> None:
        try:
            ep = protocol.decode(protocol.Episode, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            log.error("dropped malformed episode message: %s", exc)
            return
        if self.gate.on_episode(ep.episode):
            self.step = -1
            if self.engine is not None:
                self.belief = self.engine.initial()

    def _on_efe(self, query: zenoh.Query) -> None:
        try:
            req = protocol.decode(protocol.EfeRequest, transport.payload_bytes(query))
        except protocol.ProtocolError as exc:
            self._answer_err(query, str(exc))
            return
        self.pending.append((time.monotonic() + WAIT_S, query, req))

    def _answer_err(self, query, why: str) -> None:
        try:
            query.reply_err(why.encode())
            query.drop()
        except Exception:  # noqa: BLE001 - the query may be gone already
            log.exception("could not answer an EFE query")
        finally:
            with self._load_lock:
                self._load -= 1

    def _serve_pending(self) -> None:
        """Answer the queries whose observation step has arrived (at once when just started, as
        the world model does: in lockstep nothing would come until a plan runs)."""
        keep = []
        for deadline, query, req in self.pending:
            if req.episode is not None and req.episode in self.gate.retired:
                # its trial is over: waiting out the deadline would only hold up the next one
                self._answer_err(query, f"EfeRequest.episode: episode {req.episode} is over "
                                        f"(now {self.gate.current})")
                continue
            fresh = self.gate.current is None
            same = req.episode is None or req.episode == self.gate.current
            if not fresh and not (same and self.step >= req.min_belief_step):
                if time.monotonic() < deadline:
                    keep.append((deadline, query, req))
                else:
                    self._answer_err(query, f"EfeRequest.min_belief_step: step "
                                     f"{req.min_belief_step} of episode {req.episode} never "
                                     f"reached (at step {self.step} of {self.gate.current})")
                continue
            t0 = time.perf_counter()
            try:
                terms = self.bound.score(self._decision(req))
                reply = protocol.EfeReply(epistemic=terms.epistemic, extrinsic=terms.extrinsic,
                                          bump=terms.bump,
                                          world_model=self.kind, belief_step=self.step,
                                          infer_ms=(time.perf_counter() - t0) * 1e3)
                query.reply(query.key_expr, reply.encode())
                query.drop()
            except Exception as exc:  # noqa: BLE001 - answered, never left to time out
                log.exception("bound failed")
                self._answer_err(query, f"EfeRequest: bound {self.kind} failed: "
                                        f"{type(exc).__name__}: {str(exc)[:300]}")
                continue
            with self._load_lock:
                self._load -= 1
        self.pending = keep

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
    parser.add_argument("--kind", required=True, choices=list(BOUNDS))
    parser.add_argument("--checkpoint", default=None, help="render: world model checkpoint")
    parser.add_argument("--feature", default=None, help="render: feature encoder f checkpoint")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--seed", type=int, default=0, help="random: mixed into each request's")
    parser.add_argument("--bump", action="store_true",
                        help="render: answer the bump term on the true bumper state too")
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    engine = None
    if args.kind == "render":
        if not (args.checkpoint and args.feature):
            raise SystemExit("--kind render needs --checkpoint and --feature")
        from aifnav.models.worldmodel.engine import Engine

        engine = Engine.load(args.checkpoint, args.feature, args.device, args.threads)
    bound = build_bound(args.kind, engine, args.seed, args.bump)
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        service = BoundService(session, bound, args.robot, engine).start()
        transport.serve_until(stop, [service.thread])
        service.close()
    return 0
