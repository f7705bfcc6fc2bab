"""``aifnav data import-bag``: a TurtleBot 4 rosbag2 recording → an aifnav dataset.

Reads sqlite3 or MCAP bags (``rosbags.rosbag2.Reader`` handles both) holding the camera, cmd_vel,
odometry and (optionally) hazard topics, and resamples them onto the model's 5 Hz grid (dt = 0.2 s,
DESIGN §4), the rate the paper's teleop data has (Section IV-B):

- **clock**: every stream is timed by its bag receive timestamp, not its header stamp, so all
  streams share one clock (``cmd_vel`` is an unstamped Twist, and the recording host's clock need
  not be synchronised with the robot's).
- **episodes**: the image stream is cut where two consecutive images are more than ``max_gap``
  (1 s) apart; each piece is one episode.
- **grid**: an episode's step k is at ``t_k = t_0 + k·dt``, with ``t_0`` the later of the piece's
  first image and the first time every required stream (image, cmd_vel, odom) has published; a
  step is kept while ``t_k + dt`` is not after the piece's last image, so every action interval
  lies inside the recording.
- **frame** o_t: the latest image received at or before ``t_k``.
- **action** a_t (executed from frame t to t+1): the mean of the cmd_vel messages received in
  ``[t_k, t_k + dt)``, or ``--action latest`` for the last of them; zero when none arrived, since
  the Create 3 stops by its own watchdog when commands stop.
- **odometry** at t: (x, y) interpolated linearly between the odom messages around ``t_k``, yaw
  interpolated along the shorter arc; held at the first/last message outside them.
- **collision** at t: a bump *onset* (a ``BUMP`` hazard after none for ``bump_gap`` 0.5 s, the
  Create 3 repeats the hazard while the bumper stays pressed) received in ``[t_k, t_k + dt)`` —
  what ``collision.u1`` means ("a contact began during step t") and how the sim counts contacts.
- **scan** at t (optional, ``/scan``): the latest LaserScan received at or before ``t_k`` and no
  older than ``SCAN_MAX_AGE`` (0.5 s: under three of the A1M8's 5.5 Hz scans missed), turned into
  the base frame as the ros2 backend turns it (:func:`aifnav.ros_msgs.decode_scan_in_base`);
  none for that row when older. A scan that does not decode, or whose geometry differs from the
  first scan's (a dataset has one), is dropped with a warning, as the backend drops a bad one.

Frames are fitted to the 240×320 camera size (:func:`aifnav.ros_msgs.fit_camera`) and stored at
the requested sizes. The dataset is written atomically and has no ``pose_gt`` (a real robot has no
ground truth).
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aifnav import protocol, ros_msgs
from aifnav.presets import CAMERA_HW, DT
from aifnav.sim.lidar import MOUNT_X, MOUNT_YAW

log = logging.getLogger(__name__)

DEFAULT_IMAGE_TOPIC = "/oakd/rgb/preview/image_raw"
SCAN_MAX_AGE = 0.5  # s, the oldest scan a frame is paired with (see the module docstring)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"120x160,60x80"`` → [(120, 160), (60, 80)]."""
    sizes = []
    for part in text.split(","):
        try:
            h, w = (int(v) for v in part.strip().lower().split("x"))
        except ValueError:
            raise ValueError(f"--sizes: each size must be HxW, got {part!r} in {text!r}") from None
        if h <= 0 or w <= 0:
            raise ValueError(f"--sizes: sizes must be positive, got {part!r}")
        sizes.append((h, w))
    return sizes


