"""Start a whole aifnav stack as separate processes on 127.0.0.1 (the demo, ``eval nav --launch``).

Every service is its own process, connected through a Python zenoh router, exactly as a user
would start them on separate hosts; only the endpoints differ.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from aifnav.method import MethodConfig, resolve
from aifnav.paths import MODELS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StackSpec:
    """What to run: a resolved method (``aifnav/method.py``) and where: the robot id, the clock,
    the checkpoints folder, the selector's seed, the link lease every session advertises (None:
    the preset's). A method whose world_model names a bound starts ``serve bound`` in the world
    model's place (sim only)."""

    method: MethodConfig = field(default_factory=resolve)
    robot: str = "tb4"
    lockstep: bool = True
    models: Path = MODELS
    seed: int = 0
    lease_ms: int | None = None
    contact: str = "reflex"  # the sim's contact model (aifnav.sim.room.CONTACT_MODELS)
    monitor: bool | None = None  # the bridge's collision monitor (None: the bridge's default)
    ir: bool = True  # the sim's IR obstacle readings (the bridge's --ir)

    def with_(self, models: str | Path | None = None, **changes) -> StackSpec:
        """A copy with ``changes`` (``models`` None: keep this one's)."""
        if models is not None:
            changes["models"] = Path(models)
        return replace(self, **changes)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_listening(port: int, timeout: float = 60.0, check=lambda: None) -> None:
    """Block until something accepts TCP connections on 127.0.0.1:``port`` (``check`` raises if
    what should listen has died); TimeoutError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        check()
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listening on 127.0.0.1:{port} after {timeout:.0f} s")


class Stack:
    """Router + bridge + policy + world model + selector, each a child process."""

    def __init__(self, spec: StackSpec, log_dir: str | Path, port: int | None = None) -> None:
        self.spec = spec
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def _zenoh(self, listen: bool = False) -> list[str]:
        flag = "--listen" if listen else "--connect"
        return [flag, self.endpoint, "--no-multicast-scouting"]

    def method_file(self) -> Path:
        """The resolved method, written once beside the logs: every service reads this file."""
        return self.spec.method.write(self.log_dir / "method.json")

    def commands(self) -> dict[str, list[str]]:
        """Every service's command line: the method (one file) and where, nothing else."""
        s = self.spec
        the_method = ["--method", str(self.method_file()), "--models", str(s.models)]
        worldmodel = ["serve", "worldmodel"]
        if s.method.world_model.bound is not None:
            worldmodel = ["serve", "bound", "--seed", str(s.seed), "--contact", s.contact]
        monitor = [] if s.monitor is None else ["--monitor" if s.monitor else "--no-monitor"]
        cmds = {
            "router": ["router", *self._zenoh(listen=True)],
            "bridge": ["serve", "bridge", "--backend", "sim", "--robot", s.robot,
                       "--lockstep" if s.lockstep else "--realtime", "--contact", s.contact,
                       *monitor, *([] if s.ir else ["--no-ir"]), *self._zenoh()],
            "worldmodel": [*worldmodel, *the_method, "--robot", s.robot, *self._zenoh()],
            "policy": ["serve", "policy", *the_method, "--robot", s.robot, *self._zenoh()],
            "selector": ["serve", "selector", *the_method, "--robot", s.robot,
                         "--seed", str(s.seed), *self._zenoh()],
        }
        if s.lease_ms is not None:
            cmds = {name: [*cmd, "--lease-ms", str(s.lease_ms)] for name, cmd in cmds.items()}
        return cmds

    def start_one(self, name: str) -> subprocess.Popen:
        argv = [sys.executable, "-m", "aifnav.cli", *self.commands()[name]]
        out = open(self.log_dir / f"{name}.log", "ab")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
               "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env)
        self.procs[name] = proc
        log.info("started %s (pid %d): %s", name, proc.pid, " ".join(argv[3:]))
        return proc

    def wait_router(self, timeout: float = 60.0) -> None:
        """Block until the router accepts TCP connections (its process imports zenoh first)."""
        wait_listening(self.port, timeout, self.check)

    def start(self) -> Stack:
        self.start_one("router")
        self.wait_router()
        for name in ("bridge", "worldmodel", "policy", "selector"):
            self.start_one(name)
        return self

    def stop_one(self, name: str, timeout: float = 5.0) -> None:
        proc = self.procs.pop(name, None)
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def kill_one(self, name: str) -> None:
        """SIGKILL: the service dies without undeclaring anything (a crash)."""
        proc = self.procs.pop(name)
        proc.kill()
        proc.wait()

    def check(self) -> None:
        """Raise if a service process has exited, naming it and the end of its log."""
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                tail = (self.log_dir / f"{name}.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"{name} exited with {proc.returncode}:\n{tail}")

    def close(self, timeout: float = 5.0) -> None:
        """Stop every service at once, then the router (their goodbyes still go through it):
        a stack closes in the time of its slowest service, not the sum of all."""
        procs = [self.procs.pop(n) for n in ("selector", "policy", "worldmodel", "bridge")
                 if n in self.procs]
        procs = [p for p in procs if p.poll() is None]
        for proc in procs:
            proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in procs:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.stop_one("router", timeout)

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
