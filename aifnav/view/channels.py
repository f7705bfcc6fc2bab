"""The navigation loop as Foxglove channels: live in the Foxglove app, recorded as MCAP.

One :class:`View` turns the wire's messages (DESIGN §3: ``obs``, ``goal``, the selector's
``selector/plan`` report) into Foxglove's own schemas on a ``foxglove.Context``; whatever sinks
that context has (the SDK's WebSocket server, which the Foxglove app opens; an MCAP writer) get
the same channels:

- ``/camera/image/compressed`` (``foxglove.CompressedImage``): the camera frame, JPEG/PNG as sent;
- ``/goal/image/compressed`` (``foxglove.CompressedImage``): the goal image o_g;
- ``/tf`` (``foxglove.FrameTransforms``): the robot's own tree where it sends one (``tf``: its
  /tf and /tf_static, relayed by the bridge), else ``odom`` → ``base_link`` from the odometry;
  the robot's ``odom`` → ``base_link``, when its tree has one, wins (none is derived then);
- ``/robot/pose`` (``foxglove.PoseInFrame``) and ``/robot/path`` (``foxglove.PosesInFrame``):
  the robot's pose and its path this episode, in ``odom``;
- ``/plan/scene`` (``foxglove.SceneUpdate``): the candidates and the chosen plan as lines in
  ``base_link``;
- ``/plan/efe`` (JSON, schema ``aifnav.PlanEfe``): EFE terms, G and precision per decision;
- ``/scan`` (``foxglove.LaserScan``) and ``/monitor/zones`` (``foxglove.SceneUpdate``): the
  LiDAR scan of every observation that has one, in ``base_link``, and the bridge's collision
  monitor zones round the footprint in the colour of that step's verdict (``aifnav.view.scan``);
- ``/ir`` (``foxglove.SceneUpdate``): the Create 3's IR obstacle sensors of every observation
  that has them, one ray each in ``base_link`` (``aifnav.view.scan.ir_rays``);
- ``/robot/model`` (``foxglove.SceneUpdate``): the TurtleBot 4's body, a cylinder in
  ``base_link`` (``aifnav.view.body``), with the path (every ``path_every`` observations);
- ``/robot/status`` (JSON, schema ``aifnav.RobotStatus``): lifted, battery and dock of every
  observation (null where the robot does not report them);
- ``/plan/imagined/compressed`` (``foxglove.CompressedImage``): the chosen candidate's imagined
  frames ô as one JPEG strip, left to right along its horizon, when the report carries them
  (``PlanReport.imagined``: the selector's ``--imagined K`` asks the world model for them).

Candidates are velocity sequences (n, 2 + T_F, 2) of which the last T_F are the future; each is
integrated with the unicycle model (``aifnav.sim.robot.unicycle_substeps``, exact arcs) from the
robot's pose at the decision's observation step, so the lines start at the robot and sit where
the robot was when it decided (``frame_locked`` off, stamped with that observation's time).

An MCAP being written is readable up to its last second: :meth:`View.record` finishes and flushes
the current chunk every ``flush_s`` (1 s), so a recorder killed mid-episode (SIGKILL, a power cut)
leaves a file with no summary or footer that :func:`aifnav.view.replay.read_mcap` and the
``mcap`` package's non-seeking reader read to its last flushed chunk.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import OrderedDict
from pathlib import Path

import foxglove
import numpy as np
from foxglove.channels import (
    CompressedImageChannel,
    FrameTransformsChannel,
    LaserScanChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    CompressedImage,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from aifnav import presets, protocol
from aifnav.sim.robot import unicycle_substeps
from aifnav.view.body import robot_body
from aifnav.view.scan import MonitorZones, ir_rays, laser_scan, monitor_zones

log = logging.getLogger("aifnav.view")

FIXED_FRAME = "odom"
ROBOT_FRAME = "base_link"
CAMERA_FRAME = "oakd_rgb_camera_optical_frame"

TOPICS = {
    "camera": "/camera/image/compressed",
    "goal": "/goal/image/compressed",
    "tf": "/tf",
    "pose": "/robot/pose",
    "path": "/robot/path",
    "plan": "/plan/scene",
    "efe": "/plan/efe",
    "scan": "/scan",
    "zones": "/monitor/zones",
    "ir": "/ir",
    "model": "/robot/model",
    "imagined": "/plan/imagined/compressed",
    "status": "/robot/status",
}
# a recording is flushed this often: what a crash loses (issue 23, item 11)
FLUSH_S = 1.0
# the robot's own odom → base_link (its /tf) is fresh this long: meanwhile the view derives
# none from odometry, so the 3D panel is not given two conflicting ones (a robot that stops
# sending it gets the derived one back after this)
ROBOT_TF_HOLD_S = 2.0

EFE_SCHEMA = {
    "title": "aifnav.PlanEfe",
    "description": "One decision of the selector: EFE terms (mean over T_F) of every candidate, "
                   "G = -epistemic + precision * extrinsic, and the chosen one's values",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"}, "n": {"type": "integer"}, "step": {"type": "integer"},
        "chosen": {"type": "integer"}, "precision": {"type": "number"},
        "G_chosen": {"type": "number"}, "epistemic_chosen": {"type": "number"},
        "extrinsic_chosen": {"type": "number"}, "G_min": {"type": "number"},
        "G_max": {"type": "number"},
        "G": {"type": "array", "items": {"type": "number"}},
        "epistemic": {"type": "array", "items": {"type": "number"}},
        "extrinsic": {"type": "array", "items": {"type": "number"}},
        "policy_kind": {"type": "string"}, "world_model": {"type": "string"},
        "timings_ms": {"type": "object", "additionalProperties": {"type": "number"}},
        "monitor": {"type": "string", "description": "the bridge's collision monitor verdict "
                    "on the observation decided on ('' none), e.g. why it cut the last plan"},
    },
    "required": ["episode", "n", "step", "chosen", "precision", "G_chosen", "epistemic_chosen",
                 "extrinsic_chosen", "G"],
}

STATUS_SCHEMA = {
    "title": "aifnav.RobotStatus",
    "description": "The base's own state with every observation: lifted (the Create 3's "
                   "/kidnap_status), battery (/battery_state) and dock (/dock_status); null "
                   "where the robot does not report it (the sim)",
    "type": "object",
    "properties": {
        "episode": {"type": "integer"}, "step": {"type": "integer"},
        "kidnapped": {"type": "boolean"},
        "battery": {"type": ["object", "null"], "properties": {
            "percentage": {"type": "number"}, "voltage": {"type": ["number", "null"]},
            "status": {"type": "string"}}},
        "dock": {"type": ["object", "null"], "properties": {
            "visible": {"type": "boolean"}, "docked": {"type": "boolean"}}},
    },
    "required": ["episode", "step", "kidnapped"],
}


def status_row(obs: protocol.Observation) -> dict:
    """The ``/robot/status`` message of an observation."""
    b, d = obs.battery, obs.dock
    return {"episode": obs.episode, "step": obs.step, "kidnapped": obs.kidnapped,
            "battery": None if b is None else {"percentage": b.percentage, "voltage": b.voltage,
                                               "status": b.status},
            "dock": None if d is None else {"visible": d.visible, "docked": d.docked}}


_CHOSEN = Color(r=0.1, g=0.85, b=0.25, a=1.0)
_BEST, _WORST = (0.2, 0.55, 1.0), (1.0, 0.3, 0.2)  # candidate colour by G rank


def stamp_of(seconds: float) -> Timestamp:
    sec = math.floor(seconds)
    return Timestamp(sec=int(sec), nsec=min(int(round((seconds - sec) * 1e9)), 999_999_999))


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _yaw_quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _pose(x: float, y: float, yaw: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=0.0), orientation=_yaw_quat(yaw))


def rollout(actions: np.ndarray, dt: float,
            start: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Velocity sequence (T, 2) [v m/s, w rad/s] → poses (T + 1, 3) [x, y, yaw] from ``start``,
    one exact unicycle arc per step of ``dt`` seconds."""
    actions = np.asarray(actions, np.float64)
    if actions.ndim != 2 or actions.shape[1] != 2:
        raise ValueError(f"actions must have shape (T, 2), got {actions.shape}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    poses = [tuple(start)]
    for v, w in actions:
        poses.append(unicycle_substeps(poses[-1], float(v), float(w), dt, 1)[-1])
    return np.asarray(poses, np.float64)


def _line(poses: np.ndarray, color: Color, thickness: float, z: float) -> LinePrimitive:
    return LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0.0, 0.0, 0.0),
                         thickness=thickness, scale_invariant=False, color=color,
                         points=[Point3(x=float(p[0]), y=float(p[1]), z=z) for p in poses])


