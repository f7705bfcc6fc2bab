"""``aifnav sim snapshot`` (camera view at a pattern or pose) and ``aifnav sim map``."""

from __future__ import annotations

import argparse
from pathlib import Path

MULTI_COMMAND = True


def _parse_pose(text: str) -> tuple[float, float, float]:
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError as e:
        raise ValueError(f"--pose must be x,y,yaw (m, m, rad), got {text!r}") from e
    return x, y, yaw


def _parse_hw(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as e:
        raise ValueError(f"--hw must be HxW, got {text!r}") from e
    return h, w


def add_args(parser: argparse.ArgumentParser, word: str) -> None:
    parser.add_argument("--variant", default="main",
                        help="main | unseen | aliased | aliased-sign, + swaps like "
                             "main+swap:red_a=blue")
    parser.add_argument("--out", required=True,
                        help="PNG path (a directory with --pattern all)")
    if word == "snapshot":
        where = parser.add_mutually_exclusive_group(required=True)
        where.add_argument("--pattern", help="pattern 1..9, or 'all' (writes pattern_N.png)")
        where.add_argument("--pose", help="x,y,yaw in the room frame (m, m, rad)")
        parser.add_argument("--hw", default="240x320", help="image size HxW")


def run(args: argparse.Namespace) -> int:
    import cv2

    from aifnav.sim.patterns import PATTERNS, pattern
    from aifnav.sim.room import Room

    word = args.command[-1]
    if word == "map":
        with Room(args.variant) as room:
            from aifnav.sim.plot import draw_map

            print(f"wrote {draw_map(room, args.out)}")
        return 0
    with Room(args.variant, camera_hw=_parse_hw(args.hw)) as room:
        if args.pose is not None:
            shots = {Path(args.out): _parse_pose(args.pose)}
        elif args.pattern == "all":
            shots = {Path(args.out) / f"pattern_{k}.png": p.pose for k, p in PATTERNS.items()}
        else:
            try:
                pid = int(args.pattern)
            except ValueError as e:
                raise ValueError(f"--pattern must be 1..9 or 'all', got {args.pattern!r}") from e
            shots = {Path(args.out): pattern(pid).pose}
        for path, pose in shots.items():
            room.reset(pose)
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(room.render(), cv2.COLOR_RGB2BGR))
            print(f"wrote {path}  pose=({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.2f})")
    return 0