@dataclass
class ImportConfig:
    image_topic: str = DEFAULT_IMAGE_TOPIC
    cmd_topic: str = "/cmd_vel"
    odom_topic: str = "/odom"
    hazard_topic: str | None = "/hazard_detection"  # None or absent from the bag: no collisions
    scan_topic: str | None = "/scan"  # None or absent from the bag: no scans
    scan_max_age: float = SCAN_MAX_AGE  # s
    # the LiDAR's (x, y, yaw) in the base frame: the TurtleBot 4's rplidar_link, as the backend's
    scan_mount: tuple[float, float, float] = (MOUNT_X, 0.0, MOUNT_YAW)
    rate: float = 1.0 / DT  # Hz
    sizes: list[tuple[int, int]] = field(default_factory=lambda: [(120, 160), (60, 80)])
    action: str = "mean"  # "mean" | "latest" cmd_vel within a step
    max_gap: float = 1.0  # s, image gap that splits episodes
    bump_gap: float = 0.5  # s, bump-free time that makes the next bump a new contact
    fit: str = "stretch"  # how camera frames become 240×320, see ros_msgs.fit_camera
    distro: str = ros_msgs.DEFAULT_DISTRO

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"rate must be positive, got {self.rate}")
        if self.action not in ("mean", "latest"):
            raise ValueError(f"action must be 'mean' or 'latest', got {self.action!r}")
        if not self.scan_max_age >= 0:
            raise ValueError(f"scan_max_age must be >= 0, got {self.scan_max_age}")


@dataclass
class Streams:
    """Everything but the pixels, times in seconds since the bag's first message."""

    image_t: np.ndarray  # (I,) sorted
    image_read: np.ndarray  # (I,) position of each (sorted) image in the reader's order
    cmd_t: np.ndarray  # (C,)
    cmd: np.ndarray  # (C, 2) v, w
    odom_t: np.ndarray  # (O,)
    odom: np.ndarray  # (O, 3) x, y, yaw
    bump_t: np.ndarray  # (K,) bump onsets
    t_base: int  # ns, bag time of 0.0
    scan_t: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (S,) sorted
    scans: list[protocol.Scan] = field(default_factory=list)  # (S,) in the base frame


@dataclass
class StepPlan:
    """The resampled dataset: which image each step shows and its action, odometry, collision."""

    episodes: list[tuple[int, int]]  # [start, end) step ranges
    times: np.ndarray  # (N,) t_k
    image_index: np.ndarray  # (N,) index into the image stream
    actions: np.ndarray  # (N, 2)
    odom: np.ndarray  # (N, 3)
    collision: np.ndarray  # (N,) bool
    scan_index: np.ndarray | None = None  # (N,) index into the scans, -1: none fresh enough


def _connection(reader, topic: str, allowed: tuple[str, ...], what: str):
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        have = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
        raise ValueError(f"{what} topic {topic!r} is not in the bag; it has: {have}")
    bad = [c.msgtype for c in conns if c.msgtype not in allowed]
    if bad:
        raise ValueError(f"{what} topic {topic!r} has type {bad[0]}, expected one of {allowed}")
    return conns


