"""The fault suite (issue 10): how fast the robot is at zero, and plans come again, per fault.

    sudo python benchmarks/faults.py [--trials 3] [--faults selector:kill,link ...] [--out DIR]
                                     [--busy 10] [--method NAME] [--M 1 --N 1]

Every service runs the default method (``aifnav.method.DEFAULT_METHOD``, its sampling) unless
``--method`` / ``--M`` / ``--N`` say otherwise, planning 8 steps ahead.

Two network namespaces joined by a veth pair stand for the two hosts: the robot host (router,
bridge with the ros2 backend, and a stand-in TurtleBot 4: the MuJoCo room driven by the cmd_vel
it receives, publishing camera, odometry and the LiDAR scan as CDR, stopping by itself when
cmd_vel falls silent for ``BASE_TIMEOUT_S`` like a Create 3 base) and the GPU host (world model,
policy, selector).
Everything runs over mTLS through the router with the shipped default-deny ACL
(``deploy/tls-*.json5``, certificates from ``aifnav certs``).

Faults: SIGKILL (then restarted at once, as systemd's Restart=always would) and SIGSTOP (then
SIGCONT after ``--hold`` s) of every service and of the router, and the link cut (veth down for
``--hold`` s). Measured at the robot, from its own log of every cmd_vel it received:

- robot at zero: fault → first zero cmd_vel (for the bridge itself, which is what stops: fault →
  the robot's base timeout, ``BASE_TIMEOUT_S`` after the last command);
- plans again: the service back (its "up" log line after a restart, SIGCONT, link up) → first
  non-zero cmd_vel of a new plan (not counting the service's own start-up).

``--busy K`` runs K busy processes (``while True: pass``) beside everything, for the same
measures on a loaded machine (issue 23: load ≥ 10); each trial records the load average.

``python benchmarks/faults.py robot ...`` is the stand-in robot (started by the suite).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from idle import busy_loop

from aifnav.method import DEFAULT_METHOD, resolve

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
NS = {"robot": "aif-robot", "gpu": "aif-gpu"}
IP = {"robot": "10.77.0.1", "gpu": "10.77.0.2"}
VETH = {"robot": "aifv-r", "gpu": "aifv-g"}
PORT = 7448
ROBOT_PORT = 7447  # the robot's own router (zenoh-bridge-ros2dds)
# the stand-in base stops when cmd_vel is silent this long: the Create 3's own timeout,
# /motion_control's wheels_stop_threshold_sec, 0.5 s by default (iRobot Create 3 docs, release
# H.2.5: https://iroboteducation.github.io/create3_docs/releases/h_2_5/)
BASE_TIMEOUT_S = 0.5
HOST = {"router": "robot", "bridge": "robot", "robot": "robot",
        "worldmodel": "gpu", "policy": "gpu", "selector": "gpu", "operator": "gpu"}
SERVICES = ("router", "bridge", "worldmodel", "policy", "selector")
UP_LINE = {"router": "zenoh router", "bridge": "bridge up", "worldmodel": "world model",
           "policy": "serving", "selector": "selector up", "robot": "stand-in robot up"}


def sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, check=check, capture_output=True, text=True)


def in_ns(host: str, *cmd: str) -> list[str]:
    return ["ip", "netns", "exec", NS[host], *cmd] if NS.get(host) else list(cmd)


# ------------------------------------------------------------------ network namespaces


def netns_up() -> None:
    netns_down()
    for host in ("robot", "gpu"):
        sh("ip", "netns", "add", NS[host])
        sh("ip", "netns", "exec", NS[host], "ip", "link", "set", "lo", "up")
    sh("ip", "link", "add", VETH["robot"], "type", "veth", "peer", "name", VETH["gpu"])
    for host in ("robot", "gpu"):
        sh("ip", "link", "set", VETH[host], "netns", NS[host])
        sh(*in_ns(host, "ip", "addr", "add", f"{IP[host]}/24", "dev", VETH[host]))
        sh(*in_ns(host, "ip", "link", "set", VETH[host], "up"))
    probe = (f"import socket; s = socket.socket(); s.settimeout(2); "
             f"assert s.connect_ex(('{IP['robot']}', 9)) == 111")  # refused = reachable
    sh(*in_ns("gpu", sys.executable, "-c", probe))


def netns_down() -> None:
    for host in ("robot", "gpu"):
        sh("ip", "netns", "del", NS[host], check=False)


def link(up: bool) -> None:
    sh(*in_ns("gpu", "ip", "link", "set", VETH["gpu"], "up" if up else "down"))


# ------------------------------------------------------------------ configs and processes


def _read(path: Path) -> dict:
    return json.loads("\n".join(ln for ln in path.read_text().splitlines()
                                if not ln.startswith("//")))


def write_configs(run: Path, tls: Path, router_ip: str) -> dict[str, Path]:
    """Each host's shipped TLS config with this run's certificates and the router's address."""
    out = {}
    names = {"router": "router", "bridge": "bridge", "worldmodel": "worldmodel",
             "policy": "policy", "selector": "selector", "operator": "operator",
             "robot": "turtlebot4", "robot-link": "bridge-robot"}
    for role, name in names.items():
        conf = _read(DEPLOY / f"tls-{name}.json5")
        t = conf["transport"]["link"]["tls"]
        for k, v in list(t.items()):
            if isinstance(v, str):
                t[k] = v.replace("/etc/aifnav/tls", str(tls))
        if role == "robot-link":  # the bridge and the robot share the robot host here
            conf["connect"]["endpoints"] = [f"tls/{ROBOT_LINK_IP}:{ROBOT_PORT}"]
        elif role == "robot":
            conf["listen"]["endpoints"] = [f"tls/0.0.0.0:{ROBOT_PORT}"]
        elif role != "router":
            conf["connect"]["endpoints"] = [f"tls/{router_ip}:{PORT}"]
        path = run / f"{role}.json5"
        path.write_text(json.dumps(conf, indent=1))
        out[role] = path
    return out


