"""The room of the paper's Section IV-B as data: walls, furniture placements, variants.

Room frame: metres, x ∈ [0, ROOM_W] (the 4.7 m side), y ∈ [0, ROOM_L] (the 6.3 m side), z up,
yaw 0 = +x, counter-clockwise positive. The entrance wall (door, whiteboard) is y = 0; desks with
identical black desk chairs line the west (x = 0), north (y = ROOM_L) and east (x = ROOM_W) walls;
a meeting table with dining chairs stands in the centre; four stools (two red, one black, one
green) are the landmarks.

The three desk runs are built from the same desk module and centred on the three start
locations (see :mod:`aifnav.sim.patterns`), so a robot facing any of them sees nearly the same
picture: this is the perceptual aliasing the paper's exploration has to resolve. Small seeded
jitter (chair yaw and offset, which desks carry a laptop) keeps the runs from being pixel-equal,
as in a real office.

Nothing here imports MuJoCo; :mod:`aifnav.sim.scene` turns these placements into geoms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

ROOM_W = 4.7  # m, x extent
ROOM_L = 6.3  # m, y extent
ROOM_H = 2.6  # m

DESK_DEPTH = 0.6
DESK_WIDTH = 1.2
CHAIR_FROM_WALL = 0.62  # desk-chair centre, seat pushed a third under the desk
TABLE_XY = (2.35, 2.95)  # meeting-table centre
TABLE_LEN = 1.4  # along y
TABLE_WID = 0.8  # along x

# Desk runs: the lateral centres of the three desks on each chair-lined wall.
WEST_DESKS_Y = (2.7, 3.9, 5.1)
EAST_DESKS_Y = (2.7, 3.9, 5.1)
NORTH_DESKS_X = (1.15, 2.35, 3.55)

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.07, 0.07),
    "black": (0.05, 0.05, 0.055),
    "green": (0.08, 0.55, 0.18),
    "blue": (0.08, 0.22, 0.85),
    "yellow": (0.95, 0.78, 0.05),
    "white": (0.92, 0.92, 0.9),
    "orange": (0.95, 0.45, 0.05),
    "purple": (0.5, 0.12, 0.6),
}


@dataclass(frozen=True)
class Item:
    """One piece of furniture. ``yaw`` is the direction its front faces (a chair: where the sitter
    looks; a desk: towards the room). ``style`` picks a small visual variant (desk clutter)."""

    kind: str
    name: str
    x: float
    y: float
    yaw: float = 0.0
    color: str | None = None
    style: int = 0


STOOLS: tuple[Item, ...] = (
    Item("stool", "red_a", 0.95, 1.0, color="red"),
    Item("stool", "red_b", 3.45, 4.6, color="red"),
    Item("stool", "black", 2.3, 0.95, color="black"),
    Item("stool", "green", 3.65, 1.05, color="green"),
)

# Unseen-obstacle variant (paper Section IV, "additional robustness"): stools in colours the
# training data never showed, standing in the views of the two cases that see stools at both
# the start and the goal (see patterns.UNSEEN_CASES).
UNSEEN_STOOLS: tuple[Item, ...] = (
    Item("stool", "blue", 1.05, 1.75, color="blue"),
    Item("stool", "yellow", 3.05, 1.85, color="yellow"),
)


def _desk_run(wall: str, centres: tuple[float, ...], rng: np.random.Generator) -> list[Item]:
    """Desks against ``wall`` with one identical black chair each (pushed towards the desk)."""
    items = []
    for i, c in enumerate(centres):
        if wall == "west":
            dx, dy, yaw, chair = (DESK_DEPTH / 2, c, 0.0, (CHAIR_FROM_WALL, c))
        elif wall == "east":
            dx, dy, yaw = ROOM_W - DESK_DEPTH / 2, c, math.pi
            chair = (ROOM_W - CHAIR_FROM_WALL, c)
        elif wall == "north":
            dx, dy, yaw, chair = (c, ROOM_L - DESK_DEPTH / 2, -math.pi / 2,
                                  (c, ROOM_L - CHAIR_FROM_WALL))
        else:
            raise ValueError(f"wall must be west/east/north, got {wall!r}")
        # Only one desk of the three differs (a laptop instead of a monitor), at a different
        # index per wall, so the runs alias without being copies.
        style = 1 if i == {"west": 0, "north": 2, "east": 1}[wall] else 0
        items.append(Item("desk", f"desk_{wall}_{i}", dx, dy, yaw, style=style))
        jitter_yaw = float(rng.uniform(-0.12, 0.12))
        jitter = rng.uniform(-0.03, 0.03, size=2)
        items.append(Item("desk_chair", f"chair_{wall}_{i}", chair[0] + float(jitter[0]),
                          chair[1] + float(jitter[1]), yaw + math.pi + jitter_yaw))
    return items


def base_items() -> list[Item]:
    """Every placement of the main room (deterministic)."""
    rng = np.random.default_rng(7)
    items: list[Item] = []
    items += _desk_run("west", WEST_DESKS_Y, rng)
    items += _desk_run("north", NORTH_DESKS_X, rng)
    items += _desk_run("east", EAST_DESKS_Y, rng)
    tx, ty = TABLE_XY
    items.append(Item("table", "table", tx, ty, math.pi / 2))
    # Dining chairs: two per long side tucked half under the top, one at each end.
    side = TABLE_WID / 2 - 0.05
    for i, dy in enumerate((-0.35, 0.35)):
        items.append(Item("dining_chair", f"dining_w{i}", tx - side, ty + dy, 0.0))
        items.append(Item("dining_chair", f"dining_e{i}", tx + side, ty + dy, math.pi))
    end = TABLE_LEN / 2 + 0.2
    items.append(Item("dining_chair", "dining_n", tx, ty + end, -math.pi / 2))
    items.append(Item("dining_chair", "dining_s", tx, ty - end, math.pi / 2))
    items += list(STOOLS)
    items.append(Item("door", "door", 3.75, 0.0, math.pi / 2))
    items.append(Item("whiteboard", "whiteboard", 1.55, 0.0, math.pi / 2))
    items.append(Item("shelf", "shelf", 0.18, 0.95, 0.0))
    items.append(Item("cabinet", "cabinet", ROOM_W - 0.22, 1.35, math.pi))
    return items


# The aliased room (issue 21): the paper's room with its furniture rearranged so that its two
# halves are alike to every sense the robot has. Every item of the south half has a twin turned
# by 180° about the room's centre (``rotate``); walls, floor and lights are plain and the light
# falls straight down (``FINISH``), so the view from any pose equals the view from its twin, and
# so does the LiDAR scan. One cue breaks the symmetry: a poster at the back of the south recess
# (between two wardrobes), seen only from in front of it; the north recess is bare.
ROOM_CENTRE = (ROOM_W / 2, ROOM_L / 2)
RECESS_X = ROOM_W / 2  # the recesses' axis; both on it, so each is its twin's mirror image too
WARDROBE_HALF_W = 0.25  # m, along the wall
RECESS_HALF_W = 0.6  # m: the opening between the wardrobes
CUE_COLOR = "orange"


def rotate(item: Item) -> Item:
    """``item``'s twin: turned by 180° about the room's centre."""
    cx, cy = ROOM_CENTRE
    return replace(item, name=f"{item.name}_twin", x=2 * cx - item.x, y=2 * cy - item.y,
                   yaw=math.atan2(math.sin(item.yaw + math.pi), math.cos(item.yaw + math.pi)))


def aliased_items() -> list[Item]:
    """Every placement of the aliased room: the south half, its twins, and the cue."""
    rng = np.random.default_rng(11)
    south: list[Item] = []
    for i, y in enumerate((1.5, 2.7)):  # a desk run on the west wall (twin: the east wall)
        south.append(Item("desk", f"desk_w{i}", DESK_DEPTH / 2, y, 0.0, style=i))
        south.append(Item("desk_chair", f"chair_w{i}", CHAIR_FROM_WALL, y,
                          math.pi + float(rng.uniform(-0.12, 0.12))))
    off = RECESS_HALF_W + WARDROBE_HALF_W
    for k, x in enumerate((RECESS_X - off, RECESS_X + off)):
        south.append(Item("wardrobe", f"wardrobe_{k}", x, 0.3, math.pi / 2))
    south += [Item("cabinet", "cabinet", ROOM_W - 0.22, 1.4, math.pi),
              Item("stool", "red", 3.6, 2.3, color="red"),
              Item("stool", "green", 1.05, 0.95, color="green"),
              Item("door", "door", 4.1, 0.0, math.pi / 2),
              Item("shelf", "shelf", 0.62, 0.18, math.pi / 2)]
    items = south + [rotate(it) for it in south]
    tx, ty = ROOM_CENTRE  # the table at the centre is its own twin, chairs in twin pairs
    items.append(Item("table", "table", tx, ty, math.pi / 2))
    side = TABLE_WID / 2 - 0.05
    for i, dy in enumerate((-0.35, 0.35)):
        items.append(Item("dining_chair", f"dining_w{i}", tx - side, ty + dy, 0.0))
        items.append(Item("dining_chair", f"dining_e{i}", tx + side, ty - dy, math.pi))
    end = TABLE_LEN / 2 + 0.2
    items.append(Item("dining_chair", "dining_n", tx, ty + end, -math.pi / 2))
    items.append(Item("dining_chair", "dining_s", tx, ty - end, math.pi / 2))
    items.append(Item("poster", "cue", RECESS_X, 0.0, math.pi / 2, color=CUE_COLOR))
    return items


# The signpost room (issue 21, ``aliased-sign``): a T-maze in the room, built so that exploring
# pays. The same 180° symmetry and plain finish as the aliased room, but the two cues are seen
# only from close by, off the natural paths:
# - the signpost: a white mat on the floor of a niche (two wardrobes) in the middle of the west
#   wall, level with the starts; a camera 0.35 m up sees a floor mat shrink with the cube of
#   the distance, so only a robot that goes within about 1 m of the niche and looks in finds
#   it. Its twin niche, in the east wall, is bare. (A sign on the niche's wall was seen from
#   63 % of the poses in the middle of the room: by any candidate that turned.) A kerb 8 cm
#   high across each niche's mouth hides the mat from the room's axis: without it a robot
#   turning there saw a sliver of it (thumbnail distance to the twin's view 0.14 a frame on
#   average, 0.35 at most), and the belief, which sums the evidence of every frame, knew its
#   half by step 30 of a trial that went near no niche; with it, 0.015 and 0.09.
# - the goal cue: a small black sign on the inner face of the south recess's west wardrobe, in
#   the goal views; from the middle of the room a sliver of a thumbnail pixel, seen edge-on.
#   The north recess, its twin, is bare.
# The meeting table is gone: the starts stand on the room's east-west midline, between the
# niches, and the recesses face each other across an open floor.
SIGN_Y = ROOM_L / 2  # the niches' axis: the midline
NICHE_HALF_W = 0.4  # m: the opening between the niche's wardrobes
# white on the dark floor, black on the plain walls: the most contrast a thumbnail can show
SIGN_COLOR = "white"
GOAL_CUE_COLOR = "black"


def aliased_sign_items() -> list[Item]:
    """Every placement of the signpost room: one half, its twins, the signpost and the goal
    cue."""
    rng = np.random.default_rng(13)
    off = RECESS_HALF_W + WARDROBE_HALF_W
    half = [Item("wardrobe", f"wardrobe_{k}", x, 0.3, math.pi / 2)
            for k, x in enumerate((RECESS_X - off, RECESS_X + off))]
    off = NICHE_HALF_W + WARDROBE_HALF_W
    half += [Item("wardrobe", f"niche_{k}", 0.3, y, 0.0)
             for k, y in enumerate((SIGN_Y - off, SIGN_Y + off))]
    half.append(Item("kerb", "kerb", 0.63, SIGN_Y, 0.0))  # against the wardrobes' fronts (0.6)
    half += [Item("desk", "desk_w", DESK_DEPTH / 2, 1.35, 0.0),
             Item("desk_chair", "chair_w", CHAIR_FROM_WALL, 1.35,
                  math.pi + float(rng.uniform(-0.12, 0.12))),
             Item("cabinet", "cabinet", ROOM_W - 0.22, 1.3, math.pi),
             Item("stool", "red", 3.75, 1.95, color="red"),
             Item("stool", "green", 1.0, 0.55, color="green"),
             Item("door", "door", 4.1, 0.0, math.pi / 2)]
    items = half + [rotate(it) for it in half]
    items.append(Item("sign", "signpost", 0.0, SIGN_Y, 0.0, color=SIGN_COLOR, style=2))
    # on the wardrobe's face towards the recess's axis (x = RECESS_X - RECESS_HALF_W)
    items.append(Item("sign", "goal_cue", RECESS_X - RECESS_HALF_W, 0.3, 0.0,
                      color=GOAL_CUE_COLOR, style=1))
    return items


# The square room (issue 21, ``aliased-square``): four places alike, so that a blind guess is
# right a quarter of the time (two look-alike halves, as above, allow a blind guess one half and
# cannot show a 30-point gap over all trials). A partition fills the room's north end from
# wall to ceiling and leaves a square of SQUARE m, whose four sides are lined alike, and every
# item has three twins turned by 90°, 180° and 270° about the square's centre (``turn``), the
# lights turned alike too (``scene``'s "square" finish). Each side, counter-clockwise:
# - a signpost niche in its middle (two wardrobes, 0.8 m apart) and, nearer the next corner,
#   a goal niche of the same make (it shares the signpost niche's second wardrobe), each with a
#   12 cm kerb across its mouth (under the LiDAR's plane, 0.193 m);
# - on the floor of each niche a mat, a different one in each of the four signpost niches and
#   in each of the four goal niches (one of each bare): one look into any niche names the
#   place, log 4 nats, and a goal image (a look into a goal niche) names its place too.
# A camera 0.35 m up sees over a kerb to the floor of a 0.6 m deep niche only from within about
# 0.8 m of it: from the middle of the square not one pixel of a mat shows. So from a start
# there a robot must go and look; a signpost niche is the nearest look (1.3 m from the centre,
# a goal niche 1.9 m), and a blind guess drives to a goal niche that is wrong three times in
# four, and a corner or the far side of the square away from the right one.
SQUARE = ROOM_W  # m: the square's side, the room's width
SQUARE_CENTRE = (SQUARE / 2, SQUARE / 2)
# the mats of the four signpost niches and of the four goal niches, south, east, north, west
# (None: bare), the most contrast on the dark floor within each set
SQUARE_SIGN_MATS = ("white", "yellow", "red", None)
SQUARE_GOAL_MATS = ("orange", "blue", "black", None)
SQUARE_SIGN_X = SQUARE / 2  # a signpost niche's axis, along the south wall (the others: turned)
SQUARE_GOAL_X = SQUARE_SIGN_X + 2 * (NICHE_HALF_W + WARDROBE_HALF_W)  # a goal niche's axis
TALL_KERB = 1  # the kerb style of the square's niches (scene.KERB_SIZES)


def turn_pose(pose: tuple[float, float, float], k: int) -> tuple[float, float, float]:
    """``pose`` (x, y, yaw) turned by ``k`` quarter turns counter-clockwise about the square's
    centre, yaw in (−π, π]."""
    cx, cy = SQUARE_CENTRE
    x, y, yaw = pose
    for _ in range(k % 4):
        x, y, yaw = cx - (y - cy), cy + (x - cx), yaw + math.pi / 2
    return x, y, math.atan2(math.sin(yaw), math.cos(yaw))


def turn(item: Item, k: int) -> Item:
    """``item`` turned by ``k`` quarter turns counter-clockwise about the square's centre."""
    x, y, yaw = turn_pose((item.x, item.y, item.yaw), k)
    return replace(item, name=f"{item.name}_{k % 4}", x=x, y=y, yaw=yaw)