def read_streams(reader, cfg: ImportConfig) -> tuple[Streams, list]:
    """First pass: decode every small message, keep only the timestamps of images."""
    from tqdm import tqdm

    img_conns = _connection(reader, cfg.image_topic, (ros_msgs.IMAGE, ros_msgs.COMPRESSED_IMAGE),
                            "image")
    cmd_conns = _connection(reader, cfg.cmd_topic, (ros_msgs.TWIST, ros_msgs.TWIST_STAMPED),
                            "cmd_vel")
    odom_conns = _connection(reader, cfg.odom_topic, (ros_msgs.ODOMETRY,), "odometry")
    haz_conns = []
    if cfg.hazard_topic:
        try:
            haz_conns = _connection(reader, cfg.hazard_topic, (ros_msgs.HAZARD_DETECTION_VECTOR,),
                                    "hazard")
        except ValueError as exc:
            log.warning("%s; importing without collisions", exc)
    scan_conns = []
    if cfg.scan_topic:
        try:
            scan_conns = _connection(reader, cfg.scan_topic, (ros_msgs.LASER_SCAN,), "scan")
        except ValueError as exc:
            log.warning("%s; importing without scans", exc)
    kinds = {c.id: k for k, cs in (("img", img_conns), ("cmd", cmd_conns), ("odom", odom_conns),
                                   ("haz", haz_conns), ("scan", scan_conns)) for c in cs}
    rows: dict[str, list] = {"img": [], "cmd": [], "odom": [], "haz": [], "scan": []}
    bad_scans: list[str] = []
    conns = img_conns + cmd_conns + odom_conns + haz_conns + scan_conns
    total = sum(c.msgcount for c in conns)
    for conn, t_ns, raw in tqdm(reader.messages(connections=conns), total=total,
                                desc="scan bag", unit="msg"):
        kind = kinds[conn.id]
        if kind == "img":  # pixels wait for the second pass; remember the read order
            rows["img"].append((t_ns, len(rows["img"])))
        elif kind == "cmd":
            stamped = conn.msgtype == ros_msgs.TWIST_STAMPED
            rows["cmd"].append((t_ns, *ros_msgs.decode_twist(raw, stamped, cfg.distro)))
        elif kind == "odom":
            rows["odom"].append((t_ns, *ros_msgs.decode_odometry(raw, cfg.distro)[:3]))
        elif kind == "scan":
            try:
                rows["scan"].append((t_ns, ros_msgs.decode_scan_in_base(raw, cfg.scan_mount,
                                                                        cfg.distro)))
            except protocol.ProtocolError as exc:
                bad_scans.append(str(exc))
        else:
            rows["haz"].append((t_ns, ros_msgs.count_bumps(ros_msgs.decode_hazards(raw,
                                                                                  cfg.distro))))
    for kind, topic in (("img", cfg.image_topic), ("cmd", cfg.cmd_topic),
                        ("odom", cfg.odom_topic)):
        if not rows[kind]:
            raise ValueError(f"topic {topic!r} has no messages in the bag")
    for kind in rows:  # storages order by time already; a stable sort makes sure
        rows[kind].sort(key=lambda r: r[0])
    t_base = min(r[0][0] for r in rows.values() if r)

    def arr(kind: str, cols: int) -> tuple[np.ndarray, np.ndarray]:
        a = np.asarray([r[0] for r in rows[kind]], np.int64)
        vals = np.asarray([r[1:] for r in rows[kind]], np.float64).reshape(-1, cols)
        return (a - t_base) * 1e-9, vals

    image_t, read_order = arr("img", 1)
    cmd_t, cmd = arr("cmd", 2)
    odom_t, odom = arr("odom", 3)
    haz_t, bumps = arr("haz", 1)
    scan_t, scans = _one_geometry(rows["scan"], bad_scans, cfg.scan_topic)
    return Streams(image_t, read_order[:, 0].astype(np.int64), cmd_t, cmd, odom_t, odom,
                   bump_onsets(haz_t, bumps[:, 0] > 0, cfg.bump_gap), t_base,
                   (scan_t - t_base) * 1e-9, scans), img_conns


def _one_geometry(rows: list, bad: list[str], topic: str | None) -> tuple[np.ndarray, list]:
    """The (time-sorted) scans of the first scan's geometry, a dataset's one; the others and
    the ``bad`` ones (their errors) are dropped with a warning."""
    from aifnav.data.dataset import ScanGeometry

    if bad:
        log.warning("%s: %d scans dropped, not valid LaserScans; the first: %s", topic,
                    len(bad), bad[0])
    if not rows:
        return np.zeros(0, np.int64), []
    first = ScanGeometry.of(rows[0][1])
    keep, other = [], []
    for row in rows:
        try:
            first.check(row[1])
        except ValueError as exc:
            other.append(str(exc))
            continue
        keep.append(row)
    if other:
        log.warning("%s: %d of %d scans dropped, not of the first scan's geometry %s; the "
                    "first: %s", topic, len(other), len(rows), first, other[0])
    return np.asarray([t for t, _ in keep], np.int64), [scan for _, scan in keep]


def bump_onsets(t: np.ndarray, bumped: np.ndarray, gap: float) -> np.ndarray:
    """Times of hazard messages with a bump after ≥ ``gap`` s, or a bump-free message, without."""
    onsets, last, prev = [], -math.inf, False
    for ti, b in zip(t, bumped, strict=True):
        if b and (not prev or ti - last >= gap):
            onsets.append(ti)
        if b:
            last = ti
        prev = bool(b)
    return np.asarray(onsets, np.float64)


