"""Shared fixtures: loopback Zenoh peers with scouting off, on ports no other test uses."""

from __future__ import annotations

import itertools
import os
import socket

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# One intra-op thread: tests run services in threads beside each other (and CI machines have two
# cores); an OpenMP team spinning at a barrier on an oversubscribed core turns each tiny op into a
# scheduler quantum (10 ms), which made a 0.3 s EFE call take 40 s.
os.environ.setdefault("OMP_NUM_THREADS", "1")

_ports = itertools.count(20000 + (os.getpid() % 500) * 40)


def free_port() -> int:
    for port in _ports:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def pytest_configure(config):
    import torch

    torch.set_num_threads(1)
    # Figures are written but never looked at here: skip the layout pass (0.3 s a figure, one
    # more full draw), which only moves the axes within the same canvas.
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    Figure.tight_layout = lambda self, *args, **kwargs: None


@pytest.fixture
def zenoh_pair():
    """Two zenoh peers on 127.0.0.1: (a, b, endpoint). a listens, b connects."""
    import zenoh

    from aifnav import transport

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(transport.local_config(listen=ep))
    b = zenoh.open(transport.local_config(connect=ep))
    yield a, b, ep
    b.close()
    a.close()


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


def wait_alive(session, key: str, timeout: float = 10.0) -> None:
    """Block until a liveliness token matching ``key`` is visible from ``session``: a service
    declares its token after its subscribers, so once it is seen they have propagated too."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness token {key}")


class Heartbeats:
    """Stands in for the selector's dead-man heartbeat (``selector/heartbeat``, every 0.1 s) in
    tests that publish plans themselves: without it the bridge stops a plan after its lease.

    As the selector's, it names a plan: ``plan_id`` (settable while it runs), or by default
    (None) the latest plan published on the robot's ``plan`` key, as the selector names the last
    plan it sent. The bridge drops a plan that a heartbeat stamped after it does not name, so
    plans must carry a ``stamp`` (``time.time()``, the heartbeat's clock). Following, it hears of
    a plan only after the plan was sent (the selector names its own at once), so it stamps its
    heartbeats ``FOLLOW_LAG_S`` early: a plan is then dropped only once unnamed for a lease."""

    FOLLOW_LAG_S = 1.0

    def __init__(self, session, episode: int = 0, robot: str = "tb4",
                 plan_id: str | None = None) -> None:
        import threading

        from aifnav import protocol

        self.session, self.episode, self.robot = session, episode, robot
        self.plan_id = plan_id or ""
        self._lag = self.FOLLOW_LAG_S if plan_id is None else 0.0
        self._stop = threading.Event()
        self._key = protocol.key_heartbeat(robot)
        self._follow = None
        if plan_id is None:
            def follow(sample) -> None:
                try:
                    self.plan_id = protocol.decode(protocol.Plan,
                                                   sample.payload.to_bytes()).plan_id
                except protocol.ProtocolError:
                    pass
            self._follow = session.declare_subscriber(protocol.key_plan(robot), follow)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import time

        from aifnav import protocol

        seq = 0
        while not self._stop.is_set():
            self.session.put(self._key, protocol.Heartbeat(
                episode=self.episode, seq=seq, plan_id=self.plan_id,
                stamp=time.time() - self._lag).encode())
            seq += 1
            self._stop.wait(0.1)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        if self._follow is not None:
            self._follow.undeclare()
            self._follow = None

    def __enter__(self) -> Heartbeats:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
