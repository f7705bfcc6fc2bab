"""``aifnav eval contacts``: a run's contacts replayed with a probe as tall as the room, each
part with its height, so contacts a real TurtleBot 4 could not have are told apart."""

from __future__ import annotations

import json
import math

import numpy as np

from aifnav.eval import contacts
from aifnav.sim.layout import items_for
from aifnav.sim.scene import ROBOT_RADIUS


def _run(tmp_path, poses):
    run = tmp_path / "run"
    (run / "plots").mkdir(parents=True)
    spec = {"case_id": "x", "trial": 0, "variant": "main"}
    (run / "trials.jsonl").write_text(json.dumps({"spec": spec, "collisions": 1}) + "\n")
    path = [[k, *p] for k, p in enumerate(poses)]
    np.save(run / "plots" / "path_x_0.npy", np.asarray(path, np.float32))
    return run


def test_a_seat_edge_is_overhead_and_a_leg_is_not(tmp_path):
    stool = next(it for it in items_for("main") if it.name == "black")
    # touching the seat's rim (radius 0.17, 0.41 m up), then out, then at the two near legs
    rim = (stool.x - ROBOT_RADIUS - 0.17 - 0.002, stool.y, 0.0)
    away = (stool.x - 1.0, stool.y, 0.0)
    leg = 0.12 * math.cos(math.pi / 4)
    at_legs = (stool.x - leg - math.sqrt((ROBOT_RADIUS + 0.015) ** 2 - leg**2) - 0.002,
               stool.y, 0.0)
    t = contacts.tally_run(_run(tmp_path, [away, rim, away, at_legs, at_legs]), 0.36, {})
    assert t.onsets == 2  # a pose held is one onset
    assert t.overhead == 1  # the rim alone; the legs reach the floor
    assert any(p.startswith("black (0.41") for p in t.high_parts)
    assert any(p.startswith("black (0.00") for p in t.low_parts)  # a leg, to the floor
    md = contacts.table([tmp_path / "run"], 0.36)
    assert "| 2 | 1 | 1 (50 %) |" in md
