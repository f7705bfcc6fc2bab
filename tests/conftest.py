"""Shared fixtures: loopback Zenoh peers with scouting off, on ports no other test uses."""

from __future__ import annotations

import itertools
import os
import socket

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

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
