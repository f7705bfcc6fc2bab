"""The dataset format (aifnav/data/dataset.py) and its training windows (aifnav/data/windows.py)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from aifnav.data.dataset import Dataset, DatasetWriter, resize
from aifnav.data.windows import (
    POLICY_WINDOWS,
    WORLD_MODEL_WINDOWS,
    Windowing,
    WindowView,
    split_episodes,
)

SIZES = [(8, 10), (4, 5)]


def write(root, episodes=(5, 7), seed=0, pose_gt=True, meta=None):
    """A small dataset with random content; returns what went in."""
    rng = np.random.default_rng(seed)
    n = sum(episodes)
    data = {
        "rgb": rng.integers(0, 256, (n, 8, 10, 3), dtype=np.uint8),
        "actions": rng.normal(size=(n, 2)).astype(np.float32),
        "odom": rng.normal(size=(n, 3)).astype(np.float32),
        "collision": rng.random(n) < 0.3,
        "pose_gt": rng.normal(size=(n, 3)).astype(np.float32),
    }
    with DatasetWriter(root, SIZES, meta=meta, has_pose_gt=pose_gt) as w:
        i = 0
        for length in episodes:
            w.begin_episode()
            for _ in range(length):
                w.add(data["rgb"][i], data["actions"][i], data["odom"][i], data["collision"][i],
                      pose_gt=data["pose_gt"][i] if pose_gt else None)
                i += 1
    return data


def test_round_trip(tmp_path):
    data = write(tmp_path / "ds", meta={"source": "unit", "coverage": 0.5})
    ds = Dataset.open(tmp_path / "ds")
    assert len(ds) == 12 and ds.sizes == SIZES
    assert ds.episodes.tolist() == [[0, 5], [5, 12]]
    np.testing.assert_array_equal(ds.frames((8, 10)), data["rgb"])
    np.testing.assert_array_equal(ds.frames((4, 5)), np.stack([resize(f, (4, 5))
                                                               for f in data["rgb"]]))
    np.testing.assert_array_equal(ds.actions, data["actions"])
    np.testing.assert_array_equal(ds.odom, data["odom"])
    np.testing.assert_array_equal(ds.collision, data["collision"].astype(np.uint8))
    np.testing.assert_array_equal(ds.pose_gt, data["pose_gt"])
    assert ds.meta["source"] == "unit" and ds.meta["coverage"] == 0.5 and ds.meta["dt"] == 0.2
    frames = ds.frames((4, 5))
    with pytest.raises(ValueError):  # memory-mapped read-only
        frames[0, 0, 0, 0] = 1
    with pytest.raises(KeyError, match=r"has frames at \[\(8, 10\), \(4, 5\)\], not \(6, 6\)"):
        ds.frames((6, 6))
    write(tmp_path / "nogt", pose_gt=False)
    assert Dataset.open(tmp_path / "nogt").pose_gt is None
    assert not (tmp_path / "nogt" / "pose_gt.f4").exists()


def test_an_exception_mid_write_leaves_no_dataset(tmp_path):
    with pytest.raises(RuntimeError, match="camera died"):
        with DatasetWriter(tmp_path / "ds", SIZES) as w:
            w.add(np.zeros((8, 10, 3), np.uint8), (0, 0), (0, 0, 0))
            raise RuntimeError("camera died")
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its temporary directory


def test_an_exception_mid_rewrite_keeps_the_old_dataset(tmp_path):
    old = write(tmp_path / "ds", seed=1)
    with pytest.raises(RuntimeError):
        with DatasetWriter(tmp_path / "ds", SIZES) as w:
            w.add(np.zeros((8, 10, 3), np.uint8), (9, 9), (0, 0, 0))
            raise RuntimeError("operator pressed ctrl-c")
    ds = Dataset.open(tmp_path / "ds")
    np.testing.assert_array_equal(ds.actions, old["actions"])
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


CRASH = textwrap.dedent("""
    import os, sys
    import numpy as np
    from aifnav.data.dataset import DatasetWriter
    w = DatasetWriter(sys.argv[1], [(8, 10)])
    for k in range(50):
        w.add(np.full((8, 10, 3), k, np.uint8), (0.1, 0.0), (0, 0, 0))
    for fh in w._frames.values():
        fh.flush()  # the frame bytes are on disk; the process dies before close()
    os._exit(9)
