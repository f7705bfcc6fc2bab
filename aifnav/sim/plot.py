"""Top-down map of the room like the paper's Fig. 5(b): furniture footprints, the nine
patterns as numbered arrows, goal areas, and the floor the robot's centre can reach."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from aifnav.sim.layout import COLORS, ROOM_L, ROOM_W
from aifnav.sim.patterns import GOAL_RADIUS, GOAL_YAW_TOL, PATTERNS, VARIANT_PATTERNS

if TYPE_CHECKING:
    from aifnav.sim.room import Room

ROLE_COLORS = {"interior": "tab:blue", "wall": "tab:red", "goal": "tab:green"}


def draw_room(ax, variant: str = "main", room: Room | None = None, patterns: bool = True,
              free: bool = True) -> None:
    """Draw the room onto the matplotlib axes ``ax`` (x right, y up, metres): furniture
    footprints (MuJoCo's colliding geoms, higher ones on top), the door, stool names, the floor
    the robot's centre can reach (``free``), and the nine patterns + goal areas (``patterns``).
    Builds a ``Room(variant)`` when ``room`` is not given."""
    import matplotlib.pyplot as plt
    import mujoco
    from matplotlib.patches import Circle, Polygon, Rectangle, Wedge

    own = room is None
    if own:
        from aifnav.sim.room import Room

        room = Room(variant)
    m = room.model
    ax.add_patch(Rectangle((0, 0), ROOM_W, ROOM_L, fc="none", ec="black", lw=2, zorder=3))
    if free:  # where the robot's centre can be: light blue
        grid = room.free_grid(0.05)
        ax.imshow(np.where(grid, 1.0, np.nan), origin="lower", extent=(0, ROOM_W, 0, ROOM_L),
                  cmap="Blues", vmin=0, vmax=6, interpolation="nearest", zorder=0)
    mujoco.mj_kinematics(m, room.data)
    solid = [g for g in range(m.ngeom)
             if m.geom_conaffinity[g] and m.geom_type[g] in (5, 6)]  # 5 cylinder, 6 box

    def top(g: int) -> float:
        half_height = m.geom_size[g, 2] if m.geom_type[g] == 6 else m.geom_size[g, 1]
        return float(room.data.geom_xpos[g, 2] + half_height)

    # higher geoms last, as seen from above (a table top over its tucked-in chairs)
    solid.sort(key=top)
    for g in solid:
        rgb = tuple(float(c) for c in m.geom_rgba[g, :3])
        pos = room.data.geom_xpos[g]
        if m.geom_type[g] == 5:
            ax.add_patch(Circle(pos[:2], m.geom_size[g, 0], fc=rgb, ec="0.3", lw=0.3))
        else:
            mat = room.data.geom_xmat[g].reshape(3, 3)
            hx, hy = m.geom_size[g, :2]
            corners = [pos[:2] + sx * hx * mat[:2, 0] + sy * hy * mat[:2, 1]
                       for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            ax.add_patch(Polygon(corners, closed=True, fc=rgb, ec="0.3", lw=0.3))
    for item in room.items:
        if item.kind in ("door", "poster"):
            # along its wall (yaw: into the room), drawn just inside it
            c, s = math.cos(item.yaw), math.sin(item.yaw)
            x, y = item.x + 0.02 * c, item.y + 0.02 * s
            color = "saddlebrown" if item.kind == "door" else COLORS[item.color or "orange"]
            ax.plot([x + 0.45 * s, x - 0.45 * s], [y - 0.45 * c, y + 0.45 * c], color=color,
                    lw=6)
            ax.text(x + 0.15 * c, y + 0.15 * s, "door" if item.kind == "door" else "cue",
                    ha="center", va="center", fontsize=7)
        elif item.kind == "sign":
            from aifnav.sim.scene import SIGN_SIZES

            c, s = math.cos(item.yaw), math.sin(item.yaw)
            x, y, hw = item.x + 0.03 * c, item.y + 0.03 * s, SIGN_SIZES[item.style][0]
            rgb = COLORS[item.color or "orange"]
            if item.style == 2:  # a floor mat: its outline, so a white one shows
                d = 2 * SIGN_SIZES[2][1]
                ax.add_patch(Polygon([(x + hw * s, y - hw * c), (x - hw * s, y + hw * c),
                                      (x - hw * s + d * c, y + hw * c + d * s),
                                      (x + hw * s + d * c, y - hw * c + d * s)],
                                     closed=True, fc=rgb, ec="0.2", lw=0.8))
            else:
                ax.plot([x + hw * s, x - hw * s], [y - hw * c, y + hw * c], color=rgb, lw=4)
            ax.text(x + 0.3 * c, y + 0.3 * s, item.name.replace("_", " "), ha="center",
                    va="center", fontsize=6, rotation=90 if abs(s) < 0.5 else 0)
        elif item.kind == "stool":
            ax.text(item.x, item.y - 0.3, item.name, ha="center", va="top", fontsize=6)
    if patterns:
        shown = VARIANT_PATTERNS.get(room.variant.split("+")[0], PATTERNS)
        for pid, pat in shown.items():
            color = ROLE_COLORS[pat.role]
            if pat.role == "goal":
                deg, tol = math.degrees(pat.yaw), math.degrees(GOAL_YAW_TOL)
                ax.add_patch(Circle((pat.x, pat.y), GOAL_RADIUS, fc="none", ec=color, ls="--",
                                    lw=1))
                ax.add_patch(Wedge((pat.x, pat.y), GOAL_RADIUS, deg - tol, deg + tol, fc=color,
                                   alpha=0.15))
            dx, dy = 0.45 * math.cos(pat.yaw), 0.45 * math.sin(pat.yaw)
            ax.annotate("", xy=(pat.x + dx, pat.y + dy), xytext=(pat.x, pat.y),
                        arrowprops=dict(arrowstyle="-|>", color=color, lw=2))
            # the number sits just past the arrow head
            ax.text(pat.x + 1.45 * dx, pat.y + 1.45 * dy, str(pid), color="white", fontsize=8,
                    ha="center", va="center", fontweight="bold",
                    bbox=dict(boxstyle="circle,pad=0.2", fc=color, ec="none"))
        handles = [plt.Line2D([], [], color=c, lw=2, label=f"{r}-facing" if r != "goal" else r)
                   for r, c in ROLE_COLORS.items()]
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=3,
                  fontsize=8, frameon=False)
    ax.set_xlim(-0.1, ROOM_W + 0.1)
    ax.set_ylim(-0.1, ROOM_L + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if own:
        room.close()


def draw_map(room: Room, out: str | Path, title: str | None = None,
             poses: np.ndarray | None = None) -> Path:
    """Write the map PNG (paper Fig. 5b); ``poses`` (N, 3) optionally adds a trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 7.6))
    draw_room(ax, room=room)
    if poses is not None:
        p = np.asarray(poses).reshape(-1, 3)
        ax.plot(p[:, 0], p[:, 1], lw=0.4, color="tab:purple", alpha=0.6)
    ax.set_title(title or f"aifnav room ({room.variant}): {ROOM_W} × {ROOM_L} m, "
                 f"goal area {GOAL_RADIUS} m / {math.degrees(GOAL_YAW_TOL):.0f}°", fontsize=9)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return out
