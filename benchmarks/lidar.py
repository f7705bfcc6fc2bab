"""The simulated RPLIDAR A1M8's cost (issue 22): ms per scan, one ``mj_multiRay`` for all rays
against an ``mj_ray`` loop, over ray counts; what a scan and the Create 3's IR readings add to
one sim bridge step (the step without either, with the scan, with both; the scan's wire
validation and its share of an observation); and the collision monitor's check (on the scan,
and with the IR readings) and a LaserScan's and an IrIntensityVector's decoding, each on every
control tick.

    python benchmarks/lidar.py [--reps 200] [--variant main]

Prints one markdown table. Timings are medians over ``--reps`` poses drawn on the free floor.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from aifnav import protocol, ros_msgs  # noqa: E402
from aifnav.sim.ir import IrSensors  # noqa: E402
from aifnav.sim.lidar import Lidar  # noqa: E402
from aifnav.sim.room import Room  # noqa: E402
from services.robot_bridge.monitor import CollisionMonitor  # noqa: E402
from services.robot_bridge.sim import SimBackend  # noqa: E402


def _median_ms(fn, args_list) -> float:
    times = []
    for args in args_list:
        t = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _poses(room: Room, n: int, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    free = room.free_grid(0.1, 0.05)
    js, is_ = np.nonzero(free)
    k = rng.integers(len(js), size=n)
    return [((is_[i] + 0.5) * 0.1, (js[i] + 0.5) * 0.1, float(rng.uniform(-math.pi, math.pi)))
            for i in k]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--variant", default="main")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    room = Room(args.variant)
    poses = _poses(room, args.reps, rng)
    room.reset(poses[0])
    rows = []
    for n in (180, 360, 720, 1440):
        multi = Lidar(room.model, room.data, num_rays=n)
        loop = Lidar(room.model, room.data, num_rays=n, multi=False)
        rows.append((f"scan, {n} rays", _median_ms(multi.scan, [(p,) for p in poses]),
                     _median_ms(loop.scan, [(p,) for p in poses])))
    print("| what | mj_multiRay ms | mj_ray loop ms |\n|---|---|---|")
    for what, a, b in rows:
        print(f"| {what} | {a:.3f} | {b:.3f} |")

    s = room.scan()
    wire = dict(angle_min=s.angle_min, angle_increment=s.angle_increment, range_min=s.range_min,
                range_max=s.range_max, ranges=s.ranges, origin=s.origin)
    validate = _median_ms(lambda: protocol.Scan(**wire), [()] * args.reps)
    img = protocol.Image.from_array(np.zeros((240, 320, 3), np.uint8))
    obs = protocol.Observation(step=1, stamp=0.0, image=img, odom=protocol.Pose2D(x=0, y=0, yaw=0),
                               scan=protocol.Scan(**wire))
    plain = len(obs.model_copy(update={"scan": None}).encode())
    cdr = ros_msgs.encode_scan(s.ranges, s.angle_min, s.angle_increment)
    decode = _median_ms(ros_msgs.decode_scan, [(cdr,)] * args.reps)
    mon = CollisionMonitor()
    check = _median_ms(mon.check, [((0.3, 0.5), protocol.Scan(**wire), 0.0)] * args.reps)
    sensors = IrSensors(room.model, room.data)
    ir_read = _median_ms(sensors.read, [(p,) for p in poses])
    ir = protocol.Proximity(values=sensors.read(poses[0]))
    check_ir = _median_ms(mon.check, [((0.3, 0.5), protocol.Scan(**wire), 0.0, ir, 0.0)]
                          * args.reps)
    ir_cdr = ros_msgs.encode_ir(ir.values)
    ir_decode = _median_ms(ros_msgs.decode_ir, [(ir_cdr,)] * args.reps)
    room.close()

    print("\n| per step (360 rays) | ms |\n|---|---|")
    # the backends step in turn, so a busy machine slows them alike
    kinds = {"neither": (False, False), "lidar": (True, False), "lidar + IR": (True, True)}
    backends = {k: SimBackend(variant=args.variant, start=poses[0], lidar=lidar, ir=on_ir)
                for k, (lidar, on_ir) in kinds.items()}
    times: dict[str, list[float]] = {k: [] for k in kinds}
    for k in range(len(kinds) * (min(args.reps, 100) + 1)):
        kind = list(kinds)[k % len(kinds)]
        t = time.perf_counter()
        backends[kind].step(0.05, 0.3, 0.2)
        if k >= len(kinds):  # the first of each warms its renderer
            times[kind].append(time.perf_counter() - t)
    for kind, be in backends.items():
        be.close()
        ms = 1e3 * statistics.median(times[kind])
        print(f"| sim step + render + frame, {kind} | {ms:.3f} |")
    print(f"| IR readings, 7 sensors x 5 rays | {ir_read:.3f} |")
    print(f"| Scan validation (protocol.Scan) | {validate:.3f} |")
    print(f"| monitor check, one control tick | {check:.3f} |")
    print(f"| ... with the IR readings | {check_ir:.3f} |")
    print(f"| LaserScan CDR decode (rosbags) | {decode:.3f} |")
    print(f"| IrIntensityVector CDR decode (rosbags) | {ir_decode:.3f} |")
    print(f"| observation bytes | {plain} without, {len(obs.encode())} with the scan |")


if __name__ == "__main__":
    main()
