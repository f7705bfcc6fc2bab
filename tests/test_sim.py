"""The MuJoCo twin: kinematics, contacts, rendering, patterns, aliasing, teleop, CLI."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from aifnav.data.dataset import resize
from aifnav.presets import DT, MAX_ANGULAR, MAX_LINEAR, WORLD_MODEL_HW
from aifnav.sim.coverage import Coverage
from aifnav.sim.patterns import (
    CASE_SETS,
    CASES,
    CASES_B,
    GOAL_RADIUS,
    PATTERNS,
    PATTERNS_B,
    in_goal_area,
    pattern,
    random_free_pose,
    random_goal_pose,
)
from aifnav.sim.robot import wrap
from aifnav.sim.room import Room
from aifnav.sim.scene import ROBOT_RADIUS
from aifnav.sim.teleop import RoamingTeleop

OPEN_POSE = (1.5, 0.45, 0.0)  # south strip, ≥ 0.28 m from anything


@pytest.fixture(scope="module")
def room():
    with Room(camera_hw=(60, 80), odom_noise=0.0) as r:
        yield r


@pytest.fixture(scope="module")
def create3():
    """The ``create3`` contact model (the bumper stops the push, no reflex): the tests of what a
    contact is (onsets, the touching band) drive it; tests/test_reflex.py drives the default."""
    with Room(camera_hw=(60, 80), odom_noise=0.0, contact="create3") as r:
        yield r


def test_unicycle_matches_closed_form_arc(room):
    v, w = 0.2, 0.4
    room.reset(OPEN_POSE)
    x0, y0, th0 = OPEN_POSE
    for k in range(1, 6):
        assert room.step(v, w, DT) == 0
        th = th0 + w * DT * k
        expected = (x0 + v / w * (math.sin(th) - math.sin(th0)),
                    y0 - v / w * (math.cos(th) - math.cos(th0)))
        # Euler substeps (10 a step) vs the exact arc: O(v w dt² / n) per step
        assert room.pose[0] == pytest.approx(expected[0], abs=2e-3)
        assert room.pose[1] == pytest.approx(expected[1], abs=2e-3)
        assert room.pose[2] == pytest.approx(wrap(th), abs=1e-9)
    assert room.collisions == 0


def test_step_clips_to_velocity_limits(room):
    room.reset(OPEN_POSE)
    room.step(5.0, -9.0, DT)
    assert room.last_command == (MAX_LINEAR, -MAX_ANGULAR)
    assert room.pose[2] == pytest.approx(-MAX_ANGULAR * DT)
    travelled = math.hypot(room.pose[0] - OPEN_POSE[0], room.pose[1] - OPEN_POSE[1])
    assert travelled == pytest.approx(MAX_LINEAR * DT, rel=1e-2)
    with pytest.raises(ValueError, match="v must be finite"):
        room.step(float("nan"), 0.0)


def test_drive_into_wall_counts_one_onset_and_stays_outside(create3):
    room = create3
    room.reset((1.6, 0.8, -math.pi / 2))  # facing the entrance wall (y = 0)
    onsets = [room.step(MAX_LINEAR, 0.0) for _ in range(20)]  # 1.2 m of commands for 0.63 m
    assert sum(onsets) == 1 and room.collisions == 1
    gap = room.pose[1] - ROBOT_RADIUS
    assert -1e-6 <= gap < 0.01  # stopped at the last free substep, touching
    room.step(0.0, 0.5)  # turn in place while touching: no new collision
    for _ in range(5):
        room.step(MAX_LINEAR, 0.0)  # pressing on: still the same contact
    assert room.collisions == 1
    for _ in range(5):
        room.step(-0.1, 0.0)  # back off beyond the 2 cm touching band
    assert room.pose[1] - ROBOT_RADIUS > 0.02
    for _ in range(10):
        room.step(MAX_LINEAR, 0.0)
    assert room.collisions == 2 and room.pose[1] - ROBOT_RADIUS >= -1e-6


def test_pressing_against_a_stool_is_one_collision(create3):
    room = create3
    stool = next(it for it in room.items if it.name == "black")
    room.reset((stool.x - 0.8, stool.y, 0.0))
    for _ in range(30):
        room.step(MAX_LINEAR, 0.0)
    assert room.collisions == 1 and room.last_blocked
    centre_gap = math.hypot(room.pose[0] - stool.x, room.pose[1] - stool.y)
    # under the seat's edge (0.41 m up: above the 0.36 m robot) and stopped by the two near
    # legs (at ±45°, 0.12 m from the centre, 1.5 cm thick), within the 2 cm touching band
    leg = 0.12 * math.cos(math.pi / 4)
    touching = leg + math.sqrt((ROBOT_RADIUS + 0.015) ** 2 - leg**2)
    assert touching - 1e-3 <= centre_gap < touching + 0.02


def test_reset_rejects_poses_in_collision_or_outside(room):
    with pytest.raises(ValueError, match="in collision with.*table"):
        room.reset((2.65, 3.55, 0.0))  # on a leg (the robot fits under the top)
    with pytest.raises(ValueError, match="outside the room"):
        room.reset((-1.0, 3.0, 0.0))
    with pytest.raises(ValueError, match="pose must be"):
        room.reset((1.0, 2.0))


def test_odometry_starts_at_zero_and_tracks_motion():
    with Room(seed=3, odom_noise=0.0) as exact, Room(seed=3, odom_noise=0.02) as noisy:
        for r in (exact, noisy):
            r.reset(OPEN_POSE)
            assert r.odom == (0.0, 0.0, 0.0)
            for _ in range(10):
                r.step(0.25, 0.3)
        # noise-free odometry is the ground-truth motion expressed in the start frame
        dx, dy = exact.pose[0] - OPEN_POSE[0], exact.pose[1] - OPEN_POSE[1]
        assert exact.odom[0] == pytest.approx(dx, abs=1e-9)
        assert exact.odom[1] == pytest.approx(dy, abs=1e-9)
        err = math.hypot(noisy.odom[0] - exact.odom[0], noisy.odom[1] - exact.odom[1])
        assert 0.0 < err < 0.05


def test_render_shape_dtype_and_content(room):
    room.reset(PATTERNS[1].pose)
    img = room.render()
    assert img.shape == (60, 80, 3) and img.dtype == np.uint8
    assert img.std() > 20  # a real scene, not a blank frame
    other = room.render(PATTERNS[8].pose)
    assert np.abs(other.astype(int) - img).mean() > 10
    assert room.pose == PATTERNS[1].pose  # rendering elsewhere leaves the state alone


def test_patterns_are_free_and_well_formed(room):
    assert sorted(PATTERNS) == list(range(1, 10))
    for pid, p in PATTERNS.items():
        assert room.is_free(p.pose, clearance=0.05), f"pattern {pid} at {p.pose} not free"
        expected = "goal" if pid >= 7 else ("interior" if pid % 2 else "wall")
        assert p.role == expected
    for a in (1, 3, 5):  # odd/even pairs share a location
        assert PATTERNS[a].x == PATTERNS[a + 1].x and PATTERNS[a].y == PATTERNS[a + 1].y


def test_the_held_out_set_main_b_has_the_structure_at_other_places(room):
    assert sorted(PATTERNS_B) == list(range(10, 19)) and CASE_SETS["main-b"] is CASES_B
    main = {(p.x, p.y) for p in PATTERNS.values()}
    for pid, p in PATTERNS_B.items():
        assert room.is_free(p.pose, clearance=0.05), f"pattern {pid} at {p.pose} not free"
        assert (p.x, p.y) not in main  # other places, other goal images
        expected = "goal" if pid >= 16 else ("interior" if pid % 2 == 0 else "wall")
        assert p.role == expected
    for a in (10, 12, 14):
        assert PATTERNS_B[a].pose[:2] == PATTERNS_B[a + 1].pose[:2]
    assert len(CASES_B) == 18 and [c.case_id for c in CASES_B] == list(range(19, 37))
    assert {(c.start, c.goal) for c in CASES_B} == set(itertools.product(range(10, 16),
                                                                         (16, 17, 18)))
    assert sum(c.exploration for c in CASES_B) == 9
    assert all(c.exploration == (PATTERNS_B[c.start].role == "wall") for c in CASES_B)


def test_eighteen_cases():
    assert len(CASES) == 18
    assert {(c.start, c.goal) for c in CASES} == set(itertools.product(range(1, 7), (7, 8, 9)))
    assert [c.case_id for c in CASES] == list(range(1, 19))
    assert all(c.exploration == (c.start % 2 == 0) for c in CASES)
    assert sum(c.exploration for c in CASES) == 9


def test_wall_facing_views_alias_and_interior_views_do_not():
    """The point of the paper's exploration: wall views from different places look alike."""
    with Room() as r:  # the full 240 × 320 camera, shrunk like the dataset does
        views = {}
        for pid in [*range(1, 7), *range(10, 16)]:
            r.reset(pattern(pid).pose)
            views[pid] = resize(r.render(), WORLD_MODEL_HW).astype(np.float64)

    def mse(a, b):
        return float(np.mean((views[a] - views[b]) ** 2))

    for name, walls, inside in (("main", (2, 4, 6), (1, 3, 5)),
                                ("main-b", (11, 13, 15), (10, 12, 14))):
        wall = [mse(a, b) for a, b in itertools.combinations(walls, 2)]
        interior = [mse(a, b) for a, b in itertools.combinations(inside, 2)]
        print(f"\n{name}: pixel MSE at 60x80: wall-facing pairs {np.round(wall)} (mean "
              f"{np.mean(wall):.0f}), interior-facing pairs {np.round(interior)} (mean "
              f"{np.mean(interior):.0f})")
        assert max(wall) < min(interior), name
        assert np.mean(wall) < 0.5 * np.mean(interior), name