def _rank_colors(G: np.ndarray) -> list[Color]:
    order = np.argsort(np.argsort(G))  # 0 = lowest G (best)
    frac = order / max(len(G) - 1, 1)
    return [Color(r=_BEST[0] + f * (_WORST[0] - _BEST[0]), g=_BEST[1] + f * (_WORST[1] - _BEST[1]),
                  b=_BEST[2] + f * (_WORST[2] - _BEST[2]), a=0.55) for f in frac]


class _Flusher:
    """Finishes an MCAP writer's chunk and flushes it to the file every ``period`` s until
    :meth:`stop`: the SDK otherwise writes a chunk only when it holds ``chunk_size`` (1 MiB) and
    the summary only on close, so a killed recorder lost everything since the last full chunk."""

    def __init__(self, writer, period: float) -> None:
        self.writer, self.period = writer, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mcap-flush", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.writer.flush()
            except Exception as exc:  # noqa: BLE001 - a full disk must not end the recording
                log.warning("MCAP flush failed: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():  # a GC run on it may land here
            self._thread.join()


def efe_row(report: protocol.PlanReport) -> dict:
    """The ``/plan/efe`` message of an ``ok`` report (terms averaged over the horizon T_F)."""
    epi = np.asarray(report.epistemic, np.float64).mean(axis=1)
    ext = np.asarray(report.extrinsic, np.float64).mean(axis=1)
    G = np.asarray(report.G, np.float64)
    c = int(report.chosen)
    return {"episode": report.episode, "n": report.n, "step": report.step, "chosen": c,
            "precision": float(report.precision), "G_chosen": float(G[c]),
            "epistemic_chosen": float(epi[c]), "extrinsic_chosen": float(ext[c]),
            "G_min": float(G.min()), "G_max": float(G.max()), "G": G.tolist(),
            "epistemic": epi.tolist(), "extrinsic": ext.tolist(),
            "policy_kind": report.policy_kind, "world_model": report.world_model,
            "timings_ms": {k: float(v) for k, v in report.timings_ms.items()},
            "monitor": report.monitor}


class View:
    """One robot's loop on a Foxglove context; feed it with :meth:`on_obs`, :meth:`on_goal` and
    :meth:`on_report` from any thread. Sinks: :meth:`record` (MCAP) or the SDK's server."""

    def __init__(self, context: foxglove.Context | None = None, dt: float = presets.DT,
                 path_len: int = 5000, path_every: int = 5, remember_steps: int = 256,
                 zones: MonitorZones | None = None) -> None:
        """``path_every``: the whole path goes out every this many observations (and at an
        episode's first), so a 1000-step MCAP stays linear in size, not quadratic. ``zones``:
        the collision monitor's, as the bridge runs it (default: the bridge's defaults)."""
        self.context = context if context is not None else foxglove.Context()
        self.dt = dt
        ctx = self.context
        self.camera = CompressedImageChannel(TOPICS["camera"], context=ctx)
        self.goal = CompressedImageChannel(TOPICS["goal"], context=ctx)
        self.tf = FrameTransformsChannel(TOPICS["tf"], context=ctx)
        self.pose = PoseInFrameChannel(TOPICS["pose"], context=ctx)
        self.path = PosesInFrameChannel(TOPICS["path"], context=ctx)
        self.plan = SceneUpdateChannel(TOPICS["plan"], context=ctx)
        self.efe = foxglove.Channel(TOPICS["efe"], schema=foxglove.Schema(
            name=EFE_SCHEMA["title"], encoding="jsonschema",
            data=json.dumps(EFE_SCHEMA).encode()), message_encoding="json", context=ctx)
        self.scan = LaserScanChannel(TOPICS["scan"], context=ctx)
        self.zones = SceneUpdateChannel(TOPICS["zones"], context=ctx)
        self.ir = SceneUpdateChannel(TOPICS["ir"], context=ctx)
        self.model = SceneUpdateChannel(TOPICS["model"], context=ctx)
        self.imagined = CompressedImageChannel(TOPICS["imagined"], context=ctx)
        self.status = foxglove.Channel(TOPICS["status"], schema=foxglove.Schema(
            name=STATUS_SCHEMA["title"], encoding="jsonschema",
            data=json.dumps(STATUS_SCHEMA).encode()), message_encoding="json", context=ctx)
        self._zones = zones or MonitorZones()
        self._robot_odom_at = float("-inf")  # monotonic: the robot's own odom → base_link
        self._lock = threading.Lock()
        self._episode: int | None = None
        self._path: list[tuple[float, float, float]] = []
        self._path_len, self._path_every = path_len, max(1, int(path_every))
        self._steps: OrderedDict[int, tuple[float, tuple[float, float, float]]] = OrderedDict()
        self._remember = remember_steps
        self._decided: set[tuple[int, int]] = set()  # (episode, n) already drawn
        self._writers: list = []
        self._flushers: list[_Flusher] = []
        self.counts = dict.fromkeys(TOPICS, 0)
        self.counts["robot_tf"] = 0  # of counts["tf"], the robot's own (on_tf)

    # ------------------------------------------------------------------ sinks

    def record(self, path: str | Path, flush_s: float = FLUSH_S):
        """Write every channel to the MCAP file ``path`` (replaced if it exists) until
        :meth:`close`, its chunks flushed to the file every ``flush_s`` seconds: a recorder
        killed before :meth:`close` leaves a file readable to its last flush."""
        if not flush_s > 0:
            raise ValueError(f"flush_s must be positive, got {flush_s!r}")
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        writer = foxglove.open_mcap(str(path), allow_overwrite=True, context=self.context)
        self._writers.append(writer)
        self._flushers.append(_Flusher(writer, flush_s))
        return writer

    def close(self) -> None:
        for f in self._flushers:  # before the writers close: no flush of a closed writer
            f.stop()
        self._flushers.clear()
        for w in self._writers:
            w.close()
        self._writers.clear()

    def __del__(self) -> None:
        # the flushers hold the writers, which before them closed (footer and summary) when the
        # view was collected without close(); a view dropped so still finishes its files
        try:
            self.close()
        except Exception:  # noqa: BLE001, S110 - interpreter shutdown: nothing left to tell
            pass

    # ------------------------------------------------------------------ inputs

    def on_obs(self, obs: protocol.Observation) -> None:
        """Camera, ``odom`` → ``base_link``, pose and path of one observation; its scan when it
        has one, and the monitor's zones when it has a scan or a verdict."""
        x, y, yaw = obs.odom.x, obs.odom.y, obs.odom.yaw
        t, ns = stamp_of(obs.stamp), _ns(obs.stamp)
        with self._lock:
            if obs.episode != self._episode or (self._steps and obs.step < next(
                    reversed(self._steps))):
                self._episode = obs.episode
                self._path.clear()
                self._steps.clear()
            self._path.append((x, y, yaw))
            del self._path[: max(0, len(self._path) - self._path_len)]
            self._steps[obs.step] = (obs.stamp, (x, y, yaw))
            while len(self._steps) > self._remember:
                self._steps.popitem(last=False)
            path = list(self._path) if len(self._path) % self._path_every == 1 % \
                self._path_every else None
            self.camera.log(CompressedImage(timestamp=t, frame_id=CAMERA_FRAME,
                                            data=obs.image.data, format=obs.image.encoding),
                            log_time=ns)
            if time.monotonic() - self._robot_odom_at > ROBOT_TF_HOLD_S:  # no robot tree: ours
                self.tf.log(FrameTransforms(transforms=[FrameTransform(
                    timestamp=t, parent_frame_id=FIXED_FRAME, child_frame_id=ROBOT_FRAME,
                    translation=Vector3(x=x, y=y, z=0.0), rotation=_yaw_quat(yaw))]),
                    log_time=ns)
                self.counts["tf"] += 1
            self.pose.log(PoseInFrame(timestamp=t, frame_id=FIXED_FRAME, pose=_pose(x, y, yaw)),
                          log_time=ns)
            if path is not None:
                self.path.log(PosesInFrame(timestamp=t, frame_id=FIXED_FRAME,
                                           poses=[_pose(*p) for p in path]), log_time=ns)
                # the body rides with the path: a client that joins late gets it within
                # path_every steps, and a recording does not repeat it every step
                self.model.log(robot_body(t, ROBOT_FRAME), log_time=ns)
                self.counts["path"] += 1
                self.counts["model"] += 1
            self.status.log(status_row(obs), log_time=ns)
            for k in ("camera", "pose", "status"):
                self.counts[k] += 1
            if obs.scan is not None:
                self.scan.log(laser_scan(obs.scan, t, ROBOT_FRAME), log_time=ns)
                self.counts["scan"] += 1
            if obs.proximity is not None:
                self.ir.log(ir_rays(obs.proximity, t, ROBOT_FRAME), log_time=ns)
                self.counts["ir"] += 1
            # a step with neither comes from a bridge with no LiDAR, hence no monitor: rings
            # there would claim a check that never ran ("stop: no scan" has a verdict, is drawn)
            if obs.scan is not None or obs.monitor:
                self.zones.log(monitor_zones(obs.monitor, t, ROBOT_FRAME, self._zones),
                               log_time=ns)
                self.counts["zones"] += 1

    def on_tf(self, msg: protocol.TfMessage) -> None:
        """The robot's own transforms (/tf, or its whole /tf_static tree) on ``/tf``, each at
        its own stamp; its ``odom`` → ``base_link`` stops the one derived from odometry."""
        edges = [FrameTransform(timestamp=stamp_of(e.stamp), parent_frame_id=e.parent,
                                child_frame_id=e.child,
                                translation=Vector3(x=e.translation[0], y=e.translation[1],
                                                    z=e.translation[2]),
                                rotation=Quaternion(x=e.rotation[0], y=e.rotation[1],
                                                    z=e.rotation[2], w=e.rotation[3]))
                 for e in msg.transforms]
        if not edges:
            return
        with self._lock:
            if any((e.parent, e.child) == (FIXED_FRAME, ROBOT_FRAME) for e in msg.transforms):
                self._robot_odom_at = time.monotonic()
            self.tf.log(FrameTransforms(transforms=edges),
                        log_time=_ns(msg.stamp) if msg.stamp > 0 else None)
            self.counts["tf"] += 1
            self.counts["robot_tf"] += 1

    def on_goal(self, goal: protocol.Goal) -> None:
        with self._lock:
            self.goal.log(CompressedImage(timestamp=stamp_of(goal.stamp), frame_id=CAMERA_FRAME,
                                          data=goal.image.data, format=goal.image.encoding),
                          log_time=_ns(goal.stamp) if goal.stamp > 0 else None)
            self.counts["goal"] += 1

    def on_report(self, report: protocol.PlanReport) -> bool:
        """Draw a decision once (reports are polled; the same (episode, n) comes many times).
        True when this report was new and drawn."""
        if report.status != "ok" or report.G is None or report.candidates is None:
            return False
        key = (report.episode, report.n)
        with self._lock:
            if key in self._decided:
                return False
            self._decided.add(key)
            seen = self._steps.get(report.step)
        when = seen[0] if seen else report.stamp
        t, ns = stamp_of(when), _ns(report.stamp if report.stamp > 0 else when)
        dt = report.plan.dt if report.plan is not None else self.dt
        futures = np.asarray(report.candidates)[:, 2:, :]  # (n, T_F, 2): drop a_{t-2}, a_{t-1}
        G = np.asarray(report.G, np.float64)
        lines = [_line(rollout(a, dt), c, 0.012, 0.02)
                 for a, c in zip(futures, _rank_colors(G), strict=True)]
        chosen = [_line(rollout(futures[report.chosen], dt), _CHOSEN, 0.02, 0.03)]
        if report.plan is not None:  # the executed head, thick
            chosen.append(_line(rollout(report.plan.actions, dt), _CHOSEN, 0.05, 0.04))
        text = (f"n={report.n} G={G[report.chosen]:.3f} precision={report.precision:.3f} "
                f"({report.policy_kind}/{report.world_model})"
                + (f"\nmonitor: {report.monitor}" if report.monitor else ""))
        update = SceneUpdate(entities=[
            SceneEntity(timestamp=t, frame_id=ROBOT_FRAME, id="candidates", lines=lines,
                        metadata=[]),
            SceneEntity(timestamp=t, frame_id=ROBOT_FRAME, id="chosen", lines=chosen,
                        texts=[TextPrimitive(pose=_pose(0.0, 0.0, 0.0), billboard=True,
                                             font_size=14.0, scale_invariant=True,
                                             color=_CHOSEN, text=text)]),
        ])
        with self._lock:
            self.plan.log(update, log_time=ns)
            self.efe.log(efe_row(report), log_time=ns)
            self.counts["plan"] += 1
            self.counts["efe"] += 1
            if report.imagined is not None:  # no frame: an imagined view is from no pose yet
                self.imagined.log(CompressedImage(timestamp=t, frame_id="",
                                                  data=report.imagined.data,
                                                  format=report.imagined.encoding),
                                  log_time=ns)
                self.counts["imagined"] += 1
        return True
