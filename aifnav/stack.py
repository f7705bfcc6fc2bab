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

log = logging.getLogger(__name__)

MODELS = Path(__file__).resolve().parent.parent / "models"


@dataclass
class StackSpec:
    """What to run: which world model, policy and selector mode, with which checkpoints.

    ``bound`` (random | oracle | render): a bound of ``aifnav.eval.bounds`` answers the world
    model's EFE queries instead (``serve bound``; render filters with ``world_model``)."""

    world_model: str = "mtrssm"
    policy: str = "diffusion"
    mode: str = "full"
    robot: str = "tb4"
    M: int | None = None
    N: int | None = None
    lockstep: bool = True
    models: Path = MODELS
    seed: int = 0
    bound: str | None = None
    # the world model reads the extrinsic and bump terms from ``models/outcome``
    # (``models/worldmodel/outcome.py``, an option beyond the paper)
    outcome: bool = False
    lease_ms: int | None = None  # the link lease every session advertises (None: the preset's)
    extra: dict[str, list[str]] = field(default_factory=dict)  # service → extra flags

    def with_(self, models: str | Path | None = None, **changes) -> StackSpec:
        """A copy with ``changes`` (``models`` None: keep this one's): METHODS stays untouched."""
        if models is not None:
            changes["models"] = Path(models)
        return replace(self, **changes)


STRICT = ["--bump-preference", "1e-4"]
# CEM scores hundreds of sequences a proposal: the selector waits that long for it
CEM_SELECTOR = {"selector": ["--propose-timeout", "900"]}

# the methods of the paper's tables, in the order tables list them; read-only: take a changed
# copy with ``StackSpec.with_``
METHODS: dict[str, StackSpec] = {
    "ours": StackSpec(),
    "only-extrinsic": StackSpec(mode="only-extrinsic"),
    "only-epistemic": StackSpec(mode="only-epistemic"),
    "rssm": StackSpec(world_model="rssm"),
    "gsp": StackSpec(policy="gsp"),
    "cem": StackSpec(policy="cem", extra=CEM_SELECTOR),
    "outcome": StackSpec(outcome=True),
    "outcome-extrinsic": StackSpec(outcome=True, mode="only-extrinsic"),
    # a stricter preference for not bumping, p(bump | C) = 1e-4 in place of 1e-2 (bump.py)
    "outcome-strict": StackSpec(outcome=True, extra={"worldmodel": STRICT}),
    "outcome-extrinsic-strict": StackSpec(outcome=True, mode="only-extrinsic",
                                          extra={"worldmodel": STRICT}),
    # the paper's two-term EFE on the outcome model's f: the bump term left out of G
    "outcome-nobump": StackSpec(outcome=True, extra={"selector": ["--no-bump-term"]}),
    "outcome-extrinsic-nobump": StackSpec(outcome=True, mode="only-extrinsic",
                                          extra={"selector": ["--no-bump-term"]}),
    # replanning every 16 steps in place of the paper's T_a = 32
    "outcome-replan16": StackSpec(outcome=True, extra={"selector": ["--execute", "16"]}),
    # the paper's ablations (Table III) of the stack with the outcome model
    "outcome-rssm": StackSpec(world_model="rssm", outcome=True),
    "outcome-gsp": StackSpec(policy="gsp", outcome=True),
    "outcome-cem": StackSpec(policy="cem", outcome=True, extra=CEM_SELECTOR),
    # the bounds (sim only): the same candidates and selector, scored by the sim's truth
    "random": StackSpec(bound="random"),
    "oracle": StackSpec(bound="oracle"),
    "render": StackSpec(bound="render"),
    "render-extrinsic": StackSpec(bound="render", mode="only-extrinsic"),
    "render-bump": StackSpec(bound="render", extra={"worldmodel": ["--bump"]}),
    "render-extrinsic-bump": StackSpec(bound="render", mode="only-extrinsic",
                                       extra={"worldmodel": ["--bump"]}),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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

    def commands(self) -> dict[str, list[str]]:
        s = self.spec
        ck = s.models
        sampling = []
        if s.M is not None:
            sampling += ["--M", str(s.M)]
        if s.N is not None:
            sampling += ["--N", str(s.N)]
        policy_ckpt = [] if s.policy == "cem" else ["--checkpoint", str(ck / s.policy)]
        worldmodel = ["serve", "worldmodel", "--model", s.world_model]
        if s.bound is not None:
            worldmodel = ["serve", "bound", "--kind", s.bound, "--seed", str(s.seed)]
        if s.bound in (None, "render"):
            worldmodel += ["--checkpoint", str(ck / s.world_model), "--feature",
                           str(ck / "feature")]
        if s.outcome:
            worldmodel += ["--outcome", str(ck / "outcome")]
        cmds = {
            "router": ["router", *self._zenoh(listen=True)],
            "bridge": ["serve", "bridge", "--backend", "sim", "--robot", s.robot,
                       "--lockstep" if s.lockstep else "--realtime", *self._zenoh()],
            "worldmodel": [*worldmodel, "--robot", s.robot, *self._zenoh()],
            "policy": ["serve", "policy", "--kind", s.policy, *policy_ckpt, "--robot", s.robot,
                       *self._zenoh()],
            "selector": ["serve", "selector", "--mode", s.mode, "--robot", s.robot,
                         "--seed", str(s.seed), *sampling, *self._zenoh()],
        }
        if s.lease_ms is not None:
            cmds = {name: [*cmd, "--lease-ms", str(s.lease_ms)] for name, cmd in cmds.items()}
        for name, flags in s.extra.items():
            cmds[name] = cmds[name] + list(flags)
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
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.check()
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.1)
        raise TimeoutError(f"router on {self.endpoint} not listening after {timeout:.0f} s")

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

    def close(self) -> None:
        for name in ("selector", "policy", "worldmodel", "bridge", "router"):
            self.stop_one(name)

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
