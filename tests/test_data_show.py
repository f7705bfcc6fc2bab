"""``aifnav data show`` on small synthetic datasets with known statistics."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from aifnav.cli import main as cli_main
from aifnav.data.dataset import Dataset, DatasetWriter
from aifnav.data.show import room_coverage, sheet_canvas, sheet_steps, show, summarize

HW = (60, 80)
EP = 200  # steps per episode, two episodes


def frame(step: int) -> np.ndarray:
    return np.full((*HW, 3), (step % 256, step // 256 * 100, 50), np.uint8)


def action(step: int) -> tuple[float, float]:
    """Half driving (0.2, 0), a quarter turning in place (0, ±0.5), a quarter nearly still."""
    q = step % 4
    return [(0.2, 0.0), (0.2, 0.0), (0.0, 0.5 if step % 8 < 4 else -0.5), (0.01, 0.05)][q]


# ten distinct 0.25 m cells of the room, visited in turn
CELLS = [(0.125 + 0.25 * i, 0.125 + 0.5 * i) for i in range(10)]


def make(root, pose_gt: bool) -> None:
    with DatasetWriter(root, [HW], meta={"coverage": {"cells": 0.5}} if pose_gt else {},
                       has_pose_gt=pose_gt) as w:
        for e in range(2):
            w.begin_episode()
            for k in range(EP):
                step = e * EP + k
                x, y = CELLS[step % 10]
                w.add(frame(step), action(step), (0.01 * k, -0.02 * k + e, 0.1 * k),
                      collision=step in (17, 250, 251), pose_gt=(x, y, 0.0))


def test_summary_numbers(tmp_path):
    make(tmp_path / "ds", pose_gt=True)
    s = summarize(Dataset.open(tmp_path / "ds"))
    assert (s["steps"], s["episodes"], s["sizes"]) == (2 * EP, 2, ["60x80"])
    assert s["episode_steps"] == {"min": EP, "max": EP, "mean": EP}
    assert s["duration_s"] == pytest.approx(80.0)
    assert s["v"]["mean"] == pytest.approx((0.4 + 0.01) / 4, abs=1e-6)
    assert (s["v"]["min"], s["v"]["max"]) == (0.0, pytest.approx(0.2))
    assert s["w"]["mean"] == pytest.approx(0.05 / 4, abs=1e-6)
    assert (s["w"]["min"], s["w"]["max"]) == (-0.5, 0.5)
    assert s["w"]["std"] == pytest.approx(np.std([action(k)[1] for k in range(2 * EP)]), abs=1e-6)
    assert s["turning_in_place"] == pytest.approx(0.25)
    assert s["stationary"] == pytest.approx(0.25)
    assert s["collisions"] == 3
    assert s["policy_windows"] == 2 * 3  # range(0, 200 - 128 + 1, 32) per episode
    assert s["world_model_windows"] == 0
    assert s["pose_source"] == "pose_gt"
    nx, ny = 19, 26  # ceil(4.7 / 0.25), ceil(6.3 / 0.25)
    assert s["room_cells_visited"] == pytest.approx(10 / (nx * ny))
    assert s["coverage_meta"] == {"cells": 0.5}
    assert room_coverage(np.array([[4.69, 6.29, 0.0]])) == pytest.approx(1 / (nx * ny))


def test_contact_sheet_layout():
    assert sheet_steps(400, 24)[0] == 0 and sheet_steps(400, 24)[-1] == 399
    assert len(sheet_steps(400, 24)) == 24 and sheet_steps(5, 24) == [0, 1, 2, 3, 4]
    frames = np.stack([frame(k) for k in range(400)])
    steps = sheet_steps(400, 8)
    canvas = sheet_canvas(frames, steps, cols=3, pad=2)
    assert canvas.shape == (3 * 62 + 2, 3 * 82 + 2, 3)
    for j, step in enumerate(steps):  # row-major tiles, each the frame of its step
        r, c = divmod(j, 3)
        np.testing.assert_array_equal(canvas[2 + 62 * r: 62 * (r + 1), 2 + 82 * c: 82 * (c + 1)],
                                      frames[step])
    assert (canvas[:2] == 255).all() and (canvas[-2:, -84:] == 255).all()  # border, empty tile


@pytest.mark.parametrize("pose_gt", [True, False], ids=["pose_gt", "odom"])
def test_show_writes_pngs(tmp_path, pose_gt, capsys):
    make(tmp_path / "ds", pose_gt=pose_gt)
    rc = cli_main(["data", "show", str(tmp_path / "ds"), "--out", str(tmp_path / "out")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "steps              400  (80.0 s at dt=0.2 s)" in text
    assert "turning in place   25.0 %" in text
    assert "collisions         3" in text
    assert ("room covered" in text) == pose_gt
    for name in ("contact_sheet.png", "coverage.png"):
        img = cv2.imread(str(tmp_path / "out" / name))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 200
        assert img.reshape(-1, 3).std(axis=0).max() > 10  # something was drawn
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["pose_source"] == ("pose_gt" if pose_gt else "odom")
    assert summary["contact_sheet_steps"] == sheet_steps(400, 24)


def test_show_default_out_and_errors(tmp_path):
    make(tmp_path / "ds", pose_gt=False)
    show(tmp_path / "ds")
    assert (tmp_path / "ds" / "show" / "coverage.png").is_file()
    assert len(Dataset.open(tmp_path / "ds")) == 2 * EP  # the extra folder does not disturb it
    assert cli_main(["data", "show", str(tmp_path / "missing")]) == 1