def aliased_square_items() -> list[Item]:
    """Every placement of the square room: the partition, one side turned four times, and the
    mats."""
    off = NICHE_HALF_W + WARDROBE_HALF_W
    side = [Item("wardrobe", f"wardrobe_{k}", x, 0.3, math.pi / 2) for k, x in
            enumerate((SQUARE_SIGN_X - off, SQUARE_SIGN_X + off, SQUARE_GOAL_X + off))]
    # against the wardrobes' fronts (0.6 m from the wall)
    side += [Item("kerb", f"kerb_{name}", x, 0.63, math.pi / 2, style=TALL_KERB)
             for name, x in (("sign", SQUARE_SIGN_X), ("goal", SQUARE_GOAL_X))]
    items = [Item("partition", "partition", ROOM_W / 2, (SQUARE + ROOM_L) / 2, -math.pi / 2)]
    items += [turn(it, k) for k in range(4) for it in side]
    for name, x, mats in (("sign", SQUARE_SIGN_X, SQUARE_SIGN_MATS),
                          ("goal", SQUARE_GOAL_X, SQUARE_GOAL_MATS)):
        items += [turn(Item("sign", f"mat_{name}", x, 0.0, math.pi / 2, color=c, style=2), k)
                  for k, c in enumerate(mats) if c is not None]
    return items


