"""Layout → MuJoCo model: every piece of furniture built from boxes and cylinders, in code.

Collision filtering keeps the contact query cheap and meaningful: furniture and walls have
``contype=0, conaffinity=1``, the robot footprint ``contype=1, conaffinity=0``, the floor neither,
so the only contacts MuJoCo ever reports are robot–obstacle ones. Walls are planes (half-spaces),
so the robot cannot leave the room even through a numerical crack.

Rendering settings follow DESIGN §5: shadows and multisampling off (``shadowsize=0``,
``offsamples=0``, ``castshadow=false``), which is the difference between ~2 ms and ~70 ms a frame.
Geom groups: 0 furniture, 1 decor (non-colliding), 2 ceiling (hidden in the overhead view),
3 robot (hidden from its own camera).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from aifnav import presets
from aifnav.sim.layout import (
    COLORS,
    DESK_DEPTH,
    DESK_WIDTH,
    NICHE_HALF_W,
    ROOM_H,
    ROOM_L,
    ROOM_W,
    SQUARE,
    SQUARE_CENTRE,
    TABLE_LEN,
    TABLE_WID,
    Item,
)

ROBOT_RADIUS = presets.ROBOT_RADIUS  # m, TurtleBot 4 footprint (one number: presets)
# The footprint cylinder spans z ∈ [0.02, 0.36]: the TurtleBot 4 is 351.5 mm tall (Clearpath's
# spec) with the camera on its top plate. It was 0.78 m tall, so that desk and table tops
# counted as walls; but then nearly every contact the methods made in the twin was with
# something a real TurtleBot 4 passes under: dining-chair and stool seats (0.41 m up), the
# table top (0.71 m), desk-chair backrests (issue 22, results/nav/range). What it meets now
# is what the paper's robot met: legs, chair bases, panels, walls.
ROBOT_BOTTOM = 0.02  # m, the footprint's underside (the floor is not an obstacle)
ROBOT_TOP = 0.36
CONTACT_MARGIN = 0.02  # m, "touching" band used for collision-onset hysteresis
CAMERA_HEIGHT = 0.35  # m, top plate
CAMERA_FORWARD = 0.08  # m, ahead of the robot centre
CAMERA_FOVY = 90.0  # deg; with a 4:3 image this is ~106° horizontally (wide-angle)
CAMERA_TILT = 5.0  # deg down

BLACK_CHAIR = (0.045, 0.045, 0.05)
DESK_TOP = (0.86, 0.85, 0.8)
DESK_PANEL = (0.55, 0.56, 0.58)
WOOD = (0.62, 0.44, 0.26)
DARK_WOOD = (0.36, 0.22, 0.12)
FABRIC = (0.66, 0.58, 0.44)
SCREEN = (0.03, 0.03, 0.035)


@dataclass(frozen=True)
class Part:
    """A primitive in its item's frame: box half-sizes or cylinder (radius, half-height)."""

    shape: str  # "box" | "cylinder"
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    rgb: tuple[float, float, float]
    yaw: float = 0.0
    collide: bool = True


def _box(hx, hy, hz, x, y, z, rgb, yaw=0.0, collide=True) -> Part:
    return Part("box", (hx, hy, hz), (x, y, z), rgb, yaw, collide)


def _cyl(r, hz, x, y, z, rgb, collide=True) -> Part:
    return Part("cylinder", (r, hz), (x, y, z), rgb, 0.0, collide)


def desk_parts(style: int) -> list[Part]:
    """Panel desk, front edge at local +x; a monitor (style 0) or a laptop (style 1)."""
    hd, hw = DESK_DEPTH / 2, DESK_WIDTH / 2
    parts = [
        _box(hd, hw, 0.015, 0, 0, 0.705, DESK_TOP),
        _box(hd - 0.02, 0.015, 0.345, 0, hw - 0.02, 0.345, DESK_PANEL),
        _box(hd - 0.02, 0.015, 0.345, 0, -hw + 0.02, 0.345, DESK_PANEL),
        _box(0.01, hw - 0.04, 0.2, -hd + 0.06, 0, 0.47, DESK_PANEL),  # modesty panel
    ]
    if style == 0:
        parts += [
            _box(0.015, 0.02, 0.08, -0.14, 0.05, 0.8, SCREEN, collide=False),
            _box(0.015, 0.28, 0.17, -0.12, 0.05, 0.99, SCREEN, collide=False),
        ]
    else:
        parts += [
            _box(0.01, 0.17, 0.12, -0.1, -0.1, 0.85, (0.7, 0.7, 0.72), collide=False),
            _box(0.11, 0.14, 0.03, -0.05, 0.3, 0.75, (0.9, 0.9, 0.88), collide=False),  # papers
        ]
    return parts


