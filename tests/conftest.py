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