ROBOT_LINK_IP = "127.0.0.2"  # the robot's own address on lo; the router keeps 127.0.0.1


class Suite:
    def __init__(self, run: Path, args) -> None:
        self.run, self.args = run, args
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.robot_log = run / "cmd_vel.log"
        tls = run / "tls"
        from aifnav import certs

        # the robot's certificate may not share a name with the router's (aifnav certs)
        certs.make_all(tls, router_hosts=(IP["robot"],), robot_hosts=(ROBOT_LINK_IP,))
        self.confs = write_configs(run, tls, IP["robot"] if args.netns else "127.0.0.1")

    def argv(self, name: str) -> list[str]:
        py = [sys.executable, "-m", "aifnav.cli"]
        a = self.args
        # the default method (or --method), planning 8 steps ahead as on a real robot
        sampling = {k: v for k, v in (("M", a.M), ("N", a.N), ("candidates", a.candidates))
                    if v is not None}
        the_method = ["--method", str(resolve(a.method, overrides={
            "sampling": sampling, "planning": {"overlap": 8}}).write(self.run / "method.json")),
            "--models", str(ROOT / "models")]
        c = ["--config", str(self.confs[name])]
        return {
            "router": [*py, "router", *c],
            "bridge": [*py, "serve", "bridge", "--backend", "ros2", *c, "--robot-config",
                       str(self.confs["robot-link"])],
            "worldmodel": [*py, "serve", "worldmodel", *the_method, "--device", "cpu", *c],
            "policy": [*py, "serve", "policy", *the_method, *c],
            "selector": [*py, "serve", "selector", *the_method, "--seed", "0", *c],
            "robot": [sys.executable, str(Path(__file__).resolve()), "robot", *c, "--log",
                      str(self.robot_log)],
        }[name]

    def start(self, name: str) -> float:
        """Start ``name``; → when it said it is up (its log line), wall seconds."""
        log = self.run / f"{name}.log"
        self.logs[name] = log
        seen = log.read_text(errors="replace").count(UP_LINE.get(name, "\0")) if log.exists() else 0
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl",
               "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        host = HOST[name] if self.args.netns else ""
        with open(log, "ab") as f:
            self.procs[name] = subprocess.Popen(in_ns(host, *self.argv(name)), stdout=f,
                                                stderr=subprocess.STDOUT, env=env)
        if name not in UP_LINE:
            return time.time()
        deadline = time.time() + 120
        while time.time() < deadline:
            if log.read_text(errors="replace").count(UP_LINE[name]) > seen:
                return time.time()
            if self.procs[name].poll() is not None:
                raise RuntimeError(f"{name} exited: {log.read_text()[-2000:]}")
            time.sleep(0.02)
        raise TimeoutError(f"{name} not up after 120 s")

    def signal(self, name: str, sig: int) -> None:
        self.procs[name].send_signal(sig)

    def kill(self, name: str) -> None:
        p = self.procs.pop(name)
        p.kill()
        p.wait()

    def close(self) -> None:
        for name in ("selector", "policy", "worldmodel", "bridge", "robot", "router"):
            p = self.procs.pop(name, None)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()

    def set_goal(self, pattern: int) -> None:
        host = HOST["operator"] if self.args.netns else ""
        env = {**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"}
        res = subprocess.run(in_ns(host, sys.executable, "-m", "aifnav.cli", "goal", "set",
                                   "--pattern", str(pattern), "--config",
                                   str(self.confs["operator"])),
                             capture_output=True, text=True, env=env, timeout=120)
        if res.returncode:
            raise RuntimeError(f"goal set failed: {res.stdout}{res.stderr}")

    # ---- the robot's log: "wall_time v w" per cmd_vel received

    def cmds(self, since: float) -> list[tuple[float, float, float]]:
        rows = []
        if self.robot_log.exists():
            for line in self.robot_log.read_text().splitlines():
                t, v, w = map(float, line.split())
                if t >= since:
                    rows.append((t, v, w))
        return rows

    def wait_moving(self, timeout: float = 90.0) -> float:
        deadline = time.time() + timeout
        while time.time() < deadline:
            moving = [c for c in self.cmds(time.time() - 0.3) if c[1] or c[2]]
            if moving:
                return moving[-1][0]
            time.sleep(0.05)
        raise TimeoutError("the robot does not move under plans")


def stopped_after(rows, t0: float) -> float | None:
    """When the robot is at zero after ``t0``: a zero command, or a silence of the base timeout
    after the last command it got (nothing but the base can stop it when the bridge is dead)."""
    last = max([t for t, _, _ in rows if t <= t0] or [t0])
    for t, v, w in rows:
        if t <= t0:
            continue
        if t - last > BASE_TIMEOUT_S:
            return last + BASE_TIMEOUT_S - t0
        if v == 0.0 and w == 0.0:
            return t - t0
        last = t
    return None


def first(rows, pred, after: float) -> float | None:
    for t, v, w in rows:
        if t >= after and pred(v, w):
            return t - after
    return None


def trial(suite: Suite, fault: str, hold: float) -> dict:
    service, how = (fault.split(":") + [""])[:2]
    suite.wait_moving()
    time.sleep(random.uniform(0.2, 1.0))
    t0 = time.time()
    if service == "link":
        link(False)
        time.sleep(hold)
        link(True)
        back = time.time()
    elif how == "kill":
        suite.kill(service)
        back = suite.start(service)  # restarted at once; back = up again
    else:
        suite.signal(service, signal.SIGSTOP)
        time.sleep(hold)
        suite.signal(service, signal.SIGCONT)
        back = time.time()
    deadline = time.time() + 30
    while time.time() < deadline and first(suite.cmds(back), lambda v, w: v or w, back) is None:
        time.sleep(0.05)
    rows = suite.cmds(t0 - 1)
    zero = stopped_after(rows, t0)
    again = first(rows, lambda v, w: bool(v or w), back)
    return {"fault": fault, "zero_s": zero, "again_s": again, "load": os.getloadavg()[0]}


def table(results: list[dict]) -> str:
    def mmm(xs):
        xs = [x for x in xs if x is not None]
        if not xs:
            return "never"
        return f"{min(xs):.2f} / {statistics.median(xs):.2f} / {max(xs):.2f}"

    lines = ["| fault | robot at zero after (min / median / max s) | plans again after | "
             "load average (1 min) |", "|---|---|---|---|"]
    for fault in dict.fromkeys(r["fault"] for r in results):
        rs = [r for r in results if r["fault"] == fault]
        missing = sum(r["again_s"] is None for r in rs)
        lines.append(f"| {fault} | {mmm([r['zero_s'] for r in rs])} | "
                     f"{mmm([r['again_s'] for r in rs])}"
                     f"{f' ({missing} of {len(rs)} never)' if missing else ''} | "
                     f"{mmm([r.get('load') for r in rs])} |")
    return "\n".join(lines)


ALL_FAULTS = [f"{s}:{how}" for s in SERVICES for how in ("kill", "stop")] + ["link"]


def main_suite(args) -> int:
    run = Path(args.out or tempfile.mkdtemp(prefix="aifnav-faults-"))
    run.mkdir(parents=True, exist_ok=True)
    if args.netns:
        try:
            netns_up()
        except (subprocess.CalledProcessError, FileNotFoundError) as exc:
            print(f"network namespaces unavailable ({exc}); rerun with --loopback")
            return 2
    faults = args.faults or ALL_FAULTS
    if not args.netns:
        faults = [f for f in faults if f != "link"]
    suite = Suite(run, args)
    results = []
    busy = [busy_loop() for _ in range(args.busy)]
    try:
        suite.start("router")
        suite.start("robot")
        for name in ("bridge", "worldmodel", "policy", "selector"):
            suite.start(name)
        suite.set_goal(args.goal)
        suite.wait_moving(180)
        for fault in faults:
            for k in range(args.trials):
                r = trial(suite, fault, args.hold)
                results.append(r)
                print(f"{fault:18s} trial {k + 1}: zero {r['zero_s']}, again {r['again_s']}",
                      flush=True)
    finally:
        for b in busy:
            b.terminate()
        suite.close()
        if args.netns:
            netns_down()
    print(table(results))
    (run / "results.json").write_text(json.dumps(results, indent=1))
    print(f"logs in {run}")
    return 0


# ------------------------------------------------------------------ the stand-in robot


def main_robot(args) -> int:
    import numpy as np  # noqa: F401 - the room needs it loaded

    from aifnav import protocol, ros_msgs, transport
    from aifnav.sim.lidar import MOUNT_YAW
    from aifnav.sim.room import Room

    room = Room(seed=0)
    room.reset((2.8, 1.2, 0.0))
    lock = threading.Lock()
    last = {"t": 0.0, "cmd": (0.0, 0.0)}
    out = open(args.log, "a", buffering=1)

    def on_cmd(sample) -> None:
        try:
            v, w = ros_msgs.decode_twist(transport.payload_bytes(sample))
        except protocol.ProtocolError:
            return
        now = time.time()
        with lock:
            last["t"], last["cmd"] = now, (v, w)
        out.write(f"{now:.4f} {v:.5f} {w:.5f}\n")

    stop = transport.StopFlag().install()
    with transport.open_session(transport.make_config(config_file=args.config)) as s:
        sub = s.declare_subscriber(protocol.ROS_CMD_VEL, on_cmd)
        print("stand-in robot up", flush=True)
        dt, k = 1 / 15, 0
        while not stop.wait(dt):
            with lock:
                v, w = last["cmd"] if time.time() - last["t"] < BASE_TIMEOUT_S else (0.0, 0.0)
            room.step(v, w, dt)
            s.put(protocol.ROS_IMAGE, ros_msgs.encode_image(room.render(), stamp=time.time()))
            k += 1
            if k % 3 == 0:  # the A1M8's ~5 Hz, in rplidar_link's frame as a TurtleBot 4 sends
                # it: without a scan the bridge's collision monitor stops every plan
                sc = room.scan()
                s.put(protocol.ROS_SCAN, ros_msgs.encode_scan(
                    sc.ranges, sc.angle_min - MOUNT_YAW, sc.angle_increment, sc.range_min,
                    sc.range_max, stamp=time.time()))
            x, y, yaw = room.odom
            s.put(protocol.ROS_ODOM, ros_msgs.encode_odometry(x, y, yaw, stamp=time.time()))
        sub.undeclare()
    room.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["robot"]:
        p = argparse.ArgumentParser(prog="faults.py robot")
        p.add_argument("--config", required=True)
        p.add_argument("--log", required=True)
        return main_robot(p.parse_args(argv[1:]))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--faults", type=lambda s: s.split(","), default=None,
                   help=f"comma-separated, from {','.join(ALL_FAULTS)}")
    p.add_argument("--hold", type=float, default=1.5, help="s a service stays frozen / cut")
    p.add_argument("--loopback", dest="netns", action="store_false",
                   help="no namespaces: everything on 127.0.0.1 (no link cut)")
    p.add_argument("--method", default=DEFAULT_METHOD,
                   help="the method every service runs (default: the default method)")
    p.add_argument("--M", type=int, default=None, help="default: the method's")
    p.add_argument("--N", type=int, default=None, help="default: the method's")
    p.add_argument("--candidates", type=int, default=None, help="default: the method's")
    p.add_argument("--goal", type=int, default=5, help="goal pattern")
    p.add_argument("--out", default=None)
    p.add_argument("--busy", type=int, default=0, help="busy processes beside the suite (load)")
    args = p.parse_args(argv)
    if args.netns and os.geteuid() != 0:
        print("network namespaces need root; use --loopback")
        return 2
    return main_suite(args)


if __name__ == "__main__":
    _ = shutil
    raise SystemExit(main())