def test_goal_area():
    g = PATTERNS[8]
    assert in_goal_area(g.pose, 8)
    assert in_goal_area((g.x + 0.9 * GOAL_RADIUS, g.y, g.yaw + math.radians(30)), 8)
    assert not in_goal_area((g.x + 1.1 * GOAL_RADIUS, g.y, g.yaw), 8)
    assert not in_goal_area((g.x, g.y, g.yaw + math.radians(40)), 8)
    assert in_goal_area((g.x, g.y, g.yaw + 2 * math.pi), 8)  # yaw wraps
    assert not in_goal_area(g.pose, 7)
    assert in_goal_area(PATTERNS_B[17].pose, 17)  # the held-out set's goals, by their ids
    assert in_goal_area((2.35, 1.65, -math.pi / 2), 25)  # the aliased setting's, 19-27
    assert in_goal_area((2.45, 0.85, -2.55), 34)  # the signpost setting's, 28-36
    assert in_goal_area((3.65, 1.0, -math.pi / 2), 43)  # the square setting's, 37-45
    with pytest.raises(ValueError, match="pattern must be one of"):
        in_goal_area(g.pose, 46)


def test_random_poses_are_free_and_seeded(room):
    a = [random_free_pose(np.random.default_rng(5), room) for _ in range(2)]
    assert a[0] == a[1]
    rng = np.random.default_rng(0)
    for _ in range(40):
        p = random_free_pose(rng, room)
        assert room.is_free(p, 0.05) and -math.pi <= p[2] <= math.pi
        g = random_goal_pose(rng, room)
        assert room.is_free(g, 0.1)