def desk_chair_parts() -> list[Part]:
    """Black swivel chair: five-star base, gas pole, seat, backrest, armrests; faces local +x.
    (Few parts on purpose: render time grows ~12 µs per geom on a software GL.)"""
    parts = [_cyl(0.03, 0.19, 0, 0, 0.24, BLACK_CHAIR)]
    for k in range(5):
        a = 2 * math.pi * k / 5
        parts.append(_box(0.14, 0.022, 0.025, 0.14 * math.cos(a), 0.14 * math.sin(a), 0.045,
                          BLACK_CHAIR, yaw=a))
    parts += [
        _box(0.24, 0.24, 0.045, 0, 0, 0.45, BLACK_CHAIR),
        _box(0.035, 0.22, 0.25, -0.235, 0, 0.82, BLACK_CHAIR),
        _box(0.02, 0.04, 0.12, -0.23, 0, 0.5, BLACK_CHAIR),
    ]
    for s in (-1, 1):
        parts.append(_box(0.13, 0.025, 0.06, -0.02, s * 0.24, 0.6, BLACK_CHAIR))
    return parts


def table_parts() -> list[Part]:
    """Meeting table, long axis local x."""
    hl, hw = TABLE_LEN / 2, TABLE_WID / 2
    parts = [_box(hl, hw, 0.02, 0, 0, 0.73, WOOD),
             _box(hl - 0.08, hw - 0.08, 0.04, 0, 0, 0.67, DARK_WOOD)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_cyl(0.035, 0.355, sx * (hl - 0.1), sy * (hw - 0.1), 0.355, DARK_WOOD))
    return parts


def dining_chair_parts() -> list[Part]:
    """Wooden dining chair with a fabric seat; faces local +x."""
    parts = [_box(0.21, 0.21, 0.03, 0, 0, 0.45, FABRIC)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_box(0.02, 0.02, 0.21, sx * 0.18, sy * 0.18, 0.21, DARK_WOOD))
        parts.append(_box(0.02, 0.02, 0.24, -0.19, sx * 0.18, 0.72, DARK_WOOD))
    parts += [_box(0.02, 0.2, 0.07, -0.19, 0, 0.86, DARK_WOOD),
              _box(0.015, 0.17, 0.03, -0.19, 0, 0.62, DARK_WOOD)]
    return parts


def stool_parts(color: str) -> list[Part]:
    rgb = COLORS[color]
    legs = tuple(0.7 * c for c in rgb) if color != "black" else (0.12, 0.12, 0.12)
    parts = [_cyl(0.17, 0.03, 0, 0, 0.44, rgb)]
    for k in range(4):
        a = math.pi / 4 + k * math.pi / 2
        parts.append(_cyl(0.015, 0.205, 0.12 * math.cos(a), 0.12 * math.sin(a), 0.205, legs))
    return parts


def door_parts() -> list[Part]:
    """Door on a wall; local +x points into the room."""
    frame = (0.8, 0.8, 0.78)
    return [
        _box(0.02, 0.5, 1.06, 0.01, 0, 1.06, frame, collide=False),
        _box(0.025, 0.45, 1.02, 0.02, 0, 1.02, (0.45, 0.28, 0.14), collide=False),
        _box(0.03, 0.06, 0.012, 0.05, -0.35, 1.0, (0.75, 0.75, 0.7), collide=False),
    ]


def whiteboard_parts() -> list[Part]:
    return [_box(0.015, 0.85, 0.55, 0.015, 0, 1.4, (0.6, 0.6, 0.62), collide=False),
            _box(0.02, 0.82, 0.52, 0.02, 0, 1.4, (0.96, 0.96, 0.95), collide=False),
            _box(0.04, 0.6, 0.015, 0.04, 0, 0.86, (0.6, 0.6, 0.62), collide=False)]


