"""``aifnav serve bridge``: plans in, observations out, and a robot that stops by itself.

Keys (DESIGN §3): subscribes ``plan``, ``episode`` and ``selector/heartbeat``; publishes ``obs``
once per model step (ros2: and ``tf``, the robot's own /tf and /tf_static); answers
``bridge/state`` and, in sim, ``bridge/reset``; holds ``alive/bridge/<backend>``; watches
``alive/**`` and drops the plan when the selector, the policy or the world model vanishes.

Plans are played by id; each observation carries the id of the plan whose step ended with it
('' while the robot stood idle) and whether the clock is lockstep. A plan whose ``after`` names the
plan playing (the selector planned it while that one ran) is queued and starts where that plan
ends; any other plan replaces the one playing at once (``player.py``).

Safety (DESIGN §4): the command sent is always "the plan step due now, else zero". Anything that
goes wrong upstream (plan ends, malformed plan, a producer gone, new episode) makes no step due, so
the next control tick (≤ 1/control_hz s, default 50 ms) commands zero — well inside 0.5 s. The
dead-man: a step is due only while the selector's heartbeat (or a plan) came less than
``lease_s`` (0.3 s) ago, so a selector, router or link that dies, freezes or is cut stops the robot
within 0.35 s whatever else failed; in lockstep a lapsed lease freezes time instead (the robot is
at zero either way) and the plan goes on when the heartbeat is back, so evaluation stays exact.
The heartbeat vouches for one plan (issue 23): it names the selector's last plan, and a plan it
does not name (nor the plan queued behind it) is dropped at the first heartbeat made after it, or
refused when it arrives (``player.py``), so a plan nobody sent stops within a heartbeat or two.

The collision monitor (``monitor.py``, issue 22) is the last line: every command, at every
control tick (ros2) or model step (sim), passes through it against the latest scan; a step that
would bring the scan into the stop zone keeps only its rotation and drops the rest of its plan,
and the next observation says why (``Observation.monitor``; ``BridgeState.monitor*``). It needs
nothing upstream, so it works when every other service is gone. On by default for a real robot;
off in the sim (``--monitor`` turns it on): with it the default method lost ~28 points of success
in the twin (results/nav/range: stopped short of obstacles, without the reflex's back-off, its
plans were cut again and again), so the twin's evaluations measure both and say which.

The robot's own topics (cmd_vel out; camera, odometry, hazards, scan in) may travel on a second
session straight to the robot's ``zenoh-bridge-ros2dds`` (``--robot-config``), so that the stop
command reaches the robot even when the aifnav router or the link to the GPU host is what failed.

Kidnap (issue 25): a robot lifted off the floor (the Create 3's ``/kidnap_status``; in the sim,
``bridge/kidnap``) is stopped at once: its plan is dropped, no plan is played while it is in the
air, and its observations say ``kidnapped``, so the selector plans nothing. When it is put down,
wherever that is, what the belief held of where it is no longer holds: the bridge, whose the
episode is, starts a new one and announces it on ``episode``, so the world model and the selector
begin afresh and planning resumes. Every observation carries the base's battery and dock status
too (``Observation.battery``, ``.dock``); the selector refuses new goals on a low charge.

Recovery: a bridge that has not been told an episode since it started (nor heard a heartbeat of
its own) adopts the one the selector's heartbeat names, so a restarted bridge rejoins the running
episode by itself. Once told, the episode is the bridge's (issue 23): the selector follows the
bridge's observations, and when its heartbeat names another episode for
``presets.EPISODE_REANNOUNCE_S`` while this bridge's stream stands still (lockstep: time is
frozen), the bridge sends its latest observation again, ``presets.EPISODE_CONFIRM`` times, which
brings back a selector that observations led away.
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
import zenoh
from pydantic import BaseModel, Field

from aifnav import presets, protocol, sdnotify, transport
from aifnav.episodes import EpisodeGate
from aifnav.sim.patterns import PATTERNS
from aifnav.sim.room import CONTACT_MODELS, DEFAULT_CONTACT
from services.robot_bridge import ros_link
from services.robot_bridge.backend import Backend, SteppedBackend, StreamingBackend
from services.robot_bridge.frame import Frame
from services.robot_bridge.monitor import PASS, STOP, CollisionMonitor
from services.robot_bridge.player import PlanPlayer
from services.robot_bridge.ros2 import Ros2Backend
from services.robot_bridge.sim import SimBackend

log = logging.getLogger("aifnav.bridge")


class BridgeConfig(BaseModel):
    robot: str = protocol.DEFAULT_ROBOT
    backend: str = "sim"
    lockstep: bool = True  # sim: time frozen while no plan runs (evaluation default)
    dt: float = presets.DT
    control_hz: float = Field(default=20.0, ge=10.0)  # cmd_vel rate while a plan runs (ros2)
    zero_hold_s: float = 1.0  # keep sending zero this long after a plan ends, then go quiet
    lease_s: float | None = presets.PLAN_LEASE_S  # the dead-man: heartbeat age that stops it
    encoding: str = "jpeg"
    jpeg_quality: int = 90
    # ros2 backend
    ros_transport: Literal["ros2dds", "rmw_zenoh"] = "ros2dds"
    domain_id: int = Field(default=0, ge=0, le=232)  # ROS_DOMAIN_ID (rmw_zenoh keys)
    namespace: str = ""
    image_topic: str = protocol.ROS_IMAGE
    compressed: bool = False
    stamped: bool = False  # the velocity type to start with; the robot's subscriber's wins
    cmd_topic: str = protocol.ROS_CMD_VEL  # e.g. cmd_vel_stamped, or a twist_mux input
    distro: str = "humble"
    # the robot's /tf_static is re-sent on aif/<robot>/tf this often (presets says why)
    tf_static_every_s: float = Field(default=presets.TF_STATIC_EVERY_S, gt=0.0)
    # sim backend
    variant: str = "main"
    seed: int = 0
    contact: str = DEFAULT_CONTACT  # the room's contact model (aifnav.sim.room.CONTACT_MODELS)
    lidar: bool = True  # sim: every observation carries the simulated RPLIDAR's scan
    ir: bool = True  # sim: ... and the Create 3's IR obstacle readings (aifnav/sim/ir.py)
    # the collision monitor (monitor.py); None: on for a real robot (a streaming backend), off
    # in the sim (the module's docstring says why)
    monitor: bool | None = None



def _answered(query: zenoh.Query, request: str, what: str, move):
    """``move()``'s frame (a sim reset or kidnap), or None once the error is the reply: a bad
    pose names the request's field, anything else says what failed; never left unanswered."""
    try:
        return move()
    except (ValueError, KeyError) as exc:
        query.reply_err(f"{request}.pose: {exc}".encode())
    except Exception as exc:  # noqa: BLE001 - answer, never leave the caller waiting
        log.exception("%s failed", what)
        query.reply_err(f"{request}: {what} failed: {type(exc).__name__}: {exc}".encode())
    return None