VARIANTS = ("main", "unseen", "aliased", "aliased-sign", "aliased-square")
# how walls, floor and light are finished: "office" (tinted walls, textured floor, slanted
# daylight), "plain" (alike in every direction: what the aliased room's symmetry needs) or
# "square" (plain, its lights turned alike about the square's centre)
FINISH = {"main": "office", "unseen": "office", "aliased": "plain", "aliased-sign": "plain",
          "aliased-square": "square"}


def finish_for(variant: str) -> str:
    return FINISH[variant.split("+")[0]]


def items_for(variant: str = "main") -> list[Item]:
    """Placements of ``variant``: ``main`` | ``unseen`` (adds the blue and yellow stools) |
    ``aliased`` (two halves alike but for one cue, :func:`aliased_items`) | ``aliased-sign``
    (the same, its cues off the natural paths, :func:`aliased_sign_items`) |
    ``aliased-square`` (four places alike, :func:`aliased_square_items`), each
    optionally followed by colour swaps ``+swap:<stool>=<colour>``, e.g. ``main+swap:red_a=blue``.
    """
    base, *mods = variant.split("+")
    if base not in VARIANTS:
        raise ValueError(f"variant must start with one of {VARIANTS}, got {variant!r}")
    builders = {"aliased": aliased_items, "aliased-sign": aliased_sign_items,
                "aliased-square": aliased_square_items}
    items = builders.get(base, base_items)()
    if base == "unseen":
        items += list(UNSEEN_STOOLS)
    for mod in mods:
        if not mod.startswith("swap:") or "=" not in mod:
            raise ValueError(f"variant modifier must be 'swap:<stool>=<colour>', got {mod!r}")
        name, colour = mod[len("swap:"):].split("=", 1)
        if colour not in COLORS:
            raise ValueError(f"variant {variant!r}: colour must be one of {sorted(COLORS)}, "
                             f"got {colour!r}")
        stools = [i for i, it in enumerate(items) if it.kind == "stool" and it.name == name]
        if not stools:
            names = [it.name for it in items if it.kind == "stool"]
            raise ValueError(f"variant {variant!r}: no stool named {name!r} (have {names})")
        items[stools[0]] = replace(items[stools[0]], color=colour)
    return items