def test_variants_add_and_recolour_stools():
    with Room("unseen", camera_hw=(60, 80)) as u, Room("main", camera_hw=(60, 80)) as m, \
            Room("main+swap:red_a=blue", camera_hw=(60, 80)) as s:
        stools = lambda r: {it.name: it.color for it in r.items if it.kind == "stool"}  # noqa: E731
        assert set(stools(u)) - set(stools(m)) == {"blue", "yellow"}
        assert stools(s)["red_a"] == "blue"
        pose = PATTERNS[7].pose  # the view of red_a
        assert np.abs(s.render(pose).astype(int) - m.render(pose)).mean() > 0.5
    with pytest.raises(ValueError, match="variant must start with"):
        Room("nope")
    with pytest.raises(ValueError, match="no stool named"):
        Room("main+swap:pink=blue")


def test_teleop_roams_smoothly_and_collision_light():
    with Room(odom_noise=0.0) as r:
        rng = np.random.default_rng(1)
        r.reset(random_free_pose(rng, r))
        cov = Coverage(r)
        teleop = RoamingTeleop(r, rng, cov)
        cmds, path = [], 0.0
        for _ in range(800):
            v, w = teleop.act()
            before = r.pose
            r.step(v, w)
            cmds.append((v, w))
            path += math.hypot(r.pose[0] - before[0], r.pose[1] - before[1])
        cmds = np.asarray(cmds)
        assert r.collisions <= 2
        assert cmds[:, 0].max() <= MAX_LINEAR and np.abs(cmds[:, 1]).max() <= MAX_ANGULAR
        assert np.abs(np.diff(cmds, axis=0)).max() < 0.6  # low-pass: no bang-bang
        assert path > 8.0  # it roams (800 steps = 160 s)
        assert cov.cell_fraction > 0.15 and len(np.unique(np.sign(cmds[:, 1]))) >= 2