def shelf_parts() -> list[Part]:
    """Bookshelf against a wall (local +x into the room): rows of books on four shelves, each
    row a few coloured blocks (few geoms, same look at 240 × 320)."""
    rng = np.random.default_rng(3)
    wood = (0.7, 0.58, 0.42)
    parts = [_box(0.18, 0.6, 0.9, 0, 0, 0.9, wood)]
    palette = [(0.7, 0.15, 0.1), (0.15, 0.3, 0.6), (0.85, 0.75, 0.5), (0.2, 0.45, 0.25),
               (0.9, 0.9, 0.85), (0.3, 0.3, 0.32)]
    for level in range(4):
        z0 = 0.08 + level * 0.44
        widths = rng.uniform(0.5, 1.5, size=4)
        edges = -0.55 + 1.1 * np.concatenate([[0.0], np.cumsum(widths) / widths.sum()])
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            h = float(rng.uniform(0.12, 0.17))
            rgb = palette[int(rng.integers(len(palette)))]
            parts.append(_box(0.02, (b - a) / 2 - 0.005, h, 0.18, (a + b) / 2, z0 + h, rgb,
                              collide=False))
    return parts


def cabinet_parts() -> list[Part]:
    grey = (0.72, 0.73, 0.74)
    return [_box(0.22, 0.45, 0.5, 0, 0, 0.5, grey),
            _box(0.005, 0.005, 0.08, 0.225, -0.05, 0.7, (0.3, 0.3, 0.3), collide=False),
            _box(0.005, 0.005, 0.08, 0.225, 0.05, 0.7, (0.3, 0.3, 0.3), collide=False),
            _cyl(0.12, 0.12, 0, 0.25, 1.12, (0.35, 0.22, 0.12)),  # plant pot
            _cyl(0.2, 0.2, 0, 0.25, 1.42, (0.18, 0.45, 0.15), collide=False)]


def wardrobe_parts() -> list[Part]:
    """Tall wardrobe against a wall (local +x into the room): two of them make a recess."""
    body = (0.78, 0.76, 0.72)
    return [_box(0.3, 0.25, 0.95, 0, 0, 0.95, body),
            _box(0.005, 0.003, 0.85, 0.3, 0, 1.0, (0.4, 0.4, 0.4), collide=False),
            _box(0.006, 0.01, 0.08, 0.3, 0.06, 1.0, (0.3, 0.3, 0.3), collide=False)]


def poster_parts(color: str) -> list[Part]:
    """The cue (local +x into the room): a poster on the wall, 1.1 × 1.2 m from 0.45 m up, and
    a mat of the same colour on the floor before it, 0.55 m deep: seen, never touched (nor
    seen by the LiDAR: the mat is 3 mm high)."""
    rgb = COLORS[color]
    return [_box(0.004, 0.57, 0.62, 0.004, 0, 1.05, (0.95, 0.95, 0.93), collide=False),
            _box(0.008, 0.53, 0.58, 0.008, 0, 1.05, rgb, collide=False),
            _box(0.275, 0.55, 0.0015, 0.285, 0, 0.0015, rgb, collide=False)]


# a sign's (half width, half height, centre height), m, by its style: 1 a sign on a wall or a
# face (the goal cue: small, so that from across the room it covers a fraction of a thumbnail
# pixel); 2 a mat on the floor before a wall (the signpost: seen from a camera 0.35 m up it
# shrinks with the cube of the distance, so only a robot within about 1 m sees it), its height
# its half depth from the wall
SIGN_SIZES = {1: (0.2, 0.22, 0.45), 2: (0.35, 0.28, 0.0015)}


def sign_parts(color: str, style: int) -> list[Part]:
    """A sign (local +x out of its wall), 8 mm thick with a white border, or a 3 mm floor mat:
    seen, never touched, and within 1 cm of the bare wall or floor to the LiDAR."""
    if style not in SIGN_SIZES:
        raise ValueError(f"sign style must be one of {sorted(SIGN_SIZES)}, got {style!r}")
    hw, hh, z = SIGN_SIZES[style]
    if style == 2:
        return [_box(hh, hw, z, hh + 0.02, 0, z, COLORS[color], collide=False)]
    return [_box(0.004, hw + 0.03, hh + 0.03, 0.004, 0, z, (0.95, 0.95, 0.93), collide=False),
            _box(0.008, hw, hh, 0.008, 0, z, COLORS[color], collide=False)]


