"""``aifnav serve selector``: the active-inference loop (paper Section III-E, DESIGN §1).

On each decision: ask the policy for candidates (``policy/propose``), ask the world model for their
EFE terms (``worldmodel/efe``), combine them into G with the precision schedule (``efe.py``),
publish the first T_a steps of argmin G as a plan, and increment n. Everything a person needs to
see why is answered on ``selector/plan``.

A decision is due when the running plan has no more steps left than a decision takes
(``overlap.py``: from the decision times seen, on a clock that runs; with ``--overlap K``, K
steps), so the robot drives on while the next plan is made. In lockstep the clock stands still
while no plan runs and a decision is due when the plan's T_a steps have come back as
observations. A decision made while a plan runs is scored from where that plan will leave the
robot (its rest is the EFE request's ``prefix``) and played from where it ends (``Plan.after``:
the bridge queues it behind the running plan). When a service it needs has no liveliness token,
or times out, it publishes no plan, says why in the report, and tries again by itself.

Plan bookkeeping counts from when a plan starts executing: the bridge stamps every observation with
the id of the plan it is playing, and the first one carrying a new plan's id fixes its start step
(a plan can start many steps after the decision that made it began). The selector vouches for its
plans with a heartbeat on ``selector/heartbeat`` while the services its plans come from are
alive (the bridge's dead-man, DESIGN §4); it plans only while a bridge is alive, on observations
of that bridge. The episode is the bridge's: the selector follows an episode message, or
``presets.EPISODE_CONFIRM`` of the bridge's observations of a new episode in a row, never one stray
observation (``aifnav/episodes.py``). A restarted selector takes the episode from the observations
and the goal from the world model, which holds it too (``goal`` queryable), so it rejoins with no
person in the loop.

The robot's own state comes with its observations (issue 25): while it is lifted (``kidnapped``)
the selector plans nothing, and the bridge starts a new episode when it is put down; a new goal is
refused while the battery is below ``--min-goal-charge`` (``presets.MIN_GOAL_CHARGE``), with the
reason in the report (``PlanReport.goal_refused``), and the goal it keeps is handed back to the
world model, which took the refused one too. The report carries the battery and dock status.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass

import numpy as np
import zenoh
from pydantic import BaseModel, Field

from aifnav import presets, protocol, proximity, sdnotify, transport
from aifnav.episodes import EpisodeGate
from aifnav.method import MethodConfig, resolve
from aifnav.method_cli import add_method_args, method_from_args
from aifnav.models import clearance, decision
from aifnav.models.policy import repertoire
from services.selector import resume
from services.selector.overlap import Overlap, OverlapConfig

log = logging.getLogger("aifnav.selector")


class SelectorConfig(BaseModel):
    """The service's own settings; what it decides by is the method's efe, sampling and planning
    sections (``aifnav/method.py``)."""

    robot: str = protocol.DEFAULT_ROBOT
    method: MethodConfig = Field(default_factory=resolve)
    dt: float = presets.DT
    # how far ahead the adaptive overlap (planning.overlap none) starts a decision
    lead: OverlapConfig = Field(default_factory=OverlapConfig)
    stall_s: float = 5.0  # an outstanding plan with no new observation this long is lost
    start_s: float = 2.0  # a plan not started this long after it was sent is lost
    retry_s: float = 0.5
    heartbeat_s: float = presets.HEARTBEAT_S
    seed: int | None = None
    # new goals are refused below this charge of the robot's battery (0..1; 0: never refused)
    min_goal_charge: float = Field(default=presets.MIN_GOAL_CHARGE, ge=0.0, le=1.0)
    # > 0: ask the world model for this many imagined frames of each candidate and put the
    # chosen one's strip on the plan report, for the view (issue 25); no decision reads them
    imagined: int = Field(default=0, ge=0, le=protocol.MAX_IMAGINED_FRAMES)


@dataclass
class Outstanding:
    """A plan sent to the bridge; ``start`` is the step its first action began at (None: not
    seen executing yet), ``done`` set (at monotonic ``done_at``) once an observation says it
    ended or was dropped (``cut``: before its last step); ``behind``: the running plan it was
    sent to follow (``Plan.after``)."""

    plan_id: str
    length: int
    sent_at: float
    actions: np.ndarray | None = None  # (length, 2): what the bridge plays
    behind: Outstanding | None = None
    start: int | None = None
    done: bool = False
    done_at: float = 0.0
    cut: bool = False
    # the last observation that carried it and the odometry then (resume.py); resumable until
    # its own bump or the collision monitor ended it, or it was resumed once
    last_step: int | None = None
    odom: tuple[float, float, float] | None = None
    resumable: bool = True

    def ends(self) -> int | None:
        return None if self.start is None else self.start + self.length

    def on_obs(self, obs: protocol.Observation) -> None:
        if obs.plan_id == self.plan_id:
            if self.start is None:
                self.start = obs.step - 1  # obs t carries the action of step t-1 → t
            self.last_step, self.odom = obs.step, _odom(obs)
            if obs.step >= self.start + self.length:
                self.end()
        elif self.start is not None:
            self.end(cut=True)  # it was playing and is not any more before its end: aborted

    def end(self, cut: bool = False) -> None:
        if not self.done:
            self.done, self.done_at, self.cut = True, time.monotonic(), cut

    def rest(self, step: int) -> np.ndarray | None:
        """The actions still to run after observation ``step`` (a_step …), None if none."""
        end = self.ends()
        if self.done or end is None or self.actions is None or step >= end:
            return None
        return self.actions[max(0, self.length - (end - step)):]


def _odom(obs: protocol.Observation) -> tuple[float, float, float]:
    return (obs.odom.x, obs.odom.y, obs.odom.yaw)


def decision_seed(trial: int | None, seed: int | None, episode: int, n: int) -> int | None:
    """The proposal's and the EFE's seed at decision ``n``: from the trial's seed the
    observations carry when there is one (a trial run again draws the same), else from the
    selector's ``--seed`` and the episode id; None (unseeded) with neither."""
    if trial is not None:
        return (1000 * trial + n) % protocol.MAX_SEED
    return None if seed is None else seed + 1000 * episode + n