def test_cli_snapshot_and_map(tmp_path):
    from aifnav.cli import main

    out = tmp_path / "p3.png"
    assert main(["sim", "snapshot", "--pattern", "3", "--hw", "60x80", "--out", str(out)]) == 0
    import cv2

    assert cv2.imread(str(out)).shape == (60, 80, 3)
    assert main(["sim", "snapshot", "--pose", "1.5,0.45,0", "--hw", "30x40",
                 "--out", str(tmp_path / "q.png")]) == 0
    assert main(["sim", "map", "--out", str(tmp_path / "map.png")]) == 0
    assert (tmp_path / "map.png").stat().st_size > 10_000


def test_unseen_cases_show_their_stool_at_start_and_goal():
    from aifnav.sim.patterns import UNSEEN_CASES

    cases = {c.case_id: c for c in CASES}
    with Room(camera_hw=(60, 80)) as main:
        for case_id, spec in UNSEEN_CASES.items():
            case = cases[case_id]
            assert not case.exploration
            with Room(f"main+swap:{spec['stool']}={spec['swap']}", camera_hw=(60, 80)) as swap:
                for pid in (case.start, case.goal):
                    pose = PATTERNS[pid].pose
                    diff = np.abs(swap.render(pose).astype(int) - main.render(pose)).max(-1)
                    # a far stool is a handful of pixels at 60 × 80 (≈ 7–10), a near one ≈ 50
                    changed = int((diff > 40).sum())
                    assert changed >= 5, f"case {case_id}: stool not visible in pattern {pid}"


def test_render_pattern_and_draw_room(room):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from aifnav.sim.plot import draw_room
    from aifnav.sim.render import render_pattern

    img = render_pattern(8, hw=(60, 80))
    room.reset(PATTERNS[8].pose)
    assert img.shape == (60, 80, 3) and np.array_equal(img, room.render())
    fig, ax = plt.subplots()
    draw_room(ax, room=room)
    assert len(ax.patches) > 100  # furniture footprints + pattern arrows + goal areas
    plt.close(fig)


def test_create3_contact_keeps_turning_while_the_push_is_blocked(create3):
    room = create3
    room.reset((1.6, 0.8, -math.pi / 2))  # facing the entrance wall (y = 0)
    for _ in range(20):
        room.step(MAX_LINEAR, 0.0)
    pressed = room.pose
    odom_before = room.odom
    room.step(MAX_LINEAR, 0.8)  # pushing on while steering: the push stops, the turn does not
    assert room.pose[2] == pytest.approx(wrap(pressed[2] + 0.8 * DT), abs=0.03)
    assert room.pose[1] - ROBOT_RADIUS >= -1e-6
    assert room.last_blocked
    assert abs(room.odom[2] - odom_before[2]) > 0.1  # the wheels turned, odometry says so
    assert room.collisions == 1


def test_freeze_contact_drops_the_whole_step(room):
    from aifnav.sim.room import Room

    with Room(contact="freeze") as frozen:
        frozen.reset((1.6, 0.8, -math.pi / 2))
        for _ in range(20):
            frozen.step(MAX_LINEAR, 0.0)
        pressed = frozen.pose
        frozen.step(MAX_LINEAR, 0.8)
        # at most the one substep that still fitted in the touching gap
        assert abs(wrap(frozen.pose[2] - pressed[2])) <= 0.8 * 0.02 + 1e-9
    with pytest.raises(ValueError, match="contact"):
        Room(contact="bouncy")