# a kerb's (half depth, half height), m, by its style, under the LiDAR's plane (0.193 m), so
# that the camera sees a niche's floor only from close by: 0, 8 cm high (from the signpost
# room's axis, 1.7 m off, it hides all but the back 10 cm of the floor behind it); 1, 12 cm
# high (the square room's: a camera 0.35 m up sees over it to the back of a 0.6 m niche only
# from within about 0.8 m of it)
KERB_SIZES = {0: (0.03, 0.04), 1: (0.03, 0.06)}
KERB_HALF = KERB_SIZES[0]


def kerb_parts(half_width: float, style: int = 0) -> list[Part]:
    """A low kerb across a niche's mouth (local +x into the room), ``half_width`` along it."""
    if style not in KERB_SIZES:
        raise ValueError(f"kerb style must be one of {sorted(KERB_SIZES)}, got {style!r}")
    hd, hh = KERB_SIZES[style]
    return [_box(hd, half_width, hh, 0, 0, hh, (0.78, 0.76, 0.72))]


# the plain finish's walls, which the partition's face must match
PLAIN_WALL = (0.83, 0.82, 0.79)
SKIRTING = (0.25, 0.25, 0.27)


def partition_parts(half_depth: float, half_width: float) -> list[Part]:
    """A wall from floor to ceiling (local +x into the room), ``half_depth`` × ``half_width``,
    finished as the plain walls with their skirting board: to the camera and the LiDAR another
    wall."""
    return [_box(half_depth, half_width, ROOM_H / 2, 0, 0, ROOM_H / 2, PLAIN_WALL),
            _box(0.005, half_width, 0.04, half_depth + 0.005, 0, 0.04, SKIRTING,
                 collide=False)]


def item_parts(item: Item) -> list[Part]:
    builders = {
        "desk": lambda it: desk_parts(it.style),
        "desk_chair": lambda it: desk_chair_parts(),
        "table": lambda it: table_parts(),
        "dining_chair": lambda it: dining_chair_parts(),
        "stool": lambda it: stool_parts(it.color or "red"),
        "door": lambda it: door_parts(),
        "whiteboard": lambda it: whiteboard_parts(),
        "shelf": lambda it: shelf_parts(),
        "cabinet": lambda it: cabinet_parts(),
        "wardrobe": lambda it: wardrobe_parts(),
        "poster": lambda it: poster_parts(it.color or "orange"),
        "sign": lambda it: sign_parts(it.color or "orange", it.style),
        "kerb": lambda it: kerb_parts(NICHE_HALF_W, it.style),
        # the square room's: it fills the room north of the square (layout.SQUARE)
        "partition": lambda it: partition_parts((ROOM_L - SQUARE) / 2, ROOM_W / 2),
    }
    if item.kind not in builders:
        raise ValueError(f"item {item.name!r}: kind must be one of {sorted(builders)}, "
                         f"got {item.kind!r}")
    return builders[item.kind](item)


def _f(*v: float) -> str:
    return " ".join(f"{x:.5g}" for x in v)


FINISHES = ("office", "plain", "square")


def _wall_textures(asset: ET.Element, finish: str) -> None:
    if finish in ("plain", "square"):
        # one flat tint everywhere, no speckle: a random texture differs between twin poses
        for name in ("west", "north", "east", "south"):
            ET.SubElement(asset, "material", name=f"wall_{name}", rgba=f"{_f(*PLAIN_WALL)} 1",
                          specular="0", shininess="0")
        ET.SubElement(asset, "material", name="floor", rgba="0.39 0.4 0.44 1", specular="0",
                      shininess="0")
        return
    # Slightly different tints per wall: enough to be real, far too little to break the aliasing.
    tints = {"west": (0.84, 0.83, 0.79), "north": (0.82, 0.82, 0.8), "east": (0.85, 0.83, 0.8),
             "south": (0.8, 0.81, 0.8)}
    for name, rgb in tints.items():
        ET.SubElement(asset, "texture", name=f"tex_{name}", type="2d", builtin="flat",
                      rgb1=_f(*rgb), mark="random", random="0.04",
                      markrgb=_f(*(c * 0.9 for c in rgb)), width="256", height="256")
        ET.SubElement(asset, "material", name=f"wall_{name}", texture=f"tex_{name}",
                      texrepeat="6 6", specular="0", shininess="0")
    ET.SubElement(asset, "texture", name="tex_floor", type="2d", builtin="checker",
                  rgb1="0.4 0.41 0.45", rgb2="0.36 0.37 0.41", mark="random", random="0.08",
                  markrgb="0.3 0.31 0.34", width="256", height="256")
    ET.SubElement(asset, "material", name="floor", texture="tex_floor",
                  texrepeat=_f(ROOM_W / 1.0, ROOM_L / 1.0), specular="0", shininess="0")