class Bridge:
    """The bridge's Zenoh wiring around a :class:`~services.robot_bridge.backend.Backend`."""

    def __init__(self, session: zenoh.Session, backend: Backend, cfg: BridgeConfig,
                 robot_session: zenoh.Session | None = None) -> None:
        """``robot_session``: where the robot's topics are (default: ``session``)."""
        self.session = session
        robot = robot_session or session
        self.backend = backend
        self.cfg = cfg
        # lockstep: the bridge's clock stands still while no plan runs (sim evaluation)
        self.lockstep = isinstance(backend, SteppedBackend) and cfg.lockstep
        self.player = PlanPlayer(cfg.lease_s, lockstep=self.lockstep)
        on = cfg.monitor if cfg.monitor is not None else isinstance(backend, StreamingBackend)
        if on and isinstance(backend, SteppedBackend) and not getattr(backend, "lidar", True):
            raise ValueError("monitor needs the sim's lidar: got monitor=True with lidar off")
        self.monitor = CollisionMonitor() if on else None
        self.monitor_note = ""  # the last verdict that changed a command, this episode
        self.monitor_stops = self.monitor_slows = 0
        # plans dropped with the robot stopped while nothing was asked to stop it: a producer's
        # presence token lost, a heartbeat naming another plan (the dead-man's lapses are the
        # player's); benchmarks/load.py counts them under load as spurious safety stops
        self.stops: collections.Counter[str] = collections.Counter()
        self._note = ""  # the verdict the next observation reports ('' none since the last)
        self.stop = threading.Event()
        self.episode = 0
        self.seed: int | None = None  # the trial's, from the reset that began the episode
        self.fresh = True  # no episode told nor shared since start: adopt the selector's
        self.gate = EpisodeGate(0)
        self._obs_bytes = b""  # the latest observation as sent, and when (monotonic)
        self._obs_at = float("-inf")
        self._apart_since: float | None = None  # the selector's heartbeat in another episode
        self._announced = float("-inf")
        self.producers = protocol.Presence(PRODUCERS)
        self.step = 0
        self.last_cmd = (0.0, 0.0)
        self.last_frame: Frame | None = None
        self.path: list[tuple[int, float, float, float]] = []  # sim ground truth this episode
        self.events: list[tuple[int, int]] = []  # per row of path: (contact onset, pressed)
        # the last plans that end at their first contact onset (Plan.stop_on_bump)
        self._stop_on_bump: collections.deque[str] = collections.deque(maxlen=4)
        self._pressed_seen = 0
        self._sim_lock = threading.Lock()  # one writer of the simulated room at a time
        self.kidnapped = False  # lifted: no plan plays, observations say so
        self.kidnaps = 0  # put down since start (each began an episode)
        self._kidnap_lock = threading.Lock()  # one lift or put-down handled at a time
        self._plan_event = threading.Event()
        self._decls: list = []
        self._threads: list[threading.Thread] = []
        self.progress: list[sdnotify.Progress] = []  # one per loop (start)
        r = cfg.robot
        # Every observation must reach the belief (lockstep evaluation depends on it), so the
        # stream blocks rather than drops under congestion; at 5 Hz that never stalls the robot.
        self.pub_obs = session.declare_publisher(
            protocol.key_obs(r), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        # the bridge's own episodes (a put-down after a kidnap): every service must switch
        self.pub_episode = session.declare_publisher(
            protocol.key_episode(r), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        self._decls += [
            self.pub_obs,
            self.pub_episode,
            session.declare_subscriber(protocol.key_plan(r), self._on_plan),
            session.declare_subscriber(protocol.key_episode(r), self._on_episode),
            session.declare_subscriber(protocol.key_heartbeat(r), self._on_heartbeat),
            session.declare_queryable(protocol.key_bridge_state(r), self._on_state),
            session.liveliness().declare_subscriber(
                protocol.key_alive_any(r), self._on_liveliness, history=True),
        ]
        self.pub_cmd = None  # the robot's cmd_vel: streaming backends only
        self.pub_tf = None  # the robot's transform tree: the ros2 backend only
        self._static_sent = float("-inf")  # monotonic: when /tf_static last went out
        if isinstance(backend, SteppedBackend):  # the bridge drives the clock and can teleport
            self._decls += [
                session.declare_queryable(protocol.key_bridge_reset(r), self._on_reset),
                session.declare_queryable(protocol.key_bridge_kidnap(r), self._on_kidnap)]
            loop = self._lockstep_loop if cfg.lockstep else self._realtime_loop
            self._loops = [loop]
        elif isinstance(backend, StreamingBackend):  # the robot's own clock; topics in, cmd out
            handlers = {topic: self._ros_handler(handler, topic)
                        for topic, handler in backend.subscriptions().items()}
            # on the robot's own session, so a stop reaches it when the router or link failed
            self.pub_cmd = ros_link.open_link(robot, backend, handlers, cfg.ros_transport,
                                              cfg.namespace, cfg.domain_id, cfg.cmd_topic)
            self._decls.append(self.pub_cmd)
            # the robot's own /tf and /tf_static, relayed from the obs loop (_relay_tf)
            self.pub_tf = session.declare_publisher(protocol.key_tf(r),
                                                    reliability=zenoh.Reliability.RELIABLE)
            self._decls.append(self.pub_tf)
            self._loops = [self._control_loop, self._obs_loop]
        else:
            raise TypeError(f"backend must be a SteppedBackend or a StreamingBackend, got "
                            f"{type(backend).__name__}")
        self._decls.append(transport.declare_alive(session, r, "bridge", backend.name))

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> Bridge:
        if isinstance(self.backend, SteppedBackend):  # its time is ours: publish step 0 now
            with self._sim_lock:
                self._publish(self.backend.frame(), (0.0, 0.0))
        # each loop's sign of progress for systemd's watchdog (aifnav.sdnotify, serve_until)
        self.progress = [sdnotify.Progress(loop.__name__.strip("_"), LOOP_STALL_S.get(
            loop.__name__, PUBLISH_STALL_S)) for loop in self._loops]
        self._threads = [threading.Thread(target=self._guarded, args=(loop, progress),
                                          name=progress.name, daemon=True)
                         for loop, progress in zip(self._loops, self.progress, strict=True)]
        for t in self._threads:
            t.start()
        log.info("bridge up: robot=%s backend=%s lockstep=%s", self.cfg.robot,
                 self.backend.name, self.cfg.lockstep)
        return self

    def close(self) -> None:
        self.stop.set()
        self.player.abort()
        self._plan_event.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self.pub_cmd is not None:
            self.pub_cmd.send(0.0, 0.0)
        for d in reversed(self._decls):
            d.undeclare()
        self._decls.clear()

    # ------------------------------------------------------------------ inputs

    def _on_plan(self, sample: zenoh.Sample) -> None:
        try:
            plan = protocol.decode(protocol.Plan, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            dropped = self.player.abort()
            log.error("dropped malformed plan (robot stopped%s): %s",
                      f", aborted {dropped}" if dropped else "", exc)
            return
        if plan.episode != self.episode:
            log.warning("dropped plan %s of episode %d (current %d)", plan.plan_id,
                        plan.episode, self.episode)
            return
        if self.kidnapped:  # the loops play nothing in the air either: this keeps it unloaded
            log.warning("refused plan %s: the robot is lifted (kidnapped)", plan.plan_id)
            return
        start = time.monotonic()
        queued = self.player.load(plan.plan_id, plan.actions, plan.dt, start, plan.after,
                                  plan.stamp)
        if queued is None:
            log.warning("refused plan %s: the selector's heartbeat, made after it, names %r",
                        plan.plan_id, self.player.named)
            return
        if plan.stop_on_bump:
            self._stop_on_bump.append(plan.plan_id)
        self._plan_event.set()
        log.debug("plan %s: %d steps%s", plan.plan_id, len(plan.actions),
                  f", queued after {plan.after}" if queued else "")

    def _on_episode(self, sample: zenoh.Sample) -> None:
        try:
            ep = protocol.decode(protocol.Episode, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            self.player.abort()
            log.error("dropped malformed episode message (robot stopped): %s", exc)
            return
        self.fresh = False
        if not self.gate.on_episode(ep.episode):
            return  # already in it (a reset for it arrived first)
        self.player.abort()
        with self._sim_lock:
            self.episode, self.step, self.seed = ep.episode, 0, None
            self._clear_monitor()
        log.info("episode %d", ep.episode)

    def _clear_monitor(self) -> None:
        self.monitor_note, self._note = "", ""
        self.monitor_stops = self.monitor_slows = 0

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        try:
            hb = protocol.decode(protocol.Heartbeat, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            log.error("dropped malformed heartbeat: %s", exc)
            return
        now = time.monotonic()
        if hb.episode != self.episode:
            if self.fresh and hb.episode not in self.gate.retired:
                self._adopt(hb.episode)
            else:
                self._apart(hb.episode, now)
            return
        self._apart_since = None
        self.fresh = False  # in the selector's episode: joined (no adopting another from now)
        dropped = self.player.renew(now, hb.plan_id, hb.stamp)
        if dropped:
            self.stops["disowned"] += 1
            log.warning("plan %s dropped (robot stopped): the selector's heartbeat names %r",
                        dropped, hb.plan_id)

    def _vouched(self) -> None:
        """A loop's tick: drop a plan the heartbeat disowns once its wait ran out."""
        dropped = self.player.check(time.monotonic())
        if dropped:
            self.stops["disowned"] += 1
            log.warning("plan %s dropped (robot stopped): the selector's heartbeat names %r",
                        dropped, self.player.named)

    def _apart(self, episode: int, now: float) -> None:
        """The selector is in ``episode``, not this bridge's: in real time the stream says the
        bridge's episode every step (the selector follows it after EPISODE_CONFIRM); where the
        stream stands still, the latest observation is sent again."""
        if self._apart_since is None:
            self._apart_since = now  # for a moment at every episode message: not yet a fault
            log.info("the selector's heartbeat names episode %d; this bridge is in %d",
                     episode, self.episode)
        if (self.stop.is_set() or now - self._apart_since < presets.EPISODE_REANNOUNCE_S
                or now - self._announced < presets.EPISODE_REANNOUNCE_S
                or now - self._obs_at < 2 * self.cfg.dt or not self._obs_bytes):
            return
        self._announced = now
        for _ in range(presets.EPISODE_CONFIRM):
            self.pub_obs.put(self._obs_bytes)
        log.warning("episode %d re-announced: the latest observation sent again", self.episode)

    def _adopt(self, episode: int) -> None:
        """A restarted bridge rejoins the episode the selector is in (no person in the loop)."""
        self.fresh = False
        self.player.abort()
        self.gate.on_episode(episode)
        with self._sim_lock:
            self.episode, self.step, self.seed = episode, 0, None
            if isinstance(self.backend, SteppedBackend) and self.cfg.lockstep:
                self._publish(self.backend.frame(), (0.0, 0.0))  # time is frozen: say where
        log.warning("rejoined episode %d (the selector's heartbeat)", episode)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        change = self.producers.update(str(sample.key_expr),
                                       sample.kind == zenoh.SampleKind.PUT)
        if change is not None and change[1]:
            dropped = self.player.abort()
            self.stops["gone"] += 1
            log.warning("%s gone: robot stopped%s", sample.key_expr,
                        f" (aborted plan {dropped})" if dropped else "")

    def _on_state(self, query: zenoh.Query) -> None:
        payload = transport.payload_bytes(query)
        req = protocol.BridgeStateRequest()
        if payload:
            try:
                req = protocol.decode(protocol.BridgeStateRequest, payload)
            except protocol.ProtocolError as exc:
                query.reply_err(str(exc).encode())
                return
        path = events = None
        if req.since_step >= 0:
            with self._sim_lock:
                keep = [i for i, r in enumerate(self.path) if r[0] >= req.since_step]
                rows = [self.path[i] for i in keep]
                marks = [self.events[i] for i in keep]
            path = np.asarray(rows, np.float32).reshape(-1, 4)
            events = np.asarray(marks, np.uint8).reshape(-1, 2)
        pose = self.last_frame.pose if self.last_frame else None
        odom = self.last_frame.odom if self.last_frame else None
        state = protocol.BridgeState(
            backend=self.backend.name, step=self.step, collisions=self.backend.collisions,
            pressed=getattr(self.backend, "pressed", 0),  # the sim's; ros2 counts onsets only
            plan_active=self.player.active, plan_id=self.player.plan_id,
            pose=protocol.Pose2D(x=pose[0], y=pose[1], yaw=pose[2]) if pose else None,
            odom=protocol.Pose2D(x=odom[0], y=odom[1], yaw=odom[2]) if odom else None,
            last_cmd=self.last_cmd, episode=self.episode, path=path, events=events,
            monitor=self.monitor_note, monitor_stops=self.monitor_stops,
            monitor_slows=self.monitor_slows, kidnapped=self.kidnapped, kidnaps=self.kidnaps,
            safety_stops={**self.stops, "lapsed": self.player.lapsed},
            stamp=time.time(), **self._power())
        query.reply(query.key_expr, state.encode())

    def _on_reset(self, query: zenoh.Query) -> None:
        try:
            req = protocol.decode(protocol.BridgeResetRequest, transport.payload_bytes(query))
        except protocol.ProtocolError as exc:
            query.reply_err(str(exc).encode())
            return
        self.player.abort()
        with self._sim_lock:
            frame = _answered(query, "BridgeResetRequest", "reset", lambda: self.backend.reset(
                (req.pose.x, req.pose.y, req.pose.yaw), req.obstacles, req.seed))
            if frame is None:
                return
            self.gate.on_episode(req.episode)
            self.fresh = False
            self.episode, self.step, self.seed = req.episode, 0, req.seed
            self._clear_monitor()
            obs = self._publish(frame, (0.0, 0.0))
        query.reply(query.key_expr, obs.encode())

    def _on_kidnap(self, query: zenoh.Query) -> None:
        """Sim only: lift the robot where it stands (one observation says so: in lockstep no
        other would), carry it to the request's pose, put it down in a new episode; the reply
        is that episode's first observation."""
        try:
            req = protocol.decode(protocol.BridgeKidnapRequest, transport.payload_bytes(query))
        except protocol.ProtocolError as exc:
            query.reply_err(str(exc).encode())
            return
        self.player.abort()  # as a reset: the plan was made for where the robot was
        with self._sim_lock:
            lifted = self.backend.frame()  # the view where it was lifted
            frame = _answered(query, "BridgeKidnapRequest", "kidnap", lambda: self.backend.kidnap(
                (req.pose.x, req.pose.y, req.pose.yaw)))
            if frame is None:
                return
            self.kidnapped = True
            self.step += 1  # a step in the air, standing still
            self._publish(lifted, (0.0, 0.0))
            self.kidnapped = False
            self._put_down()
            obs = self._publish(frame, (0.0, 0.0))
        query.reply(query.key_expr, obs.encode())

    def _follow_kidnap(self) -> None:
        """After each sample from the robot: act on a change of its kidnap status."""
        lifted = bool(getattr(self.backend, "kidnapped", False))
        with self._kidnap_lock:
            if lifted == self.kidnapped:
                return
            self.kidnapped = lifted
            if lifted:
                dropped = self.player.abort()
                log.warning("robot lifted (kidnapped): stopped%s; no plan until it is put down",
                            f", plan {dropped} dropped" if dropped else "")
                return
            with self._sim_lock:
                self._put_down()

    def _put_down(self) -> None:
        """The robot is back on the floor, anywhere: the belief of the episode left says where
        it was, so the bridge, whose the episode is (issue 23), starts a new one and announces
        it; the world model and the selector begin afresh (caller holds the sim lock).

        Its id is the time in ms (~1.7e12): above the ids people and ``eval nav`` choose
        (seconds, < 2**31), so it is never one a service has left, nor one a user will start
        later. The trial's seed stays: a kidnapped trial run again draws the same."""
        episode = max(time.time_ns() // 1_000_000, self.episode + 1)
        self.player.abort()
        self.fresh = False
        self.gate.on_episode(episode)
        self.episode, self.step = episode, 0
        self._clear_monitor()
        self.kidnaps += 1
        self.pub_episode.put(protocol.Episode(episode=episode, stamp=time.time()).encode())
        log.warning("robot put down after a kidnap: episode %d (belief and plans start afresh)",
                    episode)

    def _power(self) -> dict:
        """The base's battery and dock status where it reports them (ros2), else None (sim)."""
        return {"battery": getattr(self.backend, "battery", None),
                "dock": getattr(self.backend, "dock", None)}

    def _ros_handler(self, handler, what: str):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                handler(transport.payload_bytes(sample))
            except protocol.ProtocolError as exc:
                # logged before it is counted: whoever waits on the count finds the reason
                log.error("dropped malformed %s from the robot: %s", what, exc)
                self.backend.errors += 1
                return
            self._follow_kidnap()
        return on_sample

    # ------------------------------------------------------------------ outputs

    def _publish(self, frame: Frame, action: tuple[float, float],
                 plan_id: str = "") -> protocol.Observation:
        """Publish one observation; ``action`` is what was executed during the step ending here,
        ``plan_id`` the plan it was a step of ('' when none was: the robot stood idle). The
        selector dates a plan's start from the first observation carrying its id."""
        self.last_frame = frame
        if frame.pose is not None:
            if self.step == 0:
                self.path.clear()
                self.events.clear()
                self._pressed_seen = getattr(self.backend, "pressed", 0)
            pressed = getattr(self.backend, "pressed", 0)
            self.path.append((self.step, *frame.pose))
            self.events.append((int(frame.collision), int(pressed > self._pressed_seen)))
            self._pressed_seen = pressed
        obs = protocol.Observation(
            robot=self.cfg.robot, episode=self.episode, step=self.step, stamp=frame.stamp,
            image=protocol.Image.from_array(frame.image, self.cfg.encoding, self.cfg.jpeg_quality),
            odom=protocol.Pose2D(x=frame.odom[0], y=frame.odom[1], yaw=frame.odom[2]),
            action=action, collision=frame.collision, plan_id=plan_id, lockstep=self.lockstep,
            seed=self.seed, scan=frame.scan, proximity=frame.proximity, monitor=self._note,
            kidnapped=self.kidnapped,
            **self._power())
        self._note = ""
        self._obs_bytes = obs.encode()
        self.pub_obs.put(self._obs_bytes)
        self._obs_at = time.monotonic()
        if frame.collision and plan_id and plan_id in self._stop_on_bump:
            self.player.abort()  # its queue too: planned from where this plan would have ended
            log.info("plan %s ended at a contact onset (stop_on_bump)", plan_id)
        return obs

    def _advance(self, cmd: tuple[float, float], dt: float, plan_id: str) -> None:
        with self._sim_lock:
            # the sim's scan and IR readings came with the frame that ended the last step:
            # never stale
            last = self.last_frame
            cmd = self._monitored(cmd, plan_id, last.scan if last else None, 0.0,
                                  last.proximity if last else None, 0.0)
            self.last_cmd = cmd
            frame = self.backend.step(cmd[0], cmd[1], dt)
            self.step += 1
            self._publish(frame, cmd, plan_id)

    def _monitored(self, cmd: tuple[float, float], plan_id: str, scan: protocol.Scan | None,
                   age: float, ir: protocol.Proximity | None = None,
                   ir_age: float = float("inf")) -> tuple[float, float]:
        """``cmd`` through the collision monitor (unchanged when it is off); a stop drops the
        plan (and its queue): the rest was planned for a motion the robot will not make."""
        if self.monitor is None:
            return cmd
        verdict = self.monitor.check(cmd, scan, age, ir, ir_age)
        if verdict.action == PASS:
            return cmd
        if verdict.action == STOP:
            self.monitor_stops += 1
            dropped = self.player.abort() if plan_id else ""
            if dropped:
                log.warning("plan %s cut: %s", dropped, verdict.reason)
        else:
            self.monitor_slows += 1
        if not self._note.startswith("stop"):  # the worst since the last observation
            self._note = verdict.reason
        self.monitor_note = verdict.reason
        return verdict.cmd

    # ------------------------------------------------------------------ loops

    def _guarded(self, loop, progress: sdnotify.Progress) -> None:
        """Run ``loop`` until stop; an exception is logged, the plan dropped (robot at zero) and
        the loop started again, so no failure leaves the robot without its watchdog. The loop
        ticks ``progress`` every turn: stuck, it stops systemd's watchdog pings."""
        while not self.stop.is_set():
            try:
                loop(progress)
            except Exception:  # noqa: BLE001 - the control loop must outlive any one failure
                if self.stop.is_set():
                    return
                self.player.abort()
                log.exception("%s failed (robot stopped); restarting it", loop.__name__)
                self.stop.wait(0.05)

    def _lockstep_loop(self, progress: sdnotify.Progress) -> None:
        """Sim time moves only while a plan runs, one model step per plan step, as fast as the
        machine allows; results then do not depend on how fast planning is."""
        while not self.stop.is_set():
            progress.tick()
            self._plan_event.wait(0.1)
            self._plan_event.clear()
            k, current = 0, self.player.plan_id
            while not self.stop.is_set():
                progress.tick()
                self._vouched()
                pid = self.player.plan_id
                if pid != current:  # replaced or aborted mid-plan
                    if not pid:
                        break
                    k, current = 0, pid
                if not self.player.leased(time.monotonic()):
                    self.last_cmd = (0.0, 0.0)
                    self.stop.wait(0.01)  # the dead-man: time frozen, robot at zero
                    continue
                due = self.player.step_at(k)
                if due is None:  # past its end: the plan queued after it goes on at once
                    if self.player.finish(current):
                        continue
                    break
                self._advance(due[1], self.cfg.dt, due[0])
                k += 1
            self.last_cmd = (0.0, 0.0)

    def _realtime_loop(self, progress: sdnotify.Progress) -> None:
        """Sim clock = wall clock: one model step every dt, zero when no plan step is due."""
        next_t = time.monotonic()
        while not self.stop.is_set():
            progress.tick()
            self._vouched()
            due = self.player.due(time.monotonic())
            self._advance(due[2] if due else (0.0, 0.0), self.cfg.dt, due[0] if due else "")
            next_t += self.cfg.dt
            self.stop.wait(max(0.0, next_t - time.monotonic()))

    def _control_loop(self, progress: sdnotify.Progress) -> None:
        """cmd_vel at control_hz: the plan step due now, else zero (the watchdog)."""
        period = 1.0 / self.cfg.control_hz
        quiet_since = time.monotonic()
        while not self.stop.is_set():
            progress.tick()
            self._vouched()
            now = time.monotonic()
            # lifted: zero whatever the player holds (a plan loaded as the lift came in)
            due = None if self.kidnapped else self.player.due(now)
            cmd = due[2] if due else (0.0, 0.0)
            if due:
                quiet_since = now
                cmd = self._monitored(cmd, due[0], *self.backend.latest_scan(),
                                      *self.backend.latest_proximity())
            # After a plan ends keep sending zero for a while, then fall silent so a joystick or
            # the robot's own dock/undock actions can drive it.
            if due or now - quiet_since < self.cfg.zero_hold_s:
                self.pub_cmd.send(*cmd)
            self.last_cmd = cmd
            self.stop.wait(max(0.0, period - (time.monotonic() - now)))

    def _relay_tf(self) -> None:
        """The robot's tree on ``tf``, once per model step at most: /tf at 50 Hz and more would
        flood the aifnav side for a view that draws at the observation rate, so each edge's
        latest transform since the last step goes out, in one message; /tf_static when it
        changed and every ``tf_static_every_s`` (``presets.TF_STATIC_EVERY_S`` says why)."""
        take, tree = getattr(self.backend, "take_tf", None), getattr(self.backend, "static_tf",
                                                                     None)
        if self.pub_tf is None or take is None or tree is None:
            return
        now = time.time()
        dynamic = take()
        if dynamic:
            self.pub_tf.put(protocol.TfMessage(robot=self.cfg.robot, transforms=dynamic,
                                               stamp=now).encode())
        static, changed = tree()
        if static and (changed or time.monotonic() - self._static_sent
                       >= self.cfg.tf_static_every_s):
            self.pub_tf.put(protocol.TfMessage(robot=self.cfg.robot, static=True,
                                               transforms=static, stamp=now).encode())
            self._static_sent = time.monotonic()

    def _obs_loop(self, progress: sdnotify.Progress) -> None:
        """One observation per model step, carrying the command that was executed during it,
        and the robot's transform tree as it stands then (:meth:`_relay_tf`)."""
        next_t = time.monotonic()
        executed, pid = (0.0, 0.0), ""
        while not self.stop.is_set():
            progress.tick()
            frame = self.backend.frame()
            if frame is not None:
                self._publish(frame, executed, pid)
                self.step += 1
            self._relay_tf()
            due = None if self.kidnapped else self.player.due(time.monotonic())
            executed, pid = (due[2], due[0]) if due else ((0.0, 0.0), "")
            if due and self.monitor is not None:
                executed = self.last_cmd  # what the control loop sent, through the monitor
            next_t += self.cfg.dt
            self.stop.wait(max(0.0, next_t - time.monotonic()))


# The watchdog's allowance per loop (aifnav.sdnotify.Progress): a turn of the control loop takes
# 1 / control_hz; 2 s without one is stuck (the base's own cmd_vel timeout has stopped the robot
# by then), and leaves room for a starved thread on a loaded host, where a restart would cost
# more than it saves. A loop that publishes observations may wait up to zenoh's
# block.wait_before_close (5 s) on a congested link before zenoh closes it (BLOCK, pub_obs).
LOOP_STALL_S = {"_control_loop": 2.0}
PUBLISH_STALL_S = 6.0

# the services whose loss makes the running plan one nobody stands behind any more
PRODUCERS = ("selector", "policy", "worldmodel")

Start = tuple[float, float, float] | None  # sim: the pose to start at (--start-pattern)


def _sim(cfg: BridgeConfig, start: Start) -> Backend:
    return SimBackend(variant=cfg.variant, seed=cfg.seed, start=start, contact=cfg.contact,
                      lidar=cfg.lidar, ir=cfg.ir)


def _ros2(cfg: BridgeConfig, start: Start) -> Backend:
    # a real robot starts where it stands: ``start`` is the sim's alone
    return Ros2Backend(compressed=cfg.compressed, stamped=cfg.stamped, distro=cfg.distro,
                       image_topic=cfg.image_topic)


# every backend by its --backend name; each factory reads the fields of its own section
BACKENDS: dict[str, Callable[[BridgeConfig, Start], Backend]] = {"sim": _sim, "ros2": _ros2}


def make_backend(cfg: BridgeConfig, start: Start = None) -> Backend:
    if cfg.backend not in BACKENDS:
        raise ValueError(f"backend must be one of {list(BACKENDS)}, got {cfg.backend!r}")
    return BACKENDS[cfg.backend](cfg, start)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=list(BACKENDS), default="sim")
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                       help="sim: freeze time while no plan runs (default)")
    clock.add_argument("--realtime", dest="lockstep", action="store_false",
                       help="sim: run the clock like a real robot")
    parser.add_argument("--variant", default="main", choices=["main", "unseen"])
    parser.add_argument("--start-pattern", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--contact", choices=CONTACT_MODELS, default=DEFAULT_CONTACT,
                        help="sim: the contact model (reflex: the Create 3's bump reflex and "
                             "backup limit; create3: the bumper stops the push, nothing else; "
                             "freeze: the step stops at contact)")
    parser.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=True,
                        help="sim: the simulated RPLIDAR A1M8's scan in every observation")
    parser.add_argument("--ir", action=argparse.BooleanOptionalAction, default=True,
                        help="sim: the Create 3's IR obstacle readings in every observation (the "
                             "monitor and the range term take them beside the scan)")
    parser.add_argument("--monitor", action=argparse.BooleanOptionalAction, default=None,
                        help="the collision monitor on the scan (default: on for ros2, off in "
                             "the sim)")
    parser.add_argument("--ros-transport", choices=ros_link.ROS_TRANSPORTS, default="ros2dds",
                        help="ros2: zenoh-bridge-ros2dds on the robot (ros2dds) or the robot's "
                             "nodes on rmw_zenoh_cpp (rmw_zenoh)")
    parser.add_argument("--domain-id", type=int,
                        default=int(os.environ.get("ROS_DOMAIN_ID", "0") or 0),
                        help="ros2 + rmw_zenoh: ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or 0)")
    parser.add_argument("--namespace", default="",
                        help="ros2: the robot's namespace (zenoh-bridge-ros2dds or ROS)")
    parser.add_argument("--image-topic", default=protocol.ROS_IMAGE)
    parser.add_argument("--compressed", action="store_true",
                        help="ros2: the image topic is sensor_msgs/CompressedImage")
    parser.add_argument("--stamped", action="store_true",
                        help="ros2: start with TwistStamped on the velocity topic (the type the "
                             "robot's subscriber declares wins: the bridge follows it)")
    parser.add_argument("--cmd-topic", default=protocol.ROS_CMD_VEL,
                        help="ros2: the robot's velocity topic (default %(default)s; e.g. "
                             "cmd_vel_stamped, or a twist_mux input)")
    parser.add_argument("--distro", default="humble", choices=["humble", "jazzy"])
    parser.add_argument("--control-hz", type=float, default=20.0)
    parser.add_argument("--robot-config", default=None, metavar="FILE.json5",
                        help="ros2: a second session straight to the robot's zenoh-bridge-ros2dds "
                             "for its topics, so a stop reaches it whatever else failed")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    cfg = BridgeConfig(robot=args.robot, backend=args.backend, lockstep=args.lockstep,
                       variant=args.variant, seed=args.seed, contact=args.contact,
                       namespace=args.namespace,
                       image_topic=args.image_topic, compressed=args.compressed,
                       stamped=args.stamped, cmd_topic=args.cmd_topic, distro=args.distro,
                       control_hz=args.control_hz,
                       ros_transport=args.ros_transport, domain_id=args.domain_id,
                       lidar=args.lidar, ir=args.ir, monitor=args.monitor)
    start = None
    if args.start_pattern is not None:
        p = PATTERNS[args.start_pattern]
        start = (p.x, p.y, p.yaw)
    backend = make_backend(cfg, start)
    stop = transport.StopFlag().install()
    robot = None
    if args.robot_config:
        robot = transport.open_checked(transport.make_config(
            config_file=args.robot_config, lease_ms=args.lease_ms))
    try:
        with transport.open_session(transport.config_from_args(args)) as session:
            bridge = Bridge(session, backend, cfg, robot).start()
            transport.serve_until(stop, bridge._threads, bridge.progress)
            bridge.close()
    finally:
        if robot is not None:
            robot.close()
    backend.close()
    return 0
