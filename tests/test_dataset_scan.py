"""The 2D LiDAR scan in datasets (issue 22): written and read per row with one geometry per
dataset, recorded by ``aifnav collect`` in the sim and paired with frames by ``import-bag``."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from aifnav import protocol, ros_msgs
from aifnav.data.bag import SCAN_MAX_AGE, ImportConfig, import_bag
from aifnav.data.collect import collect
from aifnav.data.dataset import Dataset, DatasetWriter, ScanGeometry
from aifnav.sim import lidar as L
from aifnav.sim.layout import ROOM_L, ROOM_W

DEG = 2 * math.pi / 360
HW = (6, 8)


def _scan(ranges, angle_min=-math.pi, **kw) -> protocol.Scan:
    return protocol.Scan(angle_min=angle_min, angle_increment=DEG, range_min=0.15,
                         range_max=12.0, ranges=np.asarray(ranges, np.float32),
                         origin=(L.MOUNT_X, 0.0), **kw)


def _rgb(i: int) -> np.ndarray:
    return np.full((*HW, 3), 10 * i, np.uint8)


def _wall_distances(pose, geometry: ScanGeometry) -> np.ndarray:
    """(K,) distance along each ray from the sensor at ``pose`` to the room's outer walls (the
    furniture stands inside them, so no return may lie beyond)."""
    x, y, yaw = (float(v) for v in pose)
    ox = x + math.cos(yaw) * geometry.origin[0] - math.sin(yaw) * geometry.origin[1]
    oy = y + math.sin(yaw) * geometry.origin[0] + math.cos(yaw) * geometry.origin[1]
    th = yaw + geometry.angles()
    c, s = np.cos(th), np.sin(th)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (ROOM_W - ox) / c, np.where(c < 0, -ox / c, np.inf))
        ty = np.where(s > 0, (ROOM_L - oy) / s, np.where(s < 0, -oy / s, np.inf))
    return np.minimum(tx, ty)


def _beyond_walls(ranges: np.ndarray, walls: np.ndarray) -> float:
    """Fraction of finite returns more than the noise (5 σ) behind the outer walls."""
    finite = np.isfinite(ranges)
    return float(np.mean(ranges[finite] > walls[finite] * (1 + 5 * L.NOISE_FRAC) + 0.01))


def test_a_collected_sim_dataset_scans_the_walls_seen_from_the_true_pose(tmp_path):
    collect(tmp_path / "ds", episodes=1, steps=30, seed=3, sizes=[(30, 40)], progress=False)
    ds = Dataset.open(tmp_path / "ds")
    g = ds.scan_geometry
    assert g == ScanGeometry(L.NUM_RAYS, -math.pi, DEG, L.RANGE_MIN, L.RANGE_MAX, (L.MOUNT_X, 0.0))
    assert ds.scan.shape == (30, 360) and ds.has_scan.all()
    assert np.isfinite(ds.scan).mean() > 0.95  # a 4.7 × 6.3 m room is well within 12 m
    for i in range(len(ds)):
        walls = _wall_distances(ds.pose_gt[i], g)
        r = ds.scan[i]
        assert _beyond_walls(r, walls) == 0.0, f"row {i}: returns behind the walls"
        # between the furniture a good share of the rays reach the walls themselves
        assert np.mean(np.abs(r - walls) < 0.03 * walls + 0.02) > 0.25, f"row {i}"
        # coarse, yet it tells the frame: the scan read a quarter turn off sees through walls
        turned = _wall_distances(ds.pose_gt[i] + np.array([0, 0, math.pi / 2]), g)
        assert _beyond_walls(r, turned) > 0.05, f"row {i}"


def test_scans_round_trip_with_rows_without_one(tmp_path):
    ranges = np.linspace(0.2, 11.0, 360).astype(np.float32)
    ranges[[5, 6]] = np.inf  # no return
    ranges[7] = -np.inf  # too close
    scans = [None, _scan(ranges), _scan(ranges[::-1]), None]
    with DatasetWriter(tmp_path / "ds", [HW]) as w:
        for i, scan in enumerate(scans):
            if i == 2:
                w.begin_episode()
            w.add(_rgb(i), (0.1, 0.0), (0, 0, 0), scan=scan)
    ds = Dataset.open(tmp_path / "ds")
    assert ds.scan_geometry == ScanGeometry.of(scans[1]) and ds.scan_geometry.num_ranges == 360
    assert ds.meta["scan"]["origin"] == [L.MOUNT_X, 0.0]
    assert ds.has_scan.tolist() == [False, True, True, False]
    assert np.isnan(ds.scan[[0, 3]]).all()
    np.testing.assert_array_equal(ds.scan[1], ranges)  # ±inf kept exactly
    np.testing.assert_array_equal(ds.scan[2], ranges[::-1])
    assert ds.scan_geometry.angles()[0] == -math.pi and ds.episodes.tolist() == [[0, 2], [2, 4]]


def test_a_dataset_written_before_scans_loads_without_them(tmp_path):
    root = tmp_path / "old"  # the files of a version-1 dataset, written by hand
    root.mkdir()
    n = 3
    (root / "meta.json").write_text(json.dumps({
        "format": "aifnav-dataset", "version": 1, "num_steps": n, "sizes": [list(HW)],
        "episodes": [[0, n]], "has_pose_gt": False, "dt": 0.2}))
    np.zeros((n, *HW, 3), np.uint8).tofile(root / f"frames_{HW[0]}x{HW[1]}.u8")
    np.zeros((n, 2), np.float32).tofile(root / "actions.f4")
    np.zeros((n, 3), np.float32).tofile(root / "odom.f4")
    np.zeros(n, np.uint8).tofile(root / "collision.u1")
    ds = Dataset.open(root)
    assert ds.scan is None and ds.scan_geometry is None and not ds.has_scan.any()
    assert len(ds) == n and ds.frames(HW).shape == (n, *HW, 3)
    # the writer without scans writes what it wrote before: no scan file, no scan geometry
    with DatasetWriter(tmp_path / "new", [HW]) as w:
        w.add(_rgb(0), (0, 0), (0, 0, 0))
    assert not (tmp_path / "new" / "scan.f4").exists()
    assert "scan" not in Dataset.open(tmp_path / "new").meta


def test_a_bad_scan_is_refused_naming_the_field_and_nothing_written_is_lost(tmp_path):
    good = np.full(360, 3.0, np.float32)
    nan = good.copy()
    nan[3] = np.nan
    far = good.copy()
    far[0] = 20.0
    sim = L.LidarScan(-math.pi, DEG, nan)  # the sim's own type: nothing validated it before
    with DatasetWriter(tmp_path / "ds", [HW]) as w:
        with pytest.raises(ValueError, match=r"scan\.ranges\[3\]: NaN.*got nan"):
            w.add(_rgb(0), (0, 0), (0, 0, 0), scan=sim)  # the first scan: no geometry yet
        w.add(_rgb(1), (0.1, 0), (0, 0, 0), scan=_scan(good))
        for bad, match in [
                (L.LidarScan(-math.pi, DEG, nan), r"scan\.ranges\[3\]: NaN"),
                (_scan(good[:359]), r"scan\.ranges must have shape \(360,\).*got \(359,\)"),
                (_scan(good, angle_min=0.0), r"scan\.angle_min must be the dataset's -3\.14"
                                             r".*got 0\.0"),
                (L.LidarScan(-math.pi, DEG, far), r"scan\.ranges\[0\]: outside.*got 20\.0")]:
            with pytest.raises(ValueError, match=match):
                w.add(_rgb(9), (0.9, 0), (0, 0, 0), scan=bad)
        assert w.n == 1
        w.add(_rgb(2), (0.2, 0), (0, 0, 0), scan=_scan(good * 2))
    ds = Dataset.open(tmp_path / "ds")
    assert len(ds) == 2 and ds.episodes.tolist() == [[0, 2]]
    np.testing.assert_allclose(ds.actions[:, 0], [0.1, 0.2])
    np.testing.assert_array_equal(ds.frames(HW)[:, 0, 0, 0], [10, 20])
    np.testing.assert_array_equal(ds.scan, [good, good * 2])
    with pytest.raises(ValueError, match="angle_increment"):
        ScanGeometry(360, 0.0, 0.0, 0.15, 12.0)


def test_collect_own_rows_carry_the_scan_of_their_frame(tmp_path):
    from aifnav.eval.own import EpisodeRecorder

    rec = EpisodeRecorder()
    rec.begin(4)
    scans = [_scan(np.full(360, 1.0 + t, np.float32)) for t in range(2)] + [None]
    for t, scan in enumerate(scans):
        rec.on_obs(protocol.Observation(
            episode=4, step=t, stamp=0.2 * t, image=protocol.Image.from_array(_rgb(t), "png"),
            odom=protocol.Pose2D(x=0.0, y=0.0, yaw=0.0), action=(0.1 * t, 0.0), scan=scan))
    with DatasetWriter(tmp_path / "ds", [HW]) as w:
        for frame, action, odom, bump, scan in rec.rows(3):
            w.add(frame, action, odom, collision=bump, scan=scan)
    ds = Dataset.open(tmp_path / "ds")  # row t: frame t and its scan, the command after it
    assert len(ds) == 2 and ds.actions[:, 0].tolist() == pytest.approx([0.1, 0.2])
    np.testing.assert_array_equal(ds.scan[:, 0], [1.0, 2.0])


# ------------------------------------------------------------------ import-bag

IMAGE_TOPIC = "/oakd/rgb/preview/image_raw"
T0_NS = 1_700_000_000 * 10**9
DURATION = 3.0
SCAN_GAP = (1.2, 2.3)  # s: the LiDAR stalls, so rows from 1.7 s to 2.3 s have no fresh scan
BAD_SCAN_T = 2.35  # a scan with a NaN: dropped, so the step at 2.41 s has none


def _scan_times() -> np.ndarray:
    t = 0.05 + np.arange(0, DURATION, 1 / 5.5)
    return t[(t < SCAN_GAP[0]) | (t >= SCAN_GAP[1])]


def _laser_ranges(j: int) -> np.ndarray:
    """Scan j's ranges (laser frame): j everywhere but ray 0, so each scan is known by them."""
    r = np.full(360, 1.0 + 0.1 * j, np.float32)
    r[0] = np.inf
    return r


