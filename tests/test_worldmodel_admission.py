"""Admission by cost and bounded queues of the world model (issue 23), over real Zenoh with the
tiny untrained MTRSSM: an over-budget request is refused at once, a burst of valid ones is served
within 2× a decision or refused, and floods of every key keep the process's memory bounded while
a valid EFE is still answered."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import free_port, wait_alive
from worldmodel_util import tiny_engine

from aifnav import method, protocol, transport
from services.worldmodel.admission import Budget, budget_of, cost
from services.worldmodel.inbox import Cap, Inbox
from services.worldmodel.service import MAX_PENDING, WorldModelService
from services.worldmodel.worker import INBOX_CAPS

BLOCK = zenoh.CongestionControl.BLOCK
# a decision of 4 candidates × 8 steps × 1×1 samples on a model that takes 20 ms an imagined step
# (a sleep on top of the tiny model's own compute): 0.64 s and more, most of it immune to load
DECISION = Budget(decision=4 * 8, width=4, label="4 candidates × 8 steps × 1×1 samples")
S_PER_STEP = 20e-3
# measured times on this loaded 2-core machine vary by half between passes: a bound of 2
# decisions is checked as 2 × 1.5 of the slowest single one (with the count cap alone, the last
# of a burst of 12 came after 8 passes, 5.0 × the slowest single one)
SLACK = 1.5


@pytest.fixture
def peers():
    """Two peers on 127.0.0.1 (as ``zenoh_pair``) with zenoh's 10 s link lease: the 300 ms one
    lapses under this machine's load (issue 23, item 4), cancelling queries mid-test, which is not
    what these tests measure."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    confs = [transport.local_config(listen=ep), transport.local_config(connect=ep)]
    for conf in confs:
        conf.insert_json5("transport/link/tx/lease", "10000")
    a, b = (zenoh.open(c) for c in confs)
    yield a, b
    b.close()
    a.close()


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        return next(int(ln.split()[1]) for ln in fh if ln.startswith("VmRSS")) / 1024


def _request(n=4, t_f=8, m=1, seed=0, **kw) -> protocol.EfeRequest:
    return protocol.EfeRequest(candidates=np.full((n, t_f, 2), 0.1, np.float32), M=m, N=m,
                               seed=seed, **kw)


def _ask(b, req, out: list, timeout=20.0) -> threading.Thread:
    """Send ``req`` now; append (seconds to the answer, EfeReply or error text) to ``out``."""
    t0 = time.monotonic()
    handle = b.get(protocol.key_efe(), payload=req.encode(), timeout=timeout)

    def collect():
        for reply in handle:
            got = (protocol.decode(protocol.EfeReply, reply.ok.payload.to_bytes())
                   if reply.ok is not None else reply.err.payload.to_bytes().decode())
            out.append((time.monotonic() - t0, got))
    t = threading.Thread(target=collect)
    t.start()
    return t


def _max_image() -> protocol.Image:
    """The largest image the caps let through: 1920×1080 of noise, ~2.4 MB of JPEG."""
    rgb = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), np.uint8)
    img = protocol.Image.from_array(rgb, "jpeg", 95)
    assert 2 << 20 < len(img.data) <= protocol.MAX_IMAGE_BYTES
    return img


def _serve(a, b, budget=None, slow=False):
    engine = tiny_engine()
    if slow:  # each pass takes S_PER_STEP an imagined step more than the tiny model's own
        real = engine.efe_many

        def efe_many(calls, with_bump=False):
            time.sleep(S_PER_STEP * sum(len(c.candidates) * c.candidates.shape[1] * c.M * c.N
                                        for c in calls))
            return real(calls, with_bump=with_bump)
        engine.efe_many = efe_many
    svc = WorldModelService(a, engine, ["tb4"], engine.kind, budget=budget).start()
    wait_alive(b, protocol.key_alive("tb4", "worldmodel", "*"))
    b.put(protocol.key_goal(), protocol.Goal(image=protocol.Image.from_array(
        np.zeros((60, 80, 3), np.uint8), "png")).encode(), congestion_control=BLOCK)
    deadline = time.monotonic() + 10.0
    while svc.robots["tb4"].goal_feature is None:
        assert time.monotonic() < deadline, "the goal never arrived"
        time.sleep(0.02)
    return svc


def _decision_s(b) -> float:
    """One decision's time, as a caller sees it (the slowest of three, after a warm-up)."""
    transport.request(b, protocol.key_efe(), _request(seed=99), protocol.EfeReply, 20.0)
    times = []
    for seed in range(3):
        t0 = time.monotonic()
        transport.request(b, protocol.key_efe(), _request(seed=seed), protocol.EfeReply, 20.0)
        times.append(time.monotonic() - t0)
    return max(times)