""")


def test_a_killed_writer_leaves_no_dataset_and_keeps_the_old(tmp_path):
    """A real crash (the process exits mid-write, no cleanup runs) never shows a partial dataset."""
    run = [sys.executable, "-c", CRASH]
    assert subprocess.run([*run, str(tmp_path / "new")]).returncode == 9
    assert not (tmp_path / "new").exists()
    with pytest.raises(FileNotFoundError, match="no meta.json"):
        Dataset.open(tmp_path / "new")
    old = write(tmp_path / "ds", seed=2)
    assert subprocess.run([*run, str(tmp_path / "ds")]).returncode == 9
    ds = Dataset.open(tmp_path / "ds")
    assert len(ds) == 12
    np.testing.assert_array_equal(ds.frames((8, 10)), old["rgb"])
    # what the dead writer left is a hidden temporary directory, never a dataset name
    leftovers = [p.name for p in tmp_path.iterdir() if p.name not in ("ds",)]
    assert leftovers and all(name.startswith(".") for name in leftovers)


def test_open_rejects_what_is_not_a_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not an aifnav dataset"):
        Dataset.open(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"format": "lerobot"}))
    with pytest.raises(ValueError, match="format must be 'aifnav-dataset', got 'lerobot'"):
        Dataset.open(tmp_path)


@pytest.fixture(scope="module")
def paper_sized(tmp_path_factory):
    """15 episodes × 2,000 steps (the paper's teleop data, DESIGN §6) with 4×4 frames."""
    root = tmp_path_factory.mktemp("paper") / "ds"
    frame = np.zeros((4, 4, 3), np.uint8)
    with DatasetWriter(root, [(4, 4)]) as w:
        for _ in range(15):
            w.begin_episode()
            for k in range(2000):
                w.add(frame, (k * 1e-3, 0.0), (0, 0, 0))
    return Dataset.open(root)


def test_paper_window_counts(paper_sized):
    ds = paper_sized
    assert len(ds) == 30_000 and len(ds.episodes) == 15
    policy, wm = WindowView(ds, POLICY_WINDOWS), WindowView(ds, WORLD_MODEL_WINDOWS)
    assert len(policy) == 885  # 59 windows of 128 every 32 in each 2,000-step episode
    assert len(wm) == 225  # 15 windows of 600 every 100
    rng = np.random.default_rng(0)
    for view, cfg in ((policy, POLICY_WINDOWS), (wm, WORLD_MODEL_WINDOWS)):
        for i in range(len(view)):
            s, t = view.window(i)
            assert t - s == cfg.window
            e = s // 2000
            assert e * 2000 <= s and t <= (e + 1) * 2000, f"window {i} crosses an episode"
            a, b = view.sample(i, rng)
            assert b - a == cfg.sample and s <= a and b <= t
        starts = view.starts[:len(view) // 15]  # first episode: every stride from 0
        np.testing.assert_array_equal(starts, np.arange(len(starts)) * cfg.stride)
    # the last policy window of an episode ends within a stride of the episode end
    assert 2000 - policy.window(58)[1] < 32 and policy.window(59)[0] == 2000


def test_sub_windows_cover_every_offset():
    ds = Dataset(root=None, meta={"num_steps": 700}, actions=np.zeros((700, 2)),  # type: ignore
                 odom=np.zeros((700, 3)), collision=np.zeros(700), pose_gt=None,
                 episodes=np.array([[0, 700]]))
    view = WindowView(ds, WORLD_MODEL_WINDOWS)
    assert [view.window(i) for i in range(len(view))] == [(0, 600), (100, 700)]
    rng = np.random.default_rng(1)
    offsets = {view.sample(0, rng)[0] for _ in range(2000)}
    assert offsets == set(range(0, 101))  # 600 - 500 + 1 possible starts, all reachable


def test_short_episodes_and_selection():
    eps = np.array([[0, 127], [127, 255], [255, 450]])  # 127 (none), 128 (one), 195 (three)
    ds = Dataset(root=None, meta={"num_steps": 450}, actions=np.zeros((450, 2)),  # type: ignore
                 odom=np.zeros((450, 3)), collision=np.zeros(450), pose_gt=None, episodes=eps)
    assert len(WindowView(ds, POLICY_WINDOWS, episodes=[0])) == 0
    assert WindowView(ds, POLICY_WINDOWS, episodes=[1]).starts.tolist() == [127]
    assert WindowView(ds, POLICY_WINDOWS, episodes=[2]).starts.tolist() == [255, 287, 319]
    assert len(WindowView(ds, POLICY_WINDOWS)) == 4
    assert split_episodes(ds) == ([0, 1], [2])
    assert split_episodes(ds, held_out=3) == ([0, 1, 2], [0, 1, 2])


def test_windowing_validates():
    with pytest.raises(ValueError, match=r"sample must be in \(0, window=128\], got 200"):
        Windowing(window=128, stride=32, sample=200)
    with pytest.raises(ValueError, match="stride must be positive, got 0"):
        Windowing(window=128, stride=0, sample=64)
