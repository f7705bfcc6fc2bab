"""The nine location–orientation patterns of the paper's Fig. 5 and its 18 navigation cases.

Three start locations, one in front of each chair-lined wall (A west, B north, C east), all
1.6 m from their wall and centred on the middle desk of the run, so the wall-facing views show
the same desks and identical black chairs (the aliased views). Each location also has an
interior-facing orientation that sees the table, stools and the distinct walls (door,
whiteboard, bookshelf). Patterns 1–6: odd = interior-facing, even = wall-facing at the same
location (1/2 = A, 3/4 = B, 5/6 = C). Patterns 7–9 are goal poses whose views each show a
particular stool: 7 the red stool by the bookshelf (SW), 8 the green stool by the door (SE),
9 the second red stool in the north-east.

Cases: 6 starts × 3 goals = 18 (paper Section IV-D); ``exploration`` marks wall-facing starts,
where the robot must move to find out where it is before the goal can be pursued.

Goal area ("where the goal image is observable"): within GOAL_RADIUS = 0.5 m of the goal
position and GOAL_YAW_TOL = 35° of its heading. At 0.5 m and 35° off, the goal's landmark stool
is still in view of the 106°-wide camera, which is what "observable" means here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from aifnav.sim.layout import ROOM_L, ROOM_W
from aifnav.sim.robot import Pose, wrap
from aifnav.sim.scene import ROBOT_RADIUS

if TYPE_CHECKING:
    from aifnav.sim.room import Room

GOAL_RADIUS = 0.5  # m
GOAL_YAW_TOL = math.radians(35.0)
ROLES = ("interior", "wall", "goal")


@dataclass(frozen=True)
class Pattern:
    name: str
    x: float
    y: float
    yaw: float
    role: str  # 'interior' | 'wall' | 'goal'

    @property
    def pose(self) -> Pose:
        return (self.x, self.y, self.yaw)


@dataclass(frozen=True)
class Case:
    case_id: int
    start: int  # pattern id 1..6
    goal: int  # pattern id 7..9
    exploration: bool  # start faces the aliased wall


PATTERNS: dict[int, Pattern] = {
    1: Pattern("A-interior", 1.6, 3.9, -1.75, "interior"),
    2: Pattern("A-wall", 1.6, 3.9, math.pi, "wall"),
    3: Pattern("B-interior", 2.35, 4.7, -0.75, "interior"),
    4: Pattern("B-wall", 2.35, 4.7, math.pi / 2, "wall"),
    5: Pattern("C-interior", 3.1, 3.9, -1.4, "interior"),
    6: Pattern("C-wall", 3.1, 3.9, 0.0, "wall"),
    7: Pattern("goal-red-shelf", 1.6, 1.9, -2.4, "goal"),
    8: Pattern("goal-green-door", 2.4, 1.55, -0.35, "goal"),
    9: Pattern("goal-red-northeast", 3.35, 3.1, 1.65, "goal"),
}

START_PATTERNS = (1, 2, 3, 4, 5, 6)
GOAL_PATTERNS = (7, 8, 9)


def _cases(first_id: int, patterns: dict[int, Pattern], starts: tuple[int, ...],
           goals: tuple[int, ...]) -> list[Case]:
    """Every start × goal, numbered from ``first_id``; a start facing the wall is an Exp case."""
    return [Case(case_id=first_id + i, start=s, goal=g, exploration=patterns[s].role == "wall")
            for i, (s, g) in enumerate((s, g) for s in starts for g in goals)]


CASES: list[Case] = _cases(1, PATTERNS, START_PATTERNS, GOAL_PATTERNS)

# The held-out case set ``main-b`` (issue 20): the same structure — three start locations in
# front of the three chair-lined walls, each facing the wall (aliased) and the interior, and
# three goal views that each show a stool — at other places, never used to tune a method.
# The starts stand 1.25 m from their wall facing the gap between two desks of its run (main's
# face a desk from 1.6 m), so the wall-facing views alias among themselves as main's do: pixel
# MSE at 60 × 80 between wall-facing pairs 877 / 378 / 1267 (mean 841), interior-facing pairs
# 2530 / 2821 / 2411 (main: 836 and 2968, tests/test_sim.py). The goals show the black stool
# by the whiteboard (16), the green stool from the east (17) and the north-east red stool from
# the table's corner (18). Ids 10–18 continue the paper's nine; cases 19–36 continue its 18.
PATTERNS_B: dict[int, Pattern] = {
    10: Pattern("Ab-interior", 1.25, 3.3, -0.6, "interior"),
    11: Pattern("Ab-wall", 1.25, 3.3, math.pi, "wall"),
    12: Pattern("Bb-interior", 1.75, 5.05, -1.1, "interior"),
    13: Pattern("Bb-wall", 1.75, 5.05, math.pi / 2, "wall"),
    14: Pattern("Cb-interior", 3.45, 3.3, -2.4, "interior"),
    15: Pattern("Cb-wall", 3.45, 3.3, 0.0, "wall"),
    16: Pattern("goal-black-whiteboard", 1.7, 1.6, -0.85, "goal"),
    17: Pattern("goal-green-east", 3.0, 2.1, -1.02, "goal"),
    18: Pattern("goal-red-table", 2.9, 4.15, 0.69, "goal"),
}
START_PATTERNS_B = (10, 11, 12, 13, 14, 15)
GOAL_PATTERNS_B = (16, 17, 18)
CASES_B: list[Case] = _cases(19, PATTERNS_B, START_PATTERNS_B, GOAL_PATTERNS_B)
# The aliased setting (issue 21), in the aliased room (``layout.aliased_items``: its two halves
# alike to camera and LiDAR but for the cue, the poster and mat in the south recess). The same
# structure: three start locations, each at a heading whose view equals its twin's (aliased:
# thumbnail distance to the twin's view < 0.1, "wall") and one that sees a recess (the cue or
# the bare twin recess: 3–11, "interior"); three goals in the south half whose views show the
# cue (4–8), so a goal image names one place of the room. A robot at an aliased start that
# guesses its half wrong drives to the bare recess, the twin of the goal.
PATTERNS_ALIASED: dict[int, Pattern] = {
    19: Pattern("Aa-recess", 1.3, 3.1, -1.92, "interior"),
    20: Pattern("Aa-west", 1.3, 3.1, math.pi, "wall"),
    21: Pattern("Ba-recess", 3.35, 3.5, 1.22, "interior"),
    22: Pattern("Ba-east", 3.35, 3.5, 0.0, "wall"),
    23: Pattern("Ca-recess", 3.0, 4.7, 1.4, "interior"),
    24: Pattern("Ca-table", 3.0, 4.7, -math.pi / 2, "wall"),
    25: Pattern("goal-cue-front", 2.35, 1.65, -math.pi / 2, "goal"),
    26: Pattern("goal-cue-west", 1.8, 1.8, -1.25, "goal"),
    27: Pattern("goal-cue-east", 2.9, 1.85, -1.9, "goal"),
}
START_PATTERNS_ALIASED = (19, 20, 21, 22, 23, 24)
GOAL_PATTERNS_ALIASED = (25, 26, 27)
CASES_ALIASED: list[Case] = _cases(37, PATTERNS_ALIASED, START_PATTERNS_ALIASED,
                                   GOAL_PATTERNS_ALIASED)
# The signpost setting (issue 21, ``aliased-sign``), in the signpost room
# (``layout.aliased_sign_items``), where exploring must pay. Its cues are seen only from within
# about 1 m, so an Exp start and a NoExp start cannot share a place as in the paper: three start
# places, each an Exp pose on the room's north-south axis and a NoExp pose by a cue.
# - Exp ("wall"): on the axis, where the two hypotheses disagree on where the goal is and the
#   expected path distance cannot choose: As faces the bare north recess (the goal recess
#   behind), Cs is its twin (the same view, the goal recess ahead), Bs at the centre faces
#   across, 35° off the north recess (the goal's heading and its twin's folded in alike). The
#   view equals the twin's (thumbnail distance < 0.05), and so does every view turning in place
#   (< 0.15, 0.015 on average: the niches' kerbs): only a detour of 1.2–1.6 m to look into a
#   niche settles it. The path distance to each goal (``eval.belief.GoalCost``, heading folded
#   in) is the same from the start and from its twin within 0.15 m, so the distance alone
#   gives no reason to go either way, and what it does from one twin is wrong from the
#   other. A robot that drives at the bare recess has summed 1 nat of evidence 0.6 m before
#   its mouth: a trip there and back is 3.6–4 m out of its way (``tests/test_aliased_sign.py``;
#   results/nav/aliased-sign/README.md).
# - NoExp ("interior"): looking into a niche over its kerb from 1.1–1.2 m: the signpost, or the
#   bare niche whose twin view shows it (distance 2.8–3.2).
# - Goals: at the mouth of the south recess, looking at the goal cue (distance to the twin
#   2.9–4.4).
PATTERNS_SIGN: dict[int, Pattern] = {
    28: Pattern("As-sign", 1.15, 3.15, math.pi, "interior"),
    29: Pattern("As-behind", 2.35, 3.05, math.pi / 2, "wall"),
    30: Pattern("Cs-sign", 1.1, 3.6, -2.6, "interior"),
    31: Pattern("Cs-ahead", 2.35, 3.25, -math.pi / 2, "wall"),
    32: Pattern("Bs-niche", 3.55, 3.15, 0.0, "interior"),
    33: Pattern("Bs-across", 2.35, 3.15, math.radians(125.0), "wall"),
    34: Pattern("goal-sign-front", 2.45, 0.85, -2.55, "goal"),
    35: Pattern("goal-sign-in", 2.65, 0.45, -2.95, "goal"),
    36: Pattern("goal-sign-west", 2.2, 0.9, -2.5, "goal"),
}
START_PATTERNS_SIGN = (28, 29, 30, 31, 32, 33)
GOAL_PATTERNS_SIGN = (34, 35, 36)
CASES_SIGN: list[Case] = _cases(55, PATTERNS_SIGN, START_PATTERNS_SIGN, GOAL_PATTERNS_SIGN)
# The square setting (issue 21, ``aliased-square``), in the square room
# (``layout.aliased_square_items``): four places alike, each niche's mat seen only from within
# about 0.8 m of its kerb. Three start places, each an Exp pose in the middle of the square
# and a NoExp pose looking into a signpost niche, as in the signpost setting.
# - Exp ("wall"): within 0.35 m of the square's centre, where no turn in place shows a pixel of
#   any mat (thumbnail distance to each of the three twin views < 0.05), so the belief holds
#   four places alike; a look into the nearest signpost niche is 1.0–1.4 m away. Aq and Cq
#   stand off the centre towards the south and the north goal niche, Bq at the centre.
# - NoExp ("interior"): looking into a signpost niche from 0.34 m before its kerb: the white
#   mat (Aq), the yellow (Bq), the bare niche (Cq), each view at least 3 from its twins'.
# - Goals: looking into the goal niches of the south, east and north sides (orange, blue,
#   black mats); the west goal niche, bare, is no goal.
PATTERNS_SQUARE: dict[int, Pattern] = {
    37: Pattern("Aq-sign", 2.35, 1.0, -math.pi / 2, "interior"),
    38: Pattern("Aq-open", 2.6, 2.1, 0.0, "wall"),
    39: Pattern("Bq-sign", 3.7, 2.35, 0.0, "interior"),
    40: Pattern("Bq-centre", 2.35, 2.35, math.pi / 4, "wall"),
    41: Pattern("Cq-bare", 1.0, 2.35, math.pi, "interior"),
    42: Pattern("Cq-open", 2.1, 2.6, math.pi, "wall"),
    43: Pattern("goal-orange", 3.65, 1.0, -math.pi / 2, "goal"),
    44: Pattern("goal-blue", 3.7, 3.65, 0.0, "goal"),
    45: Pattern("goal-black", 1.05, 3.7, math.pi / 2, "goal"),
}
START_PATTERNS_SQUARE = (37, 38, 39, 40, 41, 42)
GOAL_PATTERNS_SQUARE = (43, 44, 45)
CASES_SQUARE: list[Case] = _cases(73, PATTERNS_SQUARE, START_PATTERNS_SQUARE,
                                  GOAL_PATTERNS_SQUARE)
# every case set by the name eval nav's --setting gives it, and the room variant it runs in
CASE_SETS: dict[str, list[Case]] = {"main": CASES, "main-b": CASES_B, "aliased": CASES_ALIASED,
                                    "aliased-sign": CASES_SIGN, "aliased-square": CASES_SQUARE}
CASE_VARIANTS: dict[str, str] = {"main": "main", "main-b": "main", "aliased": "aliased",
                                 "aliased-sign": "aliased-sign",
                                 "aliased-square": "aliased-square"}
# the patterns drawn on each room variant's map
VARIANT_PATTERNS: dict[str, dict[int, Pattern]] = {
    "main": PATTERNS, "unseen": PATTERNS, "aliased": PATTERNS_ALIASED,
    "aliased-sign": PATTERNS_SIGN, "aliased-square": PATTERNS_SQUARE}
ALL_PATTERNS: dict[int, Pattern] = {**PATTERNS, **PATTERNS_B, **PATTERNS_ALIASED,
                                    **PATTERNS_SIGN, **PATTERNS_SQUARE}

# Unseen-obstacle setting (paper Section IV-F): the two cases whose start and goal views both
# show a stool. Their conditions, as Room variants for the trial and for rendering the goal:
#   unknown start only : room "main+swap:<stool>=<new>",  goal rendered in "main"
#   unknown goal only  : room "main",                     goal rendered in "main+swap:..."
#   both unknown       : both "main+swap:..."
#   unseen obstacle    : room "unseen" (extra blue/yellow stools), goal rendered in "main"
UNSEEN_CASES: dict[int, dict[str, str]] = {
    1: {"stool": "red_a", "swap": "blue"},  # A-interior → goal 7, red stool in both views
    14: {"stool": "green", "swap": "yellow"},  # C-interior → goal 8, green stool in both views
}


def pattern(pid: int) -> Pattern:
    if pid not in ALL_PATTERNS:
        raise ValueError(f"pattern must be one of {sorted(ALL_PATTERNS)}, got {pid!r}")
    return ALL_PATTERNS[pid]


def yaw_error(a: float, b: float) -> float:
    return abs(wrap(a - b))


def in_goal_area(pose: Pose, goal_pattern_id: int) -> bool:
    """Whether ``pose`` (room frame) is inside the goal area of pattern ``goal_pattern_id``."""
    g = pattern(goal_pattern_id)
    return (math.hypot(pose[0] - g.x, pose[1] - g.y) <= GOAL_RADIUS
            and yaw_error(pose[2], g.yaw) <= GOAL_YAW_TOL)


def in_pose_area(pose: Pose, goal: Pose) -> bool:
    """The same tolerance around an arbitrary goal pose (random-goal setting)."""
    return (math.hypot(pose[0] - goal[0], pose[1] - goal[1]) <= GOAL_RADIUS
            and yaw_error(pose[2], goal[2]) <= GOAL_YAW_TOL)


def random_free_pose(rng: np.random.Generator, room: Room, clearance: float = 0.05,
                     max_tries: int = 10_000) -> Pose:
    """A pose uniform over the free floor (footprint ≥ ``clearance`` from everything), yaw
    uniform in (-π, π]."""
    r = ROBOT_RADIUS + clearance
    for _ in range(max_tries):
        x = float(rng.uniform(r, ROOM_W - r))
        y = float(rng.uniform(r, ROOM_L - r))
        if room.is_free((x, y, 0.0), clearance):
            return (x, y, float(rng.uniform(-math.pi, math.pi)))
    raise RuntimeError(f"no free pose with clearance {clearance} found in {max_tries} tries")


def random_goal_pose(rng: np.random.Generator, room: Room, min_view: float = 0.8,
                     clearance: float = 0.1, max_tries: int = 10_000) -> Pose:
    """A random goal pose for the random setting: free, and not staring into something closer
    than ``min_view`` metres (a goal image of a chair back 10 cm away tells nothing)."""
    for _ in range(max_tries):
        x, y, yaw = random_free_pose(rng, room, clearance)
        ahead = (x + min_view * math.cos(yaw), y + min_view * math.sin(yaw), yaw)
        mid = (x + 0.5 * min_view * math.cos(yaw), y + 0.5 * min_view * math.sin(yaw), yaw)
        if room.is_free(mid) and room.is_free(ahead):
            return (x, y, yaw)
    raise RuntimeError(f"no goal pose with a {min_view} m view found in {max_tries} tries")