# ------------------------------------------------------------------ the budget, pure


def test_the_budget_is_the_methods_decision():
    cpu = budget_of(method.resolve("outcome", "cpu"))
    assert (cpu.decision, cpu.request, cpu.queue, cpu.width) == (2048, 4096, 4096, 32)
    assert cpu.label == "8 candidates × 64 steps × 2×2 samples"
    # CEM asks for its 50 samples at once (10 times a decision): its requests are the budget
    cem = budget_of(method.resolve("cem", "cpu"))
    assert (cem.decision, cem.width) == (50 * 64 * 4, 200) and "CEM's 50 samples" in cem.label
    # the selector's largest request, a whole plan's rest as prefix, is within it; CEM's too
    biggest = _request(8, 64, 2, prefix=np.zeros((32, 2), np.float32), min_belief_step=0)
    assert cost(biggest) == 3072 and cpu.refusal(biggest) is None
    assert cem.refusal(_request(50, 64, 2)) is None
    assert cpu.refusal(_request(50, 64, 2)) is not None
    # the selector's turn-then-drive escapes are scored beside the proposals: within the budget
    turns = budget_of(method.resolve("outcome-range-turns", "cpu"))
    assert turns.width == 13 * 4 and turns.label.startswith("8 candidates + 5 turns")
    assert turns.refusal(_request(13, 64, 2, prefix=np.zeros((32, 2), np.float32),
                                  min_belief_step=0)) is None


def test_the_inbox_keeps_the_newest_of_each_kind_and_robot_within_its_cap():
    box = Inbox({"obs": Cap(3, 100)})
    for k in range(5):
        box.put("obs", "a", k, 10)
    box.put("efe", "a", "q")  # uncapped kinds are never dropped
    box.put("obs", "b", "b0", 10)
    box.put("obs", "a", "big", 95)  # over the bytes: evicts until it fits, keeps the newest
    got = [box.get() for _ in range(len(box))]
    assert got == [("efe", "a", "q"), ("obs", "b", "b0"), ("obs", "a", "big")], got
    assert box.dropped[("obs", "a")] == 5 and not box.dropped[("obs", "b")]
    box.close()
    assert box.get(1.0) is None


# ------------------------------------------------------------------ over real Zenoh


def test_an_over_budget_request_is_refused_at_once_and_a_valid_one_is_then_served(peers):
    a, b = peers
    svc = _serve(a, b, DECISION, slow=True)
    try:
        t_d = _decision_s(b)
        busy, over, wide, valid = [], [], [], []
        threads = [_ask(b, _request(), busy)]  # the worker is computing this one
        time.sleep(0.05)
        threads += [_ask(b, _request(8, 32), over), _ask(b, _request(8, 2), wide)]
        for t in threads[1:]:
            t.join(10)
        threads.append(_ask(b, _request(seed=9), valid))
        for t in threads:
            t.join(20)
        (took, why), = over
        assert why == ("EfeRequest: cost 256 imagined steps (8 candidates × (0 + 32) steps × "
                       "1×1 samples) exceeds the admission budget 64 (2 × the method's "
                       "decision: 4 candidates × 8 steps × 1×1 samples)")
        assert took < 0.5 * t_d, (took, t_d)  # while the worker was busy
        (took_wide, why), = wide
        assert "8 rollouts side by side" in why and "budget 4" in why and took_wide < 0.5 * t_d
        (took, reply), = valid
        assert isinstance(reply, protocol.EfeReply) and reply.epistemic.shape == (4, 8)
        assert took < SLACK * 2 * t_d, (took, t_d)  # behind the busy one: 2 decisions
        print(f"decision {t_d:.2f} s; over-budget refused in {over[0][0] * 1e3:.0f} ms, too wide "
              f"in {took_wide * 1e3:.0f} ms; the valid one answered in {took:.2f} s")
    finally:
        svc.close()


def test_a_burst_of_requests_is_served_within_2_decisions_or_refused_at_once(peers):
    a, b = peers
    svc = _serve(a, b, DECISION, slow=True)
    try:
        t_d = _decision_s(b)
        out: list = []
        threads = [_ask(b, _request(seed=k), out) for k in range(12)]
        for t in threads:
            t.join(30)
        assert len(out) == 12  # every one answered, none left to time out
        served = [s for s, got in out if isinstance(got, protocol.EfeReply)]
        refused = [(s, got) for s, got in out if isinstance(got, str)]
        # the queue holds 2 decisions' worth (they came within ms): the rest are refused at once
        assert len(served) == 2 and len(refused) == 10, out
        assert max(served) < SLACK * 2 * t_d, (served, t_d)
        assert all("queue's budget 64" in why for _, why in refused), refused[:2]
        assert max(s for s, _ in refused) < 0.5 * t_d, (refused, t_d)
        print(f"decision {t_d:.2f} s: {len(served)} served (last {max(served):.2f} s = "
              f"{max(served) / t_d:.1f} decisions), "
              f"{len(refused)} refused within {max(s for s, _ in refused) * 1e3:.0f} ms")
        deadline = time.monotonic() + 5.0  # the count drops just after the reply has gone
        while svc._load["tb4"] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert svc._load["tb4"] == svc._queued["tb4"] == 0
    finally:
        svc.close()