def _walls(world: ET.Element) -> None:
    h = ROOM_H / 2
    walls = [("west", (0, ROOM_L / 2, h), "1 0 0", (h, ROOM_L / 2)),
             ("east", (ROOM_W, ROOM_L / 2, h), "-1 0 0", (h, ROOM_L / 2)),
             ("south", (ROOM_W / 2, 0, h), "0 1 0", (ROOM_W / 2, h)),
             ("north", (ROOM_W / 2, ROOM_L, h), "0 -1 0", (ROOM_W / 2, h))]
    for name, pos, zaxis, size in walls:
        ET.SubElement(world, "geom", name=f"wall_{name}", type="plane", pos=_f(*pos),
                      zaxis=zaxis, size=_f(*size, 0.25), material=f"wall_{name}",
                      contype="0", conaffinity="1", group="0")
    # Dark skirting board along every wall (decor, inside the wall half-space).
    skirt = SKIRTING
    for pos, size in [((0.005, ROOM_L / 2, 0.04), (0.005, ROOM_L / 2, 0.04)),
                      ((ROOM_W - 0.005, ROOM_L / 2, 0.04), (0.005, ROOM_L / 2, 0.04)),
                      ((ROOM_W / 2, 0.005, 0.04), (ROOM_W / 2, 0.005, 0.04)),
                      ((ROOM_W / 2, ROOM_L - 0.005, 0.04), (ROOM_W / 2, 0.005, 0.04))]:
        ET.SubElement(world, "geom", type="box", pos=_f(*pos), size=_f(*size),
                      rgba=_f(*skirt, 1), contype="0", conaffinity="0", group="1")
    ET.SubElement(world, "geom", name="floor", type="plane", pos=_f(ROOM_W / 2, ROOM_L / 2, 0),
                  size=_f(ROOM_W / 2, ROOM_L / 2, 0.25), material="floor", contype="0",
                  conaffinity="0", group="1")
    ET.SubElement(world, "geom", name="ceiling", type="plane",
                  pos=_f(ROOM_W / 2, ROOM_L / 2, ROOM_H), zaxis="0 0 -1",
                  size=_f(ROOM_W / 2, ROOM_L / 2, 0.25), rgba="0.93 0.93 0.92 1",
                  contype="0", conaffinity="0", group="2")


def _lights(world: ET.Element, finish: str) -> None:
    # the two ceiling spots are each other's twins (180° about the centre) in "office" and
    # "plain"; "square" has four, each half as bright, turned 90° apart about the square's
    # centre
    spots, diffuse = [(1.6, 1.6), (3.1, 4.7)], "0.32 0.32 0.3"
    if finish == "square":
        cx, cy = SQUARE_CENTRE
        d = SQUARE / 2 - 1.6  # as far from the centre along each axis as the room's spots
        spots, diffuse = [(cx + d, cy + d), (cx - d, cy + d), (cx - d, cy - d),
                          (cx + d, cy - d)], "0.16 0.16 0.15"
    for i, (x, y) in enumerate(spots):
        ET.SubElement(world, "light", name=f"ceiling_{i}", type="spot", pos=_f(x, y, ROOM_H - 0.05),
                      dir="0 0 -1", cutoff="75", exponent="1", castshadow="false",
                      diffuse=diffuse, specular="0 0 0", attenuation="1 0.05 0")
    # slanted daylight lights twin faces unlike; "plain" and "square" let it fall straight down
    sky = "0.25 0.15 -1" if finish == "office" else "0 0 -1"
    ET.SubElement(world, "light", name="sky", type="directional", pos=_f(2.35, 3.15, 5),
                  dir=sky, castshadow="false", diffuse="0.25 0.25 0.25",
                  specular="0 0 0")