# services whose liveliness the selector needs to plan (and to vouch for its plans)
NEEDED = ("policy", "worldmodel", "bridge")
# a needed service missing from the token stream is checked with a liveliness query this often
RESYNC_S = 1.0


class Selector:
    def __init__(self, session: zenoh.Session, cfg: SelectorConfig) -> None:
        self.session = session
        self.cfg = cfg
        # the sections this service reads (method.SERVICE_SECTIONS["selector"])
        self.efe, self.sampling = cfg.method.efe, cfg.method.sampling
        self.planning, self.range = cfg.method.planning, cfg.method.range
        self.label = cfg.method.label()
        self.method_json = json.dumps(cfg.method.model_dump(mode="json"), sort_keys=True)
        self.stop = threading.Event()
        self.wake = threading.Event()
        self.lock = threading.Lock()
        self.obs: collections.deque[protocol.Observation] = collections.deque(maxlen=2)
        self.last_obs_time = 0.0
        self.goal: protocol.Goal | None = None
        self.episode = 0
        # the bridge's episode: an episode message, or EPISODE_CONFIRM of its observations in a
        # row, never one stray observation (aifnav/episodes.py)
        self.gate: EpisodeGate[protocol.Observation] = EpisodeGate(
            0, confirm=presets.EPISODE_CONFIRM)
        self.n = 0
        self.outstanding: Outstanding | None = None  # the last plan sent
        self.overlap = Overlap(cfg.lead, cfg.dt, self.planning.overlap, cap=self.planning.execute)
        self.horizon = presets.T_F  # the candidates' T_F, as the last proposal had it
        self.alive = protocol.Presence(NEEDED)
        self.suspended: Outstanding | None = None  # the plan _stop_robot cut (resume.py)
        self._resynced = float("-inf")  # monotonic: the last liveliness query (_resync)
        self.heartbeat_seq = 0
        self._goal_asked = 0.0
        # the robot as its latest observation tells it (None: not reported, the sim)
        self.kidnapped = False
        self.battery: protocol.Battery | None = None
        self.dock: protocol.Dock | None = None
        self._low_warned = False  # the low-charge warning was logged (once a drop)
        self.goal_refused: protocol.GoalRefusal | None = None  # the latest refused, until one
        # is taken; the stamps of goals refused lately, never taken back from who holds them
        self._refused: collections.deque[float] = collections.deque(maxlen=16)
        self.report = self._report(status="idle", reason="no observation yet")
        self.history: list[protocol.PlanReport] = []
        r = cfg.robot
        self.pub_plan = session.declare_publisher(
            protocol.key_plan(r), congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE)
        self.pub_goal = session.declare_publisher(protocol.key_goal(r))
        # the dead-man's heartbeat: latest only, ahead of bulk traffic, never queued behind it
        self.pub_heartbeat = session.declare_publisher(
            protocol.key_heartbeat(r), congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME, express=True)
        self._decls = [
            self.pub_plan,
            self.pub_goal,
            self.pub_heartbeat,
            session.declare_subscriber(protocol.key_obs(r), self._on_obs),
            session.declare_subscriber(protocol.key_goal(r), self._on_goal),
            session.declare_subscriber(protocol.key_episode(r), self._on_episode),
            session.declare_queryable(protocol.key_selector_plan(r), self._on_report_query),
            session.declare_queryable(protocol.key_goal(r), self._on_goal_query),
            session.liveliness().declare_subscriber(protocol.key_alive_any(r), self._on_alive,
                                                    history=True),
            transport.declare_alive(session, r, "selector", self.efe.mode),
        ]
        self.thread = threading.Thread(target=self._loop, name="selector", daemon=True)
        self.beat = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        # the watchdog's (aifnav.sdnotify): a turn of the loop waits ≤ 0.1 s, asks for the goal
        # ≤ 0.5 s and waits retry_s, so 2 s past retry_s is stuck (a starved thread on a loaded
        # host stays under it); a decision's requests run under their own timeouts (working).
        # The heartbeat beats every heartbeat_s: 2 s without one is stuck, long after the
        # bridge's dead-man stopped the robot (0.3 s)
        self.progress = sdnotify.Progress("selector", 2.0 + cfg.retry_s)
        self.beat_progress = sdnotify.Progress("heartbeat", max(2.0, 5 * cfg.heartbeat_s))

    def start(self) -> Selector:
        self.thread.start()
        self.beat.start()
        log.info("selector up: robot=%s method %s: %s", self.cfg.robot,
                 self.cfg.method.label(), self.cfg.method.model_dump(mode="json"))
        return self

    def close(self) -> None:
        self.stop.set()
        self.wake.set()
        self.thread.join(timeout=5.0)
        self.beat.join(timeout=1.0)
        for d in reversed(self._decls):
            d.undeclare()

    # ------------------------------------------------------------------ inputs

    def _on_obs(self, sample: zenoh.Sample) -> None:
        try:
            obs = protocol.decode(protocol.Observation, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            log.error("dropped malformed observation: %s", exc)
            return
        with self.lock:
            was = self.gate.candidate
            seen = self.gate.on_obs(obs.episode, obs.step, obs)
            if seen == "held" and was != obs.episode:  # once a run of them
                log.warning("observation of episode %d (step %d) held: this selector is in "
                            "episode %d until an episode message or %d of them in a row",
                            obs.episode, obs.step, self.episode, presets.EPISODE_CONFIRM)
            if seen in ("stale", "held"):
                return
            if seen == "switched":
                self._clear(obs.episode, "new episode (the bridge's observations)")
                for held in self.gate.take_held():
                    self._take(held)
            self._take(obs)
        self.wake.set()

    def _take(self, obs: protocol.Observation) -> None:
        """One observation of the current episode into the books (caller holds the lock)."""
        if self.obs and (obs.step, obs.stamp) == (self.obs[-1].step, self.obs[-1].stamp):
            return  # the same one again (a bridge re-announcing its episode)
        if self.obs and obs.step < self.obs[-1].step:
            self.obs.clear()  # the bridge was reset within the episode
        self.obs.append(obs)
        self.last_obs_time = time.monotonic()
        self._robot_state(obs)
        if self.suspended is not None:  # steps it ran that the bridge reports after the cut
            self.suspended.on_obs(obs)
        if self.outstanding is not None:
            self.outstanding.on_obs(obs)
            if self.outstanding.behind is not None:
                self.outstanding.behind.on_obs(obs)
            if obs.collision and self.planning.stop_on_bump:
                self._bumped(obs.plan_id)
            elif obs.monitor.startswith("stop"):  # the bridge's collision monitor cut it
                self._bumped(obs.plan_id)

    def _robot_state(self, obs: protocol.Observation) -> None:
        """The robot's kidnap, battery and dock status from an observation of the current
        episode; warn once when the charge drops below ``min_goal_charge`` (again only after it
        climbed ``MIN_GOAL_CHARGE_REARM`` above). Caller holds the lock."""
        self.kidnapped, self.battery, self.dock = obs.kidnapped, obs.battery, obs.dock
        if obs.battery is None:
            return
        charge, floor = obs.battery.percentage, self.cfg.min_goal_charge
        if charge < floor and not self._low_warned:
            self._low_warned = True
            log.warning("battery low: %.1f%% is below min_goal_charge %.1f%%: new goals are "
                        "refused until it is charged", 100 * charge, 100 * floor)
        elif charge >= floor + presets.MIN_GOAL_CHARGE_REARM:
            self._low_warned = False

    def _goal_refusal(self) -> str:
        """Why a new goal is not taken now ('' it is). Caller holds the lock."""
        b, floor = self.battery, self.cfg.min_goal_charge
        if b is not None and b.percentage < floor:
            return (f"battery {b.percentage:.1%} is below min_goal_charge {floor:.1%} "
                    f"(charge the robot, or lower --min-goal-charge)")
        return ""

    def _bumped(self, plan_id: str) -> None:
        """A contact began during a step of ``plan_id`` (Plan.stop_on_bump), or the bridge's
        collision monitor stopped it: the bridge dropped that plan and any queued behind it, so
        both are over and the next decision is due (caller holds the lock)."""
        out = self.outstanding
        behind = out.behind
        if plan_id and plan_id in (out.plan_id, behind.plan_id if behind else None):
            for p in (out, behind):
                if p is not None:
                    p.end(cut=True)
                    p.resumable = False  # ended for a reason: not a fault's cut
            log.info("plan %s ended early (a contact, or the collision monitor): planning "
                     "again", plan_id)

    def _on_goal(self, sample: zenoh.Sample) -> None:
        try:
            goal = protocol.decode(protocol.Goal, transport.payload_bytes(sample))
            goal.image.to_array("goal.image")
        except protocol.ProtocolError as exc:
            log.error("dropped malformed goal: %s", exc)
            return
        with self.lock:
            held = self.goal
            # the goal held, again (the world model handed it, or our own put): not a new one
            why = "" if held is not None and held.stamp == goal.stamp else self._goal_refusal()
            if why:
                self.goal_refused = protocol.GoalRefusal(stamp=goal.stamp, name=goal.name,
                                                         reason=why)
                self._refused.append(goal.stamp)
            else:
                if held is None or held.stamp != goal.stamp:
                    self.goal_refused = None
                self.goal = goal
        if why:
            log.warning("goal %s refused: %s", goal.name or "(unnamed)", why)
            if held is not None:  # the world model took the refused goal too: ours is this one
                self.pub_goal.put(held.encode())
            return
        log.info("goal set: %s", goal.name or "(unnamed)")
        self.wake.set()

    def _on_episode(self, sample: zenoh.Sample) -> None:
        try:
            ep = protocol.decode(protocol.Episode, transport.payload_bytes(sample))
        except protocol.ProtocolError as exc:
            log.error("dropped malformed episode message: %s", exc)
            return
        with self.lock:
            if self.gate.on_episode(ep.episode):
                self._clear(ep.episode, "new episode")
                for held in self.gate.take_held():  # its first observations came first
                    self._take(held)
        self.wake.set()

    def _clear(self, episode: int, why: str) -> None:
        """A new episode: n, observations and plans are cleared (caller holds the lock)."""
        self.episode, self.n = episode, 0
        self.obs.clear()
        self.outstanding = self.suspended = None
        self.history = []
        self.report = self._report(status="idle", reason=why, episode=episode)
        log.info("episode %d: n and plans cleared", episode)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        put = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            change = self.alive.update(str(sample.key_expr), put)
            if change is None:
                return
            service, gone = change
            gone = gone and not put
            goal = self.goal if put and service == "worldmodel" else None
            if gone and service == "bridge":  # its observations are stale from now on
                self.obs.clear()
        if goal is not None:  # a (re)started world model has no goal yet: hand it ours
            self.pub_goal.put(goal.encode())
        if gone:
            self._stop_robot(f"{service} service not alive")
        self.wake.set()

    def _resync(self) -> None:
        """The presence of the needed services as a liveliness query finds it now: the token
        stream alone once left a world model "not alive" for 70 s after a lease flap, while a
        fresh query saw its token (issue 23)."""
        self._resynced = time.monotonic()
        try:
            keys = transport.alive_now(self.session, protocol.key_alive_any(self.cfg.robot))
        except zenoh.ZError as exc:
            log.debug("liveliness query failed: %s", exc)
            return
        with self.lock:
            back = self.alive.resync(keys)
        if back:
            log.warning("%s alive after all (a liveliness query found the token the stream "
                        "had lost)", " and ".join(back))

    def _stop_robot(self, why: str) -> None:
        """Replace the running plan by a single zero step: the robot stops now, not when the
        plan made with the lost service would have ended."""
        with self.lock:
            outstanding, episode = self.outstanding, self.episode
            self.outstanding = None
            running = outstanding is not None and not outstanding.done
            if outstanding is not None:  # the plan playing, to resume once all is back
                # (not seen playing yet may be only this selector's lag: later observations
                # tell, suspended.on_obs)
                behind = outstanding.behind
                playing = behind if outstanding.start is None and behind is not None and \
                    behind.start is not None and (not behind.done or behind.cut) else outstanding
                playing.end(cut=True)  # no-op when the bridge's observations cut it first
                if playing.cut:
                    self.suspended = playing
        if running:  # sent, maybe not yet started
            stop = protocol.Plan(plan_id=f"stop-{uuid.uuid4().hex[:8]}", episode=episode,
                                 actions=np.zeros((1, 2), np.float32), dt=self.cfg.dt,
                                 stamp=time.time())
            self.pub_plan.put(stop.encode())
            log.warning("robot stopped: %s (plan %s aborted)", why, outstanding.plan_id)
        self._set_report(status="waiting", reason=why)

    def _on_report_query(self, query: zenoh.Query) -> None:
        with self.lock:  # the robot's state as it is now, not as it was at the last decision
            report = self.report.model_copy(update=self._robot_fields())
        query.reply(query.key_expr, report.encode())

    def _robot_fields(self) -> dict:
        return {"kidnapped": self.kidnapped, "battery": self.battery, "dock": self.dock,
                "goal_refused": self.goal_refused}

    def _on_goal_query(self, query: zenoh.Query) -> None:
        with self.lock:
            goal = self.goal
        if goal is None:
            query.reply_err(b"no goal set")
        else:
            query.reply(query.key_expr, goal.encode())

    # ------------------------------------------------------------------ loop

    def _report(self, **fields) -> protocol.PlanReport:
        """A report naming the method this selector runs, as every report does."""
        return protocol.PlanReport(mode=self.efe.mode, method=self.label,
                                   method_json=self.method_json,
                                   **{**self._robot_fields(), **fields})

    def _set_report(self, **fields) -> None:
        with self.lock:
            # the bridge's monitor verdict on the latest observation, unless the caller names
            # the observation the report is about (a decision: the one it began from)
            fields.setdefault("monitor", self.obs[-1].monitor if self.obs else "")
            self.report = self._report(episode=self.episode, n=self.n, stamp=time.time(),
                                       **fields)

    def _due(self) -> bool:
        with self.lock:
            if not self.obs:
                return False
            out = self.outstanding
            if out is None or out.done:
                return True
            end = out.ends()
            now = time.monotonic()
            behind = out.behind
            queued = end is None and behind is not None and not behind.done
            if end is None and behind is not None and behind.cut and \
                    out.sent_at < behind.done_at:
                # the bridge dropped the plan it was queued behind (the dead-man, a producer
                # gone), and the queue with it: this one will never start (one sent after the
                # drop starts when it arrives, as nothing plays)
                log.warning("plan %s lost (the plan it followed was dropped): planning again",
                            out.plan_id)
                return True
            if end is None and not queued:  # sent (or its turn came), not seen executing yet
                waited = now - max(out.sent_at, behind.done_at if behind is not None else 0.0)
                if waited > self.cfg.start_s:
                    log.warning("plan %s lost (not started %.1f s after it was due): planning "
                                "again", out.plan_id, waited)
                    return True
                return False
            last = self.obs[-1]
            if end is not None and last.step >= end - self.lead(last.lockstep):
                return True
            stalled = now - max(self.last_obs_time, out.sent_at)
            if stalled > self.cfg.stall_s:
                log.warning("plan %s lost (no observation for %.1f s): planning again",
                            out.plan_id, stalled)
                return True
            return False

    def _range_term(self, obs: protocol.Observation, futures: np.ndarray,
                    rest: np.ndarray | None) -> np.ndarray | None:
        """The range modality's term (C, T_F) from the latest scan, when the method uses it
        (``range.enabled``): the surprise of the clearance each candidate would keep after the
        rest of the running plan, to the scan's points and the IR sensors' (when the robot
        sends them). None without a scan (a robot without a LiDAR)."""
        if not self.range.enabled or obs.scan is None:
            return None
        s = obs.scan
        points = clearance.scan_points(s.ranges, s.angle_min, s.angle_increment, s.range_min,
                                       s.range_max, (*s.origin, 0.0))
        if obs.proximity is not None:  # what stands below the scan's plane (aifnav/proximity.py)
            points = np.concatenate([points, proximity.points(np.asarray(obs.proximity.values))])
        keep = clearance.clearance(points, futures, self.range.radius, self.cfg.dt, rest)
        return clearance.surprise(keep, self.range.keep, self.range.softness)

    def lead(self, lockstep: bool) -> int:
        """Steps of the running plan left when the next decision is due (``overlap.py``)."""
        return self.overlap.lead(lockstep, self.horizon)

    def _missing(self) -> str:
        with self.lock:
            missing = self.alive.missing()
        if missing and time.monotonic() - self._resynced >= RESYNC_S:
            self._resync()
        with self.lock:
            missing = self.alive.missing()
            goal, refused = self.goal, self.goal_refused
            lifted = bool(self.obs) and self.obs[-1].kidnapped
        if missing:
            return " and ".join(f"{s} service not alive" for s in missing)
        if lifted:  # the bridge plays nothing in the air; it starts an episode when put down
            return "robot lifted (kidnapped): no plan until it is put down"
        if goal is None and self.efe.mode != "only-epistemic":
            if self._recover_goal() is None:
                if refused is not None:
                    return f"no goal: {refused.name or 'the goal'} was refused: {refused.reason}"
                return "no goal set (aifnav goal set ...)"
        return ""

    def _recover_goal(self) -> protocol.Goal | None:
        """A restarted selector asks the services holding the goal (the world model) for it."""
        if time.monotonic() - self._goal_asked < 1.0:
            return None
        self._goal_asked = time.monotonic()
        goal = transport.recover_goal(self.session, self.cfg.robot, timeout=0.5)
        with self.lock:
            if goal is not None and goal.stamp in self._refused:
                return None  # the world model holds the goal this selector refused
        if goal is not None:
            try:
                goal.image.to_array("goal.image")
            except protocol.ProtocolError as exc:
                log.error("recovered goal refused: %s", exc)
                return None
            with self.lock:
                if self.goal is None:
                    self.goal = goal
            log.info("goal recovered: %s", goal.name or "(unnamed)")
        return goal

    def _heartbeat_loop(self) -> None:
        """Vouch for the plans while the services they come from are alive (the dead-man)."""
        while not self.stop.wait(self.cfg.heartbeat_s):
            self.beat_progress.tick()
            with self.lock:
                healthy = self.alive["policy"] and self.alive["worldmodel"]
                out = self.outstanding
                # names the last plan sent: the bridge plays a plan only while the heartbeat
                # names it or the plan queued behind it (a stop plan is zero either way)
                hb = protocol.Heartbeat(episode=self.episode, seq=self.heartbeat_seq,
                                        plan_id=out.plan_id if out else "", stamp=time.time())
                self.heartbeat_seq += 1
            if healthy:
                self.pub_heartbeat.put(hb.encode())

    def _loop(self) -> None:
        while not self.stop.is_set():
            self.progress.tick()
            self.wake.wait(0.1)
            self.wake.clear()
            if self.stop.is_set() or not self._due():
                continue
            why = self._missing()
            if why:
                if self.report.reason != why:
                    log.warning("no plan: %s", why)
                self._set_report(status="waiting", reason=why)
                # woken at once by the token or observation it waits for: a service (or the link)
                # that comes back is planned with now, not up to retry_s later
                self.wake.wait(self.cfg.retry_s)
                continue
            if self._resume():
                continue
            try:
                self.decide()
            except (TimeoutError, transport.RemoteError, protocol.ProtocolError) as exc:
                log.warning("no plan: %s", exc)
                self._set_report(status="error", reason=str(exc))
                self.stop.wait(self.cfg.retry_s)
                self.wake.set()
            except Exception as exc:  # noqa: BLE001 - the loop must outlive any one decision
                log.exception("decision failed")
                self._set_report(status="error", reason=f"decision failed: "
                                                        f"{type(exc).__name__}: {exc}")
                self.stop.wait(self.cfg.retry_s)
                self.wake.set()

    def _resume(self) -> bool:
        """The rest of the plan a fault cut, sent at once now that every service is back
        (``resume.py`` says when); True when it was sent."""
        with self.lock:
            out = self.outstanding
            cands = [self.suspended, out, out.behind if out is not None else None]
            cut = next((p for p in cands if p is not None and p.done and p.cut and p.resumable),
                       None)
            self.suspended = None
            if cut is None or not self.obs or self.obs[-1].lockstep:
                if cut is not None:
                    log.info("plan %s not resumed: %s", cut.plan_id, "no observation since"
                             if not self.obs else "lockstep (an evaluation: no faults)")
                return False
            cut.resumable = False  # once
            age = time.monotonic() - cut.done_at
            rest, why = resume.remainder(cut.actions, cut.start, cut.last_step, age, cut.odom,
                                         _odom(self.obs[-1]), self.cfg.dt)
            if rest is None:
                log.info("plan %s not resumed: %s", cut.plan_id, why)
                return False
            plan = protocol.Plan(plan_id=uuid.uuid4().hex[:12], episode=self.episode,
                                 actions=rest, dt=self.cfg.dt, stamp=time.time(),
                                 stop_on_bump=self.planning.stop_on_bump)
            self.pub_plan.put(plan.encode())
            self.outstanding = Outstanding(plan.plan_id, len(rest), time.monotonic(), rest)
        log.warning("plan %s resumed as %s: its last %d steps, %.1f s after the fault cut it",
                    cut.plan_id, plan.plan_id, len(rest), age)
        self._set_report(status="ok", reason=f"resumed plan {cut.plan_id} after a fault",
                         plan=plan)
        return True

    def decide(self) -> protocol.PlanReport:
        """One decision: propose → EFE → G → argmin → plan (DESIGN §1)."""
        with self.lock:
            obs = list(self.obs)
            episode, n = self.episode, self.n
            running = self.outstanding
        prev, cur = (obs[0], obs[1]) if len(obs) == 2 else (obs[0], obs[0])
        # Planning ahead: the rest of the running plan is executed before the new plan starts, so
        # the world model imagines it first (not scored) and the bridge queues the new plan behind
        # it. The proposal stays conditioned on the latest frames: the policy has no way to be
        # told actions still to come, and its candidates are scored from where they will start.
        rest = None if running is None else running.rest(cur.step)
        after = running.plan_id if rest is not None else ""
        past = np.asarray([prev.action, cur.action], np.float32)  # (2, 2) a_{t-2}, a_{t-1}
        if len(obs) == 1:
            past[0] = 0.0
        seed = decision_seed(cur.seed, self.cfg.seed, episode, n)
        t0 = time.perf_counter()
        started = time.monotonic()
        replies: dict[str, protocol.Message] = {}

        def propose() -> np.ndarray:
            """1. Candidate sequences a_{t-1:t+T_F} from the policy."""
            with self.progress.working(self.planning.propose_timeout + 1.0):
                replies["policy"] = transport.request(
                    self.session, protocol.key_propose(self.cfg.robot),
                    protocol.ProposeRequest(images=[prev.image, cur.image], past_actions=past,
                                            n=n, num_candidates=self.sampling.candidates,
                                            seed=seed),
                    protocol.ProposeReply, self.planning.propose_timeout)
            proposed = replies["policy"].candidates
            if not self.sampling.turns:
                return proposed
            # the fixed escapes beside the proposals, led by the same past actions
            escapes = repertoire.turn_then_drive(past, self.sampling.turns,
                                                 proposed.shape[1] - decision.PAST_STEPS)
            return np.concatenate([proposed, escapes.astype(proposed.dtype)])

        def score(futures: np.ndarray) -> decision.Terms:
            """2. EFE terms of each candidate from the current belief, rolled forward over the
            rest of the running plan (the prefix a_t … of the steps left after o_t)."""
            with self.progress.working(self.planning.efe_timeout + 1.0):
                replies["worldmodel"] = r = transport.request(
                    self.session, protocol.key_efe(self.cfg.robot),
                    protocol.EfeRequest(candidates=futures, M=self.sampling.M,
                                        N=self.sampling.N, seed=seed, min_belief_step=cur.step,
                                        episode=episode, prefix=rest,
                                        imagined=self.cfg.imagined),
                    protocol.EfeReply, self.planning.efe_timeout)
            return decision.Terms(r.epistemic, r.extrinsic, r.bump,
                                  self._range_term(cur, futures, rest))

        # 3–4. G = -epistemic + precision(n) * extrinsic (+ bump), argmin; the schedule keeps
        # the paper's pace in steps whatever the plan length (efe.iteration)
        d = decision.decide(propose, score, n, self.efe, self.planning.execute)
        proposal, terms, G, chosen = replies["policy"], replies["worldmodel"], d.G, d.chosen
        futures, actions = d.candidates[:, decision.PAST_STEPS:], d.actions
        t1, t2 = t0 + d.propose_s, t0 + d.propose_s + d.score_s
        with self.lock:
            if self.episode != episode:  # an episode reset arrived mid-decision
                raise protocol.ProtocolError("episode changed during the decision; discarded")
            if not self.obs or not self.alive["bridge"]:  # the bridge went while we decided
                raise protocol.ProtocolError("bridge gone during the decision; discarded")
            # stamped and named (self.outstanding) under one lock with the heartbeat's stamp
            # and name: every heartbeat stamped later names this plan, so the bridge may take
            # a later one that names another plan for a sign that this one is not ours
            plan = protocol.Plan(plan_id=uuid.uuid4().hex[:12], episode=episode,
                                 actions=actions, dt=self.cfg.dt, stamp=time.time(), after=after,
                                 stop_on_bump=self.planning.stop_on_bump)
            self.pub_plan.put(plan.encode())
            if running is not None:
                running.behind = None  # one plan back is all the books need
            self.outstanding = Outstanding(plan.plan_id, len(actions), time.monotonic(),
                                           actions, running if after else None)
            self.n = n + 1
            self.overlap.record(time.monotonic() - started,
                                futures.shape[1] + (0 if rest is None else len(rest)))
            self.horizon = futures.shape[1]
        t3 = time.perf_counter()
        self._set_report(
            status="ok", reason="", step=cur.step, precision=d.precision, plan=plan,
            candidates=d.candidates, epistemic=terms.epistemic, extrinsic=terms.extrinsic,
            bump=terms.bump if self.efe.bump_term else None, range=d.terms.range,
            G=np.asarray(G, np.float32), chosen=chosen, policy_kind=proposal.policy_kind,
            world_model=terms.world_model, monitor=cur.monitor,
            imagined=terms.imagined[chosen] if terms.imagined else None,
            method_mismatch={k: r.method for k, r in replies.items()
                             if r.method and r.method != self.label},
            timings_ms={"propose": (t1 - t0) * 1e3, "efe": (t2 - t1) * 1e3,
                        "select": (t3 - t2) * 1e3, "total": (t3 - t0) * 1e3,
                        # how long before the running plan's end this decision began
                        "ahead": (0 if rest is None else len(rest)) * self.cfg.dt * 1e3,
                        "policy_infer": proposal.infer_ms, "efe_infer": terms.infer_ms})
        with self.lock:
            self.report = self.report.model_copy(update={"n": n})
            self.history.append(self.report)
        for service, other in self.report.method_mismatch.items():
            log.warning("the %s runs method %s, not this selector's %s", service, other,
                        self.label)
        log.info("decision n=%d step=%d chose %d G=%s (%.0f ms: propose %.0f, efe %.0f; "
                 "%d steps ahead, next lead %d)", n, cur.step, chosen, np.round(G, 3).tolist(),
                 (t3 - t0) * 1e3, (t1 - t0) * 1e3, (t2 - t1) * 1e3,
                 0 if rest is None else len(rest), self.lead(cur.lockstep))
        return self.report


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    parser.add_argument("--seed", type=int, default=None,
                        help="proposals and EFE samples seeded by seed + 1000 episode + n")
    parser.add_argument("--min-goal-charge", type=float, default=presets.MIN_GOAL_CHARGE,
                        help="refuse new goals while the robot's battery charge (0..1) is "
                             "below this (default %(default)s; 0: never)")
    parser.add_argument("--imagined", type=int, default=0, metavar="K",
                        help="put K imagined frames of the chosen candidate on the plan report "
                             "(a JPEG strip the view shows; 0: none)")
    add_method_args(parser, "selector")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    cfg = SelectorConfig(robot=args.robot, method=method_from_args(args), seed=args.seed,
                         imagined=args.imagined, min_goal_charge=args.min_goal_charge)
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        selector = Selector(session, cfg).start()
        transport.serve_until(stop, [selector.thread, selector.beat],
                              [selector.progress, selector.beat_progress])
        selector.close()
    return 0