def _write_bag(path) -> None:
    ts = ros_msgs.typestore()
    msgs = []
    for i, t in enumerate(np.arange(int(DURATION * 15)) / 15 + 0.01):
        rgb = np.full((8, 8, 3), i, np.uint8)
        msgs.append((t, "img", ros_msgs.encode_image(rgb, "rgb8", stamp=t)))
    for t in np.arange(int(DURATION * 10)) / 10:
        msgs.append((t, "cmd", ros_msgs.encode_twist(0.1, 0.2)))
    for t in np.arange(int(DURATION * 20)) / 20:
        msgs.append((t, "odom", ros_msgs.encode_odometry(0.1 * t, 0.0, 0.0, stamp=t)))
    for j, t in enumerate(_scan_times()):
        msgs.append((t, "scan", ros_msgs.encode_scan(_laser_ranges(j), -math.pi, DEG, stamp=t)))
    bad = _laser_ranges(99)
    bad[10] = np.nan
    msgs.append((BAD_SCAN_T, "scan", ros_msgs.encode_scan(bad, -math.pi, DEG, stamp=BAD_SCAN_T)))
    msgs.sort(key=lambda m: m[0])
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {"img": writer.add_connection(IMAGE_TOPIC, ros_msgs.IMAGE, typestore=ts),
                 "cmd": writer.add_connection("/cmd_vel", ros_msgs.TWIST, typestore=ts),
                 "odom": writer.add_connection("/odom", ros_msgs.ODOMETRY, typestore=ts),
                 "scan": writer.add_connection("/scan", ros_msgs.LASER_SCAN, typestore=ts)}
        for t, key, data in msgs:
            writer.write(conns[key], T0_NS + int(round(t * 1e9)), data)


