"""The one on-disk dataset format every trainer reads.

A dataset is a directory::

    meta.json               format, version, dt, frame sizes, episodes [[start, end), ...], extras
    frames_<H>x<W>.u8       uint8 (N, H, W, 3) RGB, raw, memory-mapped
    actions.f4              float32 (N, 2): a_t = (v, w) executed from frame t to frame t+1
    odom.f4                 float32 (N, 3): odometry (x, y, yaw) at frame t (never ground truth)
    collision.u1            uint8 (N,): a contact began during step t
    blocked.u1              uint8 (N,), optional: the bumper was pressed during step t (the robot
                            pushed against something: what /hazard_detection BUMP reports while
                            in contact; the bump modality's data, aifnav/models/worldmodel/bump.py)
    pose_gt.f4              float32 (N, 3), sim only: ground-truth pose, for coverage and eval
    scan.f4                 float32 (N, K), optional: the 2D LiDAR's ranges at frame t, in REP
                            117's form (``protocol.Scan``); a row of NaN: no scan for that frame
                            (REP 117's erroneous reading, never a stored range). Its geometry
                            (angles in the base frame, limits, the sensor's origin) is one for
                            the dataset, under ``"scan"`` in meta.json (:class:`ScanGeometry`)

Writes go to a sibling temporary directory that is renamed into place on ``close()``, so a crash
never leaves a half-written dataset under the final name, and an existing one is only replaced by
a complete one.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from aifnav import protocol

# below the data layer, so the ROS codecs that the bag importer uses resize without importing
# this package; importers of ``dataset.resize`` keep their name
from aifnav.image import resize  # noqa: F401

FORMAT = "aifnav-dataset"
VERSION = 1  # optional files (blocked, scan) are added without a new version: old readers skip them
SCAN_FILE = "scan.f4"
# a row's scan geometry must be the dataset's to this (rad, m): CDR holds float32, so one
# driver's scans repeat their values exactly; anything further apart is another sensor setup
GEOMETRY_TOL = 1e-6


@dataclass(frozen=True)
class ScanGeometry:
    """The LiDAR geometry of every scan in a dataset (:class:`aifnav.protocol.Scan` without its
    ranges): range i lies at ``angle_min + i * angle_increment`` from the robot's heading (the
    mount's yaw already added), measured from the sensor at ``origin`` (x, y in the base frame)."""

    num_ranges: int
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.num_ranges < 1:
            raise ValueError(f"scan geometry: num_ranges must be at least 1, got {self.num_ranges}")
        # the wire's rules, written once: a Scan of this geometry must be valid
        protocol.Scan(angle_min=self.angle_min, angle_increment=self.angle_increment,
                      range_min=self.range_min, range_max=self.range_max, origin=self.origin,
                      ranges=np.full(self.num_ranges, np.inf, np.float32))

    @classmethod
    def of(cls, scan) -> ScanGeometry:
        """The geometry of ``scan`` (a ``protocol.Scan`` or ``aifnav.sim.lidar.LidarScan``)."""
        ox, oy = scan.origin
        return cls(int(np.size(scan.ranges)), float(scan.angle_min),
                   float(scan.angle_increment), float(scan.range_min), float(scan.range_max),
                   (float(ox), float(oy)))

    @classmethod
    def from_json(cls, d: dict) -> ScanGeometry:
        return cls(**{**d, "origin": tuple(d["origin"])})

    def to_json(self) -> dict:
        return {**asdict(self), "origin": list(self.origin)}

    def angles(self) -> np.ndarray:
        """(K,) float64 angle of each range from the robot's heading, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.num_ranges)

    def check(self, scan) -> np.ndarray:
        """``scan``'s ranges as float32 (K,) if it has this geometry and REP 117's ranges, else a
        ValueError naming the field and the value."""
        ranges = np.asarray(scan.ranges)
        if ranges.shape != (self.num_ranges,):
            raise ValueError(f"scan.ranges must have shape ({self.num_ranges},), the dataset's "
                             f"scan geometry, got {ranges.shape}")
        want = asdict(self)
        for name in ("angle_min", "angle_increment", "range_min", "range_max"):
            got = float(getattr(scan, name))
            if not abs(got - want[name]) <= GEOMETRY_TOL:  # NaN fails too
                raise ValueError(f"scan.{name} must be the dataset's {want[name]}, got {got}")
        got = tuple(float(v) for v in scan.origin)
        if not all(abs(a - b) <= GEOMETRY_TOL for a, b in zip(got, self.origin, strict=True)):
            raise ValueError(f"scan.origin must be the dataset's {self.origin}, got {got}")
        return protocol.check_ranges("scan.ranges", ranges, self.range_min, self.range_max)


def frames_name(hw: tuple[int, int]) -> str:
    return f"frames_{hw[0]}x{hw[1]}.u8"


def publish(tmp: Path, out: Path) -> Path:
    """Rename the complete dataset ``tmp`` into place at ``out``; an existing dataset there is
    replaced only by the complete new one (never left half-written)."""
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
    return out


class DatasetWriter:
    """Append episodes frame by frame; ``close()`` publishes the dataset atomically.

    ``scan_geometry``: the one every scan must have (None: the first scan's)."""

    def __init__(self, out: str | Path, sizes: list[tuple[int, int]], meta: dict | None = None,
                 has_pose_gt: bool = False, scan_geometry: ScanGeometry | None = None) -> None:
        self.out = Path(out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", dir=self.out.parent))
        self.sizes = [tuple(int(v) for v in hw) for hw in sizes]
        self.meta = dict(meta or {})
        self.has_pose_gt = has_pose_gt
        self._frames = {hw: open(self.tmp / frames_name(hw), "wb") for hw in self.sizes}
        self._actions: list[np.ndarray] = []
        self._odom: list[np.ndarray] = []
        self._collision: list[int] = []
        self._blocked: list[int] = []
        self._pose_gt: list[np.ndarray] = []
        self.scan_geometry = scan_geometry
        self._scan = None  # scan.f4, opened at the first scan (earlier rows: NaN)
        self.episodes: list[list[int]] = []
        self._ep_start: int | None = None
        self.n = 0

    def begin_episode(self) -> None:
        if self._ep_start is not None:
            self.end_episode()
        self._ep_start = self.n

    def end_episode(self) -> None:
        if self._ep_start is not None and self.n > self._ep_start:
            self.episodes.append([self._ep_start, self.n])
        self._ep_start = None

    def add(self, rgb: np.ndarray, action, odom, collision: bool = False, pose_gt=None,
            blocked: bool | None = None, scan=None) -> None:
        """One frame ``rgb`` (H, W, 3) uint8, the action a_t taken after it, its odometry, and
        the LiDAR scan at it (a ``protocol.Scan`` or ``LidarScan``; None: none for this frame).

        A row refused (a ValueError) leaves the writer as it was, so the caller may go on."""
        # everything that can refuse the row comes before the first byte of it is written
        action = np.asarray(action, np.float32).reshape(2)
        odom = np.asarray(odom, np.float32).reshape(3)
        geometry = ranges = None
        if scan is not None:
            geometry = self.scan_geometry or ScanGeometry.of(scan)
            ranges = geometry.check(scan)
        if self._ep_start is None:
            self.begin_episode()
        for hw, fh in self._frames.items():
            fh.write(np.ascontiguousarray(resize(rgb, hw), dtype=np.uint8).tobytes())
        self._actions.append(action)
        self._odom.append(odom)
        self._add_scan(geometry, ranges)
        self._collision.append(int(bool(collision)))
        if blocked is not None:
            self._blocked.append(int(bool(blocked)))
        if self.has_pose_gt:
            self._pose_gt.append(np.asarray(pose_gt, np.float32).reshape(3))
        self.n += 1

    def _add_scan(self, geometry: ScanGeometry | None, ranges: np.ndarray | None) -> None:
        if ranges is not None and self._scan is None:
            self.scan_geometry = geometry
            self._scan = open(self.tmp / SCAN_FILE, "wb")
            self._scan.write(np.full((self.n, geometry.num_ranges), np.nan, np.float32).tobytes())
        if self._scan is None:
            return
        if ranges is None:
            ranges = np.full(self.scan_geometry.num_ranges, np.nan, np.float32)
        self._scan.write(ranges.tobytes())

    def _files(self) -> list:
        return [*self._frames.values(), *([self._scan] if self._scan is not None else [])]

    def close(self) -> Path:
        self.end_episode()
        for fh in self._files():
            fh.flush()
            os.fsync(fh.fileno())
            fh.close()
        np.asarray(self._actions, np.float32).reshape(-1, 2).tofile(self.tmp / "actions.f4")
        np.asarray(self._odom, np.float32).reshape(-1, 3).tofile(self.tmp / "odom.f4")
        np.asarray(self._collision, np.uint8).tofile(self.tmp / "collision.u1")
        if self._blocked:
            if len(self._blocked) != self.n:
                raise ValueError(f"blocked given for {len(self._blocked)} of {self.n} frames: "
                                 f"give it for every frame or none")
            np.asarray(self._blocked, np.uint8).tofile(self.tmp / "blocked.u1")
        if self.has_pose_gt:
            np.asarray(self._pose_gt, np.float32).reshape(-1, 3).tofile(self.tmp / "pose_gt.f4")
        meta = {
            "format": FORMAT, "version": VERSION, "num_steps": self.n,
            "sizes": [list(hw) for hw in self.sizes], "episodes": self.episodes,
            "has_pose_gt": self.has_pose_gt, "dt": 0.2, **self.meta,
        }
        if self._scan is not None:  # after the caller's meta: the file's shape depends on it
            meta["scan"] = self.scan_geometry.to_json()
        (self.tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        return publish(self.tmp, self.out)

    def abort(self) -> None:
        for fh in self._files():
            fh.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclass
class Dataset:
    """A dataset opened read-only; frames are memory-mapped, the rest is small and loaded."""

    root: Path
    meta: dict
    actions: np.ndarray  # (N, 2)
    odom: np.ndarray  # (N, 3)
    collision: np.ndarray  # (N,)
    pose_gt: np.ndarray | None  # (N, 3)
    episodes: np.ndarray  # (E, 2) [start, end)
    blocked: np.ndarray | None = None  # (N,), when recorded
    scan: np.ndarray | None = None  # (N, K) float32 ranges, memory-mapped; NaN rows: no scan
    scan_geometry: ScanGeometry | None = None

    @property
    def has_scan(self) -> np.ndarray:
        """(N,) bool: which frames have a scan (all False in a dataset without scans)."""
        if self.scan is None:
            return np.zeros(len(self.actions), bool)
        return ~np.isnan(self.scan).all(axis=1)

    @property
    def bumps(self) -> np.ndarray:
        """The bump modality's flags (N,): ``blocked`` where recorded, else the onsets."""
        return self.blocked if self.blocked is not None else self.collision

    @classmethod
    def open(cls, root: str | Path) -> Dataset:
        root = Path(root)
        meta_path = root / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"{root} is not an aifnav dataset (no meta.json)")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{meta_path}: format must be {FORMAT!r}, got {meta.get('format')!r}")
        n = int(meta["num_steps"])

        def load(name: str, dtype, shape):
            return np.fromfile(root / name, dtype=dtype).reshape(shape)

        pose = load("pose_gt.f4", np.float32, (n, 3)) if meta.get("has_pose_gt") else None
        blocked = (load("blocked.u1", np.uint8, (n,)) if (root / "blocked.u1").is_file()
                   else None)
        geometry = scan = None
        if "scan" in meta:  # datasets written before scans were recorded have none
            geometry = ScanGeometry.from_json(meta["scan"])
            shape = (n, geometry.num_ranges)
            size = (root / SCAN_FILE).stat().st_size
            if size != 4 * shape[0] * shape[1]:
                raise ValueError(f"{root / SCAN_FILE}: {size} bytes, meta.json's scan geometry "
                                 f"says float32 {shape}")
            scan = np.memmap(root / SCAN_FILE, dtype=np.float32, mode="r", shape=shape)
        return cls(root, meta, load("actions.f4", np.float32, (n, 2)),
                   load("odom.f4", np.float32, (n, 3)), load("collision.u1", np.uint8, (n,)),
                   pose, np.asarray(meta["episodes"], np.int64).reshape(-1, 2), blocked, scan,
                   geometry)

    def __len__(self) -> int:
        return int(self.meta["num_steps"])

    @property
    def sizes(self) -> list[tuple[int, int]]:
        return [tuple(hw) for hw in self.meta["sizes"]]

    def frames(self, hw: tuple[int, int]) -> np.ndarray:
        """(N, H, W, 3) uint8, memory-mapped."""
        hw = tuple(hw)
        if hw not in self.sizes:
            raise KeyError(f"dataset {self.root} has frames at {self.sizes}, not {hw}")
        return np.memmap(self.root / frames_name(hw), dtype=np.uint8, mode="r",
                         shape=(len(self), hw[0], hw[1], 3))