def test_a_request_past_its_deadline_is_answered_not_computed(peers, monkeypatch):
    from services.worldmodel import worker

    a, b = peers
    svc = _serve(a, b, DECISION, slow=True)
    try:
        real, passes = svc.engine.efe_many, []

        def counting(calls, with_bump=False):
            passes.append(len(calls))
            return real(calls, with_bump=with_bump)
        svc.engine.efe_many = counting
        monkeypatch.setattr(worker, "WAIT_S", 0.3)  # shorter than the pass it waits behind
        first, late = [], []
        threads = [_ask(b, _request(), first)]
        time.sleep(0.05)
        threads.append(_ask(b, _request(seed=1), late))
        for t in threads:
            t.join(20)
        assert isinstance(first[0][1], protocol.EfeReply) and passes == [1], (first, passes)
        assert "past its deadline (0.3 s); not computed" in late[0][1], late
    finally:
        svc.close()


def _flood_rss(b, send, svc) -> tuple[float, float]:
    """(RSS growth at its peak in MB while ``send()`` floods and a valid EFE is then answered,
    seconds that EFE took)."""
    before, peak, stop = _rss_mb(), [0.0], threading.Event()

    def sample():
        while not stop.is_set():
            peak[0] = max(peak[0], _rss_mb())
            time.sleep(0.01)
    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        send()
        t0 = time.monotonic()
        reply = transport.request(b, protocol.key_efe(), _request(2, 8), protocol.EfeReply, 30.0)
        took = time.monotonic() - t0
    finally:
        stop.set()
        sampler.join()
    assert reply.epistemic.shape == (2, 8) and svc.thread.is_alive()
    return peak[0] - before, took


def test_a_flood_of_big_observations_keeps_memory_bounded(peers):
    a, b = peers
    n = 300
    svc = _serve(a, b)
    try:
        img = _max_image()
        b.put(protocol.key_episode(), protocol.Episode(episode=1).encode())

        def send():
            for step in range(n):
                b.put(protocol.key_obs(), protocol.Observation(
                    robot="tb4", episode=1, step=step, stamp=0.0, image=img,
                    odom=protocol.Pose2D(x=0, y=0, yaw=0), action=(0.1, 0.0)).encode(),
                    congestion_control=BLOCK)
        grew, took = _flood_rss(b, send, svc)
        # unbounded, the inbox held them all: ~700 MB for 300 × 2.4 MB
        assert grew < 250, grew
        assert svc.inbox.dropped[("obs", "tb4")] > 0
        cap = INBOX_CAPS["obs"].nbytes >> 20
        print(f"{n} observations of {len(img.data) / 1e6:.1f} MB: RSS +{grew:.0f} MB (inbox cap "
              f"{cap} MiB), {svc.inbox.dropped[('obs', 'tb4')]} dropped; EFE then in {took:.2f} s")
    finally:
        svc.close()


def test_floods_of_goals_episodes_and_efe_queries_keep_memory_bounded(peers):
    a, b = peers
    svc = _serve(a, b)
    try:
        img = _max_image()
        goal = protocol.Goal(image=img).encode()
        junk = b"\x81" + bytes(len(img.data))  # a max-size payload that decodes to nothing
        efe = _request(2, 8, goal=img).encode()  # each brings its own max-size goal
        handles, replies = [], []

        def send():
            for _ in range(100):
                b.put(protocol.key_goal(), goal, congestion_control=BLOCK)
                b.put(protocol.key_episode(), junk, congestion_control=BLOCK)
                handles.append(b.get(protocol.key_efe(), payload=efe, timeout=30.0))
            replies.extend(r for h in handles for r in h)  # the admitted ones are served
        grew, took = _flood_rss(b, send, svc)
        refused = sum(1 for r in replies if r.err is not None
                      and f"cap {MAX_PENDING}".encode() in r.err.payload.to_bytes())
        assert len(replies) == 100 and refused > 0 and grew < 250, (len(replies), refused, grew)
        print(f"100 goals, 100 junk episodes, 100 EFE queries of {len(img.data) / 1e6:.1f} MB: "
              f"RSS +{grew:.0f} MB, {refused} queries refused; EFE then in {took:.2f} s")
    finally:
        svc.close()