def test_import_bag_pairs_each_frame_with_the_latest_fresh_scan(tmp_path, caplog):
    _write_bag(tmp_path / "bag")
    with caplog.at_level(logging.WARNING):
        import_bag(tmp_path / "bag", tmp_path / "ds",
                   ImportConfig(image_topic=IMAGE_TOPIC, sizes=[HW], hazard_topic=None))
    assert "1 scans dropped, not valid LaserScans" in caplog.text and "NaN" in caplog.text
    ds = Dataset.open(tmp_path / "ds")
    # the backend's conversion: the mount's quarter turn added, its (x, y) the origin
    g = ds.scan_geometry
    assert g.angle_min == pytest.approx(-math.pi / 2) and g.origin == (L.MOUNT_X, 0.0)
    assert g.angle_increment == pytest.approx(DEG) and g.num_ranges == 360
    scan_t = _scan_times()
    paired, stale, none = 0, 0, 0
    for k, t in enumerate(ds.meta["step_times"]):  # step times are from the first message, 0 s
        j = int(np.searchsorted(scan_t, t, side="right")) - 1
        if j < 0 or t - scan_t[j] > SCAN_MAX_AGE:  # none yet, or stale (the LiDAR stalled)
            assert not ds.has_scan[k], f"step {k} at {t:.2f} s: a stale scan paired"
            stale, none = stale + (j >= 0), none + 1
            continue
        paired += 1
        np.testing.assert_array_equal(ds.scan[k], _laser_ranges(j), err_msg=f"step {k}")
    assert stale >= 2 and (~ds.has_scan).sum() == none and paired == len(ds) - none > 8
    # no scan topic asked for: no scans
    import_bag(tmp_path / "bag", tmp_path / "none",
               ImportConfig(image_topic=IMAGE_TOPIC, sizes=[HW], scan_topic=None))
    assert Dataset.open(tmp_path / "none").scan is None