def interp_odom(odom_t: np.ndarray, odom: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(O,), (O, 3) odometry → (N, 3) at times ``t``; yaw unwrapped before, wrapped after."""
    yaw = np.unwrap(odom[:, 2])
    out = np.stack([np.interp(t, odom_t, odom[:, 0]), np.interp(t, odom_t, odom[:, 1]),
                    np.interp(t, odom_t, yaw)], axis=1)
    out[:, 2] = (out[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return out


def plan_steps(s: Streams, cfg: ImportConfig) -> StepPlan:
    """The 5 Hz grid of the module docstring over the streams."""
    dt = 1.0 / cfg.rate
    ready = max(s.image_t[0], s.cmd_t[0], s.odom_t[0])
    cuts = np.flatnonzero(np.diff(s.image_t) > cfg.max_gap) + 1
    pieces = np.split(np.arange(len(s.image_t)), cuts)
    episodes, times = [], []
    for piece in pieces:
        first, last = s.image_t[piece[0]], s.image_t[piece[-1]]
        t0 = max(first, ready)
        # 1e-9: a step whose interval ends exactly on the last image is kept despite rounding
        n = int(math.floor((last - t0) / dt + 1e-9)) if last >= t0 else 0
        if n <= 0:
            log.warning("skipping %.2f s of images from t=%.2f s: too short for one step",
                        last - first, first)
            continue
        start = sum(len(t) for t in times)
        times.append(t0 + dt * np.arange(n))
        episodes.append((start, start + n))
    if not episodes:
        raise ValueError(f"{cfg.image_topic!r}: no step of {dt} s fits where image, cmd_vel and "
                         "odom all have data")
    t = np.concatenate(times)
    # side='right' - 1: the latest message at or before t (ties count as received)
    image_index = np.searchsorted(s.image_t, t, side="right") - 1
    lo = np.searchsorted(s.cmd_t, t, side="left")
    hi = np.searchsorted(s.cmd_t, t + dt, side="left")
    actions = np.zeros((len(t), 2), np.float64)
    for k, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if b > a:
            actions[k] = s.cmd[a:b].mean(axis=0) if cfg.action == "mean" else s.cmd[b - 1]
    blo = np.searchsorted(s.bump_t, t, side="left")
    bhi = np.searchsorted(s.bump_t, t + dt, side="left")
    return StepPlan(episodes, t, image_index, actions, interp_odom(s.odom_t, s.odom, t), bhi > blo,
                    pair_scans(s.scan_t, t, cfg.scan_max_age))


def pair_scans(scan_t: np.ndarray, t: np.ndarray, max_age: float) -> np.ndarray:
    """(N,) index of the latest scan received at or before each ``t`` and at most ``max_age``
    s before it; -1 where there is none."""
    if not len(scan_t):
        return np.full(len(t), -1, np.int64)
    k = np.searchsorted(scan_t, t, side="right") - 1
    fresh = (k >= 0) & (t - scan_t[np.maximum(k, 0)] <= max_age)
    return np.where(fresh, k, -1)


def import_bag(bag: str | Path, out: str | Path, cfg: ImportConfig | None = None) -> Path:
    """Import ``bag`` (a rosbag2 directory, or one .db3/.mcap file) into the dataset ``out``."""
    from rosbags.rosbag2 import Reader
    from tqdm import tqdm

    from aifnav.data.dataset import DatasetWriter

    cfg = cfg or ImportConfig()
    with Reader(bag) as reader:
        streams, img_conns = read_streams(reader, cfg)
        plan = plan_steps(streams, cfg)
        meta = {"source": "rosbag2", "bag": str(Path(bag).resolve()), "image_topic":
                cfg.image_topic, "cmd_topic": cfg.cmd_topic, "odom_topic": cfg.odom_topic,
                "hazard_topic": cfg.hazard_topic, "action_rule": cfg.action, "fit": cfg.fit,
                "scan_topic": cfg.scan_topic, "scan_max_age": cfg.scan_max_age,
                "scan_mount": list(cfg.scan_mount),
                "bag_t0_ns": int(streams.t_base),
                "step_times": [round(float(t), 6) for t in plan.times]}
        ep_starts = {s for s, _ in plan.episodes}
        need = streams.image_read[plan.image_index]  # (N,) reader position of each step's image
        uses = np.bincount(need, minlength=len(streams.image_t))
        n, k, pending = len(need), 0, {}
        with DatasetWriter(out, cfg.sizes, meta=meta) as writer, \
                tqdm(total=n, desc="import frames", unit="step") as bar:
            for i, (conn, _, raw) in enumerate(reader.messages(connections=img_conns)):
                if k >= n:
                    break
                if uses[i] == 0:
                    continue
                if conn.msgtype == ros_msgs.COMPRESSED_IMAGE:
                    rgb = ros_msgs.decode_compressed_image(raw, cfg.distro)
                else:
                    rgb = ros_msgs.decode_image(raw, cfg.distro)
                # storages yield in time order, so pending holds one frame; it only grows for a
                # bag whose messages are stored out of order
                pending[i] = ros_msgs.fit_camera(rgb, CAMERA_HW, cfg.fit)
                while k < n and need[k] in pending:  # a stalled camera repeats a frame
                    if k in ep_starts:
                        writer.begin_episode()
                    j = plan.scan_index[k]
                    writer.add(pending[need[k]], plan.actions[k], plan.odom[k],
                               bool(plan.collision[k]), scan=streams.scans[j] if j >= 0 else None)
                    uses[need[k]] -= 1
                    if uses[need[k]] == 0:
                        del pending[need[k]]
                    k += 1
                    bar.update(1)
            if k != n:
                raise RuntimeError(f"{cfg.image_topic!r}: image stream ended at step {k} of {n}")
    log.info("wrote %s: %d steps in %d episodes, %d collisions, %d with a scan", out, n,
             len(plan.episodes), int(plan.collision.sum()), int((plan.scan_index >= 0).sum()))
    return Path(out)


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", help="rosbag2 directory (sqlite3 or MCAP), or a .db3/.mcap file")
    parser.add_argument("--out", required=True, help="dataset directory to write")
    parser.add_argument("--image-topic", default=None,
                        help=f"camera topic (default {DEFAULT_IMAGE_TOPIC}, "
                             "+ '/compressed' with --compressed)")
    parser.add_argument("--compressed", action="store_true",
                        help="default camera topic is the CompressedImage one (<topic>/compressed);"
                             " the message type itself is read from the bag")
    parser.add_argument("--cmd-topic", default="/cmd_vel", help="Twist or TwistStamped topic")
    parser.add_argument("--odom-topic", default="/odom")
    parser.add_argument("--hazard-topic", default="/hazard_detection",
                        help="HazardDetectionVector topic; '' for none (no collisions)")
    parser.add_argument("--scan-topic", default="/scan",
                        help="LaserScan topic; '' for none (no scans)")
    parser.add_argument("--scan-max-age", type=float, default=SCAN_MAX_AGE,
                        help="s, the oldest scan paired with a frame (older: none)")
    parser.add_argument("--rate", type=float, default=1.0 / DT, help="Hz of the dataset grid")
    parser.add_argument("--sizes", default="120x160,60x80", help="frame sizes to store, HxW,...")
    parser.add_argument("--action", choices=("mean", "latest"), default="mean",
                        help="cmd_vel within a step: their mean or the latest")
    parser.add_argument("--fit", choices=("stretch", "crop"), default="stretch",
                        help="how camera frames become 240x320")
    parser.add_argument("--distro", choices=sorted(ros_msgs.DISTROS),
                        default=ros_msgs.DEFAULT_DISTRO)


def run(args: argparse.Namespace) -> int:
    image_topic = args.image_topic or (DEFAULT_IMAGE_TOPIC + ("/compressed" if args.compressed
                                                              else ""))
    cfg = ImportConfig(image_topic=image_topic, cmd_topic=args.cmd_topic,
                       odom_topic=args.odom_topic, hazard_topic=args.hazard_topic or None,
                       scan_topic=args.scan_topic or None, scan_max_age=args.scan_max_age,
                       rate=args.rate, sizes=parse_sizes(args.sizes), action=args.action,
                       fit=args.fit, distro=args.distro)
    try:
        import_bag(args.bag, args.out, cfg)
    except (ValueError, FileNotFoundError) as exc:
        log.error("%s", exc)
        return 1
    return 0