def _robot(world: ET.Element, top: float = ROBOT_TOP) -> None:
    half = (top - ROBOT_BOTTOM) / 2
    body = ET.SubElement(world, "body", name="robot", pos="0 0 0")
    ET.SubElement(body, "joint", name="robot_x", type="slide", axis="1 0 0")
    ET.SubElement(body, "joint", name="robot_y", type="slide", axis="0 1 0")
    ET.SubElement(body, "joint", name="robot_yaw", type="hinge", axis="0 0 1")
    ET.SubElement(body, "geom", name="robot_footprint", type="cylinder",
                  size=_f(ROBOT_RADIUS, half), pos=_f(0, 0, ROBOT_BOTTOM + half),
                  contype="1", conaffinity="0", margin=_f(CONTACT_MARGIN), group="3",
                  rgba="0.15 0.15 0.15 1")
    t = math.radians(CAMERA_TILT)
    # MuJoCo cameras look along their −z with +y up: x_cam = −y_body (right), y_cam = up tilted
    # forward by the tilt angle, so the view points forward and slightly down.
    ET.SubElement(body, "camera", name="front", pos=_f(CAMERA_FORWARD, 0, CAMERA_HEIGHT),
                  xyaxes=_f(0, -1, 0, math.sin(t), 0, math.cos(t)), fovy=_f(CAMERA_FOVY))


def build_xml(items: list[Item], robot_top: float = ROBOT_TOP, finish: str = "office") -> str:
    """The MJCF text of the room with ``items`` and the robot (its footprint cylinder up to
    ``robot_top`` m: another height only to ask what a taller body would touch); ``finish``
    (:data:`FINISHES`) of walls, floor and light, ``layout.finish_for`` a variant's."""
    if finish not in FINISHES:
        raise ValueError(f"finish must be one of {FINISHES}, got {finish!r}")
    root = ET.Element("mujoco", model="aifnav_room")
    ET.SubElement(root, "compiler", angle="radian")
    option = ET.SubElement(root, "option", timestep="0.01")
    # The midphase (per-body AABB tree) drops pairs whose boxes do not overlap, ignoring the
    # margin, so distances within the margin would be missed: the touching band and the
    # look-ahead clearance need every pair the broadphase (which honours margins) passes.
    ET.SubElement(option, "flag", midphase="disable")
    visual = ET.SubElement(root, "visual")
    # Coarse cylinder tessellation: invisible at 240 × 320, and every triangle costs on llvmpipe.
    ET.SubElement(visual, "quality", shadowsize="0", offsamples="0", numslices="12",
                  numstacks="2")
    ET.SubElement(visual, "headlight", ambient="0.38 0.38 0.38", diffuse="0.22 0.22 0.22",
                  specular="0 0 0")
    ET.SubElement(visual, "map", znear="0.01", zfar="30")
    ET.SubElement(visual, "global", offwidth="1280", offheight="1280")
    asset = ET.SubElement(root, "asset")
    _wall_textures(asset, finish)
    world = ET.SubElement(root, "worldbody")
    _walls(world)
    _lights(world, finish)
    ET.SubElement(world, "camera", name="overhead", pos=_f(ROOM_W / 2, ROOM_L / 2, 7.5),
                  xyaxes="1 0 0 0 1 0", fovy="50")
    for item in items:
        c, s = math.cos(item.yaw), math.sin(item.yaw)
        for k, p in enumerate(item_parts(item)):
            x = item.x + c * p.pos[0] - s * p.pos[1]
            y = item.y + s * p.pos[0] + c * p.pos[1]
            attrs = {"name": f"{item.name}/{k}", "type": p.shape, "size": _f(*p.size),
                     "pos": _f(x, y, p.pos[2]), "euler": _f(0, 0, item.yaw + p.yaw),
                     "rgba": _f(*p.rgb, 1), "contype": "0",
                     "conaffinity": "1" if p.collide else "0", "group": "0" if p.collide else "1"}
            ET.SubElement(world, "geom", attrs)
    _robot(world, robot_top)
    return ET.tostring(root, encoding="unicode")


def build_model(items: list[Item], robot_top: float = ROBOT_TOP, finish: str = "office"):
    """Compiled ``mujoco.MjModel`` for ``items`` (MuJoCo imported here, not at module import)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_xml(items, robot_top, finish))
