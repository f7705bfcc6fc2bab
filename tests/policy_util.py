"""Shared helpers of the policy tests: tiny datasets, free ports, two-peer zenoh sessions."""

from __future__ import annotations

import socket
import threading
import time
from contextlib import contextmanager

import numpy as np

from aifnav import protocol, transport


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_dataset(root, episodes: int = 2, steps: int = 200, seed: int = 0,
                 has_pose_gt: bool = True):
    """A small dataset whose images tell the action: brightness ~ v, a bar's position ~ w."""
    from aifnav.data.dataset import Dataset, DatasetWriter

    rng = np.random.default_rng(seed)
    with DatasetWriter(root, sizes=[(120, 160)], has_pose_gt=has_pose_gt) as w:
        for _ in range(episodes):
            w.begin_episode()
            pose = np.zeros(3)
            for t in range(steps):
                v = 0.05 + 0.2 * (0.5 + 0.5 * np.sin(t / 15))
                om = 0.8 * np.sin(t / 23 + 1)
                img = np.full((120, 160, 3), int(60 + 600 * v), np.uint8)
                col = int(80 + 60 * om)
                img[:, col - 5:col + 5] = (255, 0, 0)
                img = np.clip(img + rng.integers(0, 8, img.shape), 0, 255).astype(np.uint8)
                pose = pose + np.array([v * np.cos(pose[2]) * 0.2, v * np.sin(pose[2]) * 0.2,
                                        om * 0.2])
                w.add(img, (v, om), pose, collision=False, pose_gt=pose)
    return Dataset.open(root)


def images(seed: int = 0, hw=(120, 160)) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 255, (*hw, 3), dtype=np.uint8) for _ in range(2)]


def propose_request(num_candidates: int = 8, seed: int | None = 3, n: int = 0,
                    hw=(120, 160)) -> protocol.ProposeRequest:
    return protocol.ProposeRequest(
        images=[protocol.Image.from_array(im, "png") for im in images(1, hw)],
        past_actions=np.array([[0.1, 0.0], [0.12, 0.1]], np.float32), n=n,
        num_candidates=num_candidates, seed=seed)


@contextmanager
def two_peers():
    """(server session, client session) on 127.0.0.1, scouting off, unique port; closed after."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with transport.open_session(transport.local_config(listen=ep)) as a, \
            transport.open_session(transport.local_config(connect=ep)) as b:
        yield a, b


def wait_alive(session, key: str, timeout: float = 5.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if list(session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness token {key}")


@contextmanager
def serving(session, robot: str, policy):
    """services.policy.service.serve in a thread; stopped and joined after."""
    from services.policy.service import serve

    stop = transport.StopFlag()
    th = threading.Thread(target=serve, args=(session, robot, policy, stop), daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(5)
        assert not th.is_alive(), "serve() did not stop"
