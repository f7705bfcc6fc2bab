"""``aifnav data import-bag`` on synthetic TurtleBot 4 recordings written with rosbags' Writer.

The recording is built so alignment can be checked independently of the importer: camera images
(15 Hz) are solid colors unique per image and sit ≥ 25 ms from every 5 Hz grid point; cmd_vel
(10 Hz) messages sit ≥ 30 ms from every step boundary and each is generated *for* a known step;
odometry (20 Hz, midway between grid points) follows a linear trajectory whose yaw crosses ±π;
the bumper is held for 0.45 s once and tapped once.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from aifnav import ros_msgs
from aifnav.cli import main as cli_main
from aifnav.data.bag import ImportConfig, bump_onsets, import_bag, parse_sizes
from aifnav.data.dataset import Dataset

T0_NS = 1_700_000_000 * 10**9  # bag clock of relative time 0
GRID0 = 0.1  # the first cmd_vel: every stream has data from here, so step 0 starts here
DURATION = 6.0
IMAGE_TOPIC = "/oakd/rgb/preview/image_raw"
SIZES = [(120, 160), (60, 80)]


def color(i: int) -> np.ndarray:
    return np.array([4 + 8 * (i % 30), 20 + 60 * (i // 30), 200 - i], np.uint8)


def pose(t):
    """Ground truth of the odometry: linear in t, yaw wrapping through ±π at t = 0.89 s, between
    the odom messages around the grid point 0.9 s."""
    t = np.asarray(t, np.float64)
    yaw = (np.pi - 0.4 * 0.89 + 0.4 * t + np.pi) % (2 * np.pi) - np.pi
    return np.stack([0.1 * t, 0.3 - 0.05 * t, yaw], axis=-1)


def command(k: int, j: int) -> tuple[float, float]:
    """The j-th command sent during step k (steps differ; messages within a step differ too)."""
    return 0.05 + 0.01 * k + 0.004 * j, 0.5 * math.sin(k) - 0.02 * j


@dataclass
class Recording:
    image_t: np.ndarray  # relative seconds
    cmd_t: np.ndarray
    cmd: np.ndarray  # (C, 2)
    cmd_step: np.ndarray  # (C,) the step each command was generated for (grid from GRID0)
    odom_t: np.ndarray
    bumps: list[float]  # onset times


SILENT_STEPS = (12, 13, 14)  # the operator lets go: no cmd_vel at all in these steps


def make_recording(seed: int = 0, gap: tuple[int, int] | None = None) -> Recording:
    rng = np.random.default_rng(seed)
    i = np.arange(int(DURATION * 15))
    image_t = np.maximum(0.0, i / 15 + rng.uniform(-0.008, 0.008, len(i)))
    if gap is not None:  # drop images gap[0] <= i < gap[1]
        image_t = np.where((i >= gap[0]) & (i < gap[1]), np.nan, image_t)
    cmd_t, cmd, cmd_step = [GRID0], [command(0, 0)], [0]
    for j in range(int((DURATION - 0.2) * 10)):
        t = GRID0 + 0.05 + 0.1 * j + rng.uniform(-0.02, 0.02)
        k = int((t - GRID0) // 0.2)
        if k in SILENT_STEPS:
            continue
        nth = sum(1 for s in cmd_step if s == k)
        cmd_t.append(t)
        cmd.append(command(k, nth))
        cmd_step.append(k)
    # half a period off the grid, so every odom value is an interpolation
    odom_t = 0.025 + 0.05 * np.arange(int(DURATION * 20)) + rng.uniform(-0.005, 0.005,
                                                                        int(DURATION * 20))
    odom_t[0] = 0.0  # the bag's first message: relative time 0 is T0_NS
    return Recording(image_t, np.array(cmd_t), np.array(cmd), np.array(cmd_step), odom_t,
                     [2.02, 4.52])


def hazard_messages(rec: Recording) -> list[tuple[float, list[int]]]:
    msgs = []
    for t in 0.02 + 0.1 * np.arange(int(DURATION * 10)):
        types: list[int] = []
        if 2.0 <= t <= 2.45:  # held bumper: repeated BUMP hazards, one contact
            types = [ros_msgs.BUMP]
        elif abs(t - 4.52) < 1e-6:  # a tap, reported with a backup-limit hazard alongside
            types = [ros_msgs.BACKUP_LIMIT, ros_msgs.BUMP]
        msgs.append((t, types))
    return msgs


def write_bag(path, rec: Recording, storage: StoragePlugin, image: str,
              stamped_cmd: bool = False, hazards: bool = True) -> None:
    ts = ros_msgs.typestore()
    msgs = []  # (rel t, connection key, bytes)
    for i, t in enumerate(rec.image_t):
        if np.isnan(t):
            continue
        rgb = np.broadcast_to(color(i), (50, 50, 3)).copy()  # OAK-D preview is square
        if image == "compressed":
            data = ros_msgs.encode_compressed_image(rgb, "jpeg", stamp=t)
        elif image == "rgb8-padded":
            data = ros_msgs.encode_image(rgb, "rgb8", stamp=t, row_padding=6)
        else:
            data = ros_msgs.encode_image(rgb, "bgr8", stamp=t)
        msgs.append((t, "img", data))
    for t, (v, w) in zip(rec.cmd_t, rec.cmd, strict=True):
        msgs.append((t, "cmd", ros_msgs.encode_twist(v, w, stamped=stamped_cmd, stamp=t)))
    for t, (x, y, yaw) in zip(rec.odom_t, pose(rec.odom_t), strict=True):
        msgs.append((t, "odom", ros_msgs.encode_odometry(x, y, yaw, 0.1, 0.4, stamp=t)))
    if hazards:
        for t, types in hazard_messages(rec):
            msgs.append((t, "haz", ros_msgs.encode_hazards(types, stamp=t)))
    msgs.sort(key=lambda m: m[0])
    img_type = ros_msgs.COMPRESSED_IMAGE if image == "compressed" else ros_msgs.IMAGE
    topic = IMAGE_TOPIC + ("/compressed" if image == "compressed" else "")
    with Writer(path, version=9, storage_plugin=storage) as writer:
        conns = {
            "img": writer.add_connection(topic, img_type, typestore=ts),
            "cmd": writer.add_connection("/cmd_vel", ros_msgs.TWIST_STAMPED if stamped_cmd
                                         else ros_msgs.TWIST, typestore=ts),
            "odom": writer.add_connection("/odom", ros_msgs.ODOMETRY, typestore=ts),
        }
        if hazards:
            conns["haz"] = writer.add_connection("/hazard_detection",
                                                 ros_msgs.HAZARD_DETECTION_VECTOR, typestore=ts)
        for t, key, data in msgs:
            writer.write(conns[key], T0_NS + int(round(t * 1e9)), data)


def identify(frames: np.ndarray, n_images: int) -> np.ndarray:
    """(N, H, W, 3) solid frames → index of the image color each shows."""
    palette = np.stack([color(i) for i in range(n_images)]).astype(np.float64)
    means = frames.reshape(len(frames), -1, 3).mean(axis=1)
    return np.argmin(((means[:, None] - palette[None]) ** 2).sum(-1), axis=1)


CASES = [
    pytest.param(StoragePlugin.SQLITE3, "rgb8-padded", False, id="sqlite3-image-rgb8-padded"),
    pytest.param(StoragePlugin.MCAP, "bgr8", False, id="mcap-image-bgr8"),
    pytest.param(StoragePlugin.SQLITE3, "compressed", True, id="sqlite3-compressed-stamped"),
    pytest.param(StoragePlugin.MCAP, "compressed", False, id="mcap-compressed"),
]


@pytest.mark.parametrize("storage,image,stamped", CASES)
def test_import_matches_recording(tmp_path, storage, image, stamped):
    rec = make_recording()
    write_bag(tmp_path / "bag", rec, storage, image, stamped_cmd=stamped)
    topic = IMAGE_TOPIC + ("/compressed" if image == "compressed" else "")
    import_bag(tmp_path / "bag", tmp_path / "ds", ImportConfig(image_topic=topic, sizes=SIZES))
    ds = Dataset.open(tmp_path / "ds")

    n = len(ds)
    assert n == 29  # floor((last image 5.93 s - 0.1 s) / 0.2 s)
    assert abs(n - DURATION * 5) <= 2
    assert ds.episodes.tolist() == [[0, n]]
    assert ds.pose_gt is None and ds.sizes == SIZES
    t = GRID0 + 0.2 * np.arange(n)
    np.testing.assert_allclose(ds.meta["step_times"], t, atol=1e-6)

    # frames: the latest image at or before t_k (images sit ≥ 25 ms from the grid)
    want_img = np.searchsorted(rec.image_t, t, side="right") - 1
    for hw in SIZES:
        frames = np.asarray(ds.frames(hw))
        assert frames.shape == (n, *hw, 3)
        np.testing.assert_array_equal(identify(frames, len(rec.image_t)), want_img)
    if image != "compressed":  # raw images arrive exactly; resizing a solid color keeps it
        np.testing.assert_array_equal(ds.frames((60, 80))[:, 30, 40], [color(i) for i in want_img])

    # actions: the mean of the commands generated for each step; zero when none were sent
    for k in range(n):
        sent = rec.cmd[rec.cmd_step == k]
        want = sent.mean(axis=0) if len(sent) else np.zeros(2)
        np.testing.assert_allclose(ds.actions[k], want, atol=1e-6, err_msg=f"step {k}")
    assert all((ds.actions[k] == 0).all() for k in SILENT_STEPS)
    assert (np.abs(ds.actions).sum(axis=1) > 0).sum() == n - len(SILENT_STEPS)

    # odometry interpolated at t_k, yaw across the ±π wrap
    want_odom = pose(t)
    np.testing.assert_allclose(ds.odom[:, :2], want_odom[:, :2], atol=1e-4)
    dyaw = (ds.odom[:, 2] - want_odom[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dyaw).max() < 1e-4
    assert (ds.odom[:, 2] > 3.0).any() and (ds.odom[:, 2] < -3.0).any()

    # collisions: one per bump onset, in the step it began (held bumper counted once)
    assert np.flatnonzero(ds.collision).tolist() == [9, 22]


def test_image_gap_splits_episodes(tmp_path):
    rec = make_recording(seed=1, gap=(46, 64))  # no images from 3.07 s to 4.2 s
    write_bag(tmp_path / "bag", rec, StoragePlugin.MCAP, "bgr8")
    import_bag(tmp_path / "bag", tmp_path / "ds", ImportConfig(image_topic=IMAGE_TOPIC,
                                                               sizes=[(60, 80)]))
    ds = Dataset.open(tmp_path / "ds")
    t0b = rec.image_t[64]  # the second episode starts at its first image
    n_a = int((rec.image_t[45] - GRID0) // 0.2)
    n_b = int((rec.image_t[-1] - t0b) // 0.2)
    assert (n_a, n_b) == (14, 8)
    assert ds.episodes.tolist() == [[0, n_a], [n_a, n_a + n_b]]
    t = np.concatenate([GRID0 + 0.2 * np.arange(n_a), t0b + 0.2 * np.arange(n_b)])
    np.testing.assert_allclose(ds.meta["step_times"], t, atol=1e-6)
    shown = identify(np.asarray(ds.frames((60, 80))), len(rec.image_t))
    valid = np.where(np.isnan(rec.image_t), np.inf, rec.image_t)
    want = np.searchsorted(np.sort(valid), t, side="right") - 1
    np.testing.assert_array_equal(shown, np.argsort(valid)[want])
    assert not set(shown) & set(range(46, 64))
    np.testing.assert_allclose(ds.odom[:, :2], pose(t)[:, :2], atol=1e-4)


def test_cli_import_and_latest_rule(tmp_path):
    rec = make_recording(seed=2)
    write_bag(tmp_path / "bag", rec, StoragePlugin.SQLITE3, "bgr8")
    rc = cli_main(["data", "import-bag", str(tmp_path / "bag"), "--out", str(tmp_path / "ds"),
                   "--sizes", "60x80", "--action", "latest"])
    assert rc == 0
    ds = Dataset.open(tmp_path / "ds")
    assert ds.sizes == [(60, 80)] and len(ds) == 29
    for k in range(len(ds)):
        sent = rec.cmd[rec.cmd_step == k]
        np.testing.assert_allclose(ds.actions[k], sent[-1] if len(sent) else 0.0, atol=1e-6)


def test_missing_required_topic_is_named(tmp_path):
    write_bag(tmp_path / "bag", make_recording(), StoragePlugin.SQLITE3, "bgr8")
    with pytest.raises(ValueError, match=r"odometry topic '/wheel_odom' is not in the bag.*/odom"):
        import_bag(tmp_path / "bag", tmp_path / "ds",
                   ImportConfig(image_topic=IMAGE_TOPIC, odom_topic="/wheel_odom"))
    with pytest.raises(ValueError, match=r"image topic '/oakd/rgb/preview/image_raw/compressed'"):
        import_bag(tmp_path / "bag", tmp_path / "ds",
                   ImportConfig(image_topic=IMAGE_TOPIC + "/compressed"))
    with pytest.raises(ValueError, match=r"cmd_vel topic '/odom' has type nav_msgs/msg/Odometry"):
        import_bag(tmp_path / "bag", tmp_path / "ds",
                   ImportConfig(image_topic=IMAGE_TOPIC, cmd_topic="/odom"))
    assert not (tmp_path / "ds").exists()
    rc = cli_main(["data", "import-bag", str(tmp_path / "bag"), "--out", str(tmp_path / "ds"),
                   "--cmd-topic", "/teleop/cmd_vel"])
    assert rc == 1 and not (tmp_path / "ds").exists()


def test_bag_without_hazards_imports_without_collisions(tmp_path, caplog):
    write_bag(tmp_path / "bag", make_recording(), StoragePlugin.MCAP, "bgr8", hazards=False)
    with caplog.at_level(logging.WARNING):
        import_bag(tmp_path / "bag", tmp_path / "ds",
                   ImportConfig(image_topic=IMAGE_TOPIC, sizes=[(60, 80)]))
    assert "'/hazard_detection' is not in the bag" in caplog.text
    assert Dataset.open(tmp_path / "ds").collision.sum() == 0


def test_bump_onsets_and_sizes():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 1.5, 1.6, 1.7])
    bumped = np.array([0, 1, 1, 0, 1, 1, 0, 0], bool)  # release+press = new contact
    np.testing.assert_allclose(bump_onsets(t, bumped, 0.5), [0.1, 0.4, 1.5])
    # a bumper whose hazards come with no bump-free message in between: a gap splits contacts
    np.testing.assert_allclose(bump_onsets(np.array([0.0, 0.1, 0.9]), np.ones(3, bool), 0.5),
                               [0.0, 0.9])
    assert parse_sizes("120x160, 60X80") == [(120, 160), (60, 80)]
    with pytest.raises(ValueError, match="'120-160'"):
        parse_sizes("120-160")
