"""Caps and validation on every message (issue 10): each failure found by the bad-input run is
refused with a ProtocolError (or ``reply_err``) naming the field and the value, fast, and the
services keep serving."""

from __future__ import annotations

import struct
import threading
import time
import zlib

import cv2
import numpy as np
import pytest
from conftest import wait_alive
from worldmodel_util import tiny_engine

from aifnav import protocol, transport
from aifnav.models.policy.config import model_config
from aifnav.models.policy.registry import POLICIES
from services.policy.service import MAX_QUEUED
from services.worldmodel.service import MAX_PENDING, WorldModelService
from tests.policy_util import propose_request, serving


def _png_header_only(h: int, w: int) -> bytes:
    """A PNG whose header says h x w (what a decompression bomb looks like to the decoder)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk
            + struct.pack(">I", zlib.crc32(chunk)) + b"\x00" * 64)


def _err(fn) -> str:
    with pytest.raises(protocol.ProtocolError) as info:
        fn()
    return str(info.value)


def _decode(cls, **fields):
    return protocol.decode(cls, protocol.msgpack.packb(fields, use_bin_type=True))


def _nd(arr):
    return protocol._array_out(np.asarray(arr))


# ------------------------------------------------------------------ images


def test_empty_image_bytes_are_a_protocol_error_naming_the_field():
    img = protocol.Image(encoding="png", shape=(240, 320, 3), data=b"")
    assert "goal.image.data" in _err(lambda: img.to_array("goal.image"))


def test_corrupt_jpeg_that_makes_cv2_raise_is_a_protocol_error():
    good = protocol.Image.from_array(np.zeros((24, 32, 3), np.uint8), "jpeg")
    img = protocol.Image(encoding="jpeg", shape=(24, 32, 3), data=good.data[:40])
    assert "obs.image" in _err(lambda: img.to_array("obs.image"))


def test_a_huge_png_is_refused_from_its_header_before_decoding():
    bomb = _png_header_only(12000, 12000)
    t0 = time.perf_counter()
    text = _err(lambda: protocol.Image(encoding="png", shape=(240, 320, 3),
                                       data=bomb).to_array("goal.image"))
    assert "12000x12000" in text and time.perf_counter() - t0 < 0.05
    # declaring the real size is refused by the caps, before any byte is read
    text = _err(lambda: _decode(protocol.Goal, image={"encoding": "png",
                                                       "shape": [12000, 12000, 3], "data": bomb}))
    assert "Goal.image.shape" in text and "12000" in text
    text = _err(lambda: _decode(protocol.Goal, image={"encoding": "png",
                                                       "shape": [4000, 4000, 3], "data": bomb}))
    assert "Goal.image.shape" in text and "pixel count 16000000 exceeds" in text


def test_image_header_size_reads_png_and_jpeg():
    rgb = np.zeros((37, 53, 3), np.uint8)
    for enc in ("png", "jpeg"):
        img = protocol.Image.from_array(rgb, enc)
        assert protocol.image_header_size(img.data, enc) == (37, 53)
        assert img.to_array().shape == (37, 53, 3)
    ok, buf = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert protocol.image_header_size(buf.tobytes(), "jpeg") == (37, 53)
    assert protocol.image_header_size(b"\xff\xd8\xff", "jpeg") is None


def test_image_bytes_over_the_cap_are_refused():
    text = _err(lambda: _decode(protocol.Goal, image={
        "encoding": "png", "shape": [24, 32, 3], "data": b"\x00" * (protocol.MAX_IMAGE_BYTES + 1)}))
    assert "Goal.image.data" in text


# ------------------------------------------------------------------ numbers, plans, requests


def test_float64_that_overflows_float32_is_refused_naming_the_field():
    cand = np.full((2, 8, 2), 1e300, np.float64)
    text = _err(lambda: _decode(protocol.EfeRequest, candidates=_nd(cand)))
    assert "candidates must be finite as float32" in text and "1e+300" in text


def test_nan_and_inf_scalars_are_refused():
    img = {"encoding": "png", "shape": [24, 32, 3], "data": b"x"}
    text = _err(lambda: _decode(protocol.Observation, step=0, stamp=float("nan"), image=img,
                                odom={"x": 0, "y": 0, "yaw": 0}))
    assert "Observation.stamp" in text
    text = _err(lambda: _decode(protocol.Observation, step=0, stamp=0.0, image=img,
                                odom={"x": float("inf"), "y": 0, "yaw": 0}))
    assert "Observation.odom.x" in text


@pytest.mark.parametrize("steps, dt, what", [(1000, 0.2, "steps 1000 exceeds the cap 256"),
                                             (200, 5.0, "exceeds the cap 12.8 s"),
                                             (65, 0.2, "= 13.0 s exceeds the cap 12.8 s")])
def test_plan_length_and_duration_are_capped(steps, dt, what):
    text = _err(lambda: _decode(protocol.Plan, plan_id="p", dt=dt,
                                actions=_nd(np.zeros((steps, 2), np.float32))))
    assert "Plan" in text and what in text


def test_efe_request_caps_T_F_M_N_and_the_rollout_budget():
    assert "T_F" in _err(lambda: _decode(protocol.EfeRequest,
                                         candidates=_nd(np.zeros((2, 1000, 2), np.float32))))
    assert "EfeRequest.M" in _err(lambda: _decode(protocol.EfeRequest, M=64,
                                                  candidates=_nd(np.zeros((2, 8, 2)))))
    text = _err(lambda: _decode(protocol.EfeRequest, M=16, N=16,
                                candidates=_nd(np.zeros((64, 64, 2), np.float32))))
    assert "rollout steps" in text and "exceeds the cap" in text
    assert "candidate count" in _err(lambda: _decode(
        protocol.EfeRequest, M=1, N=1, candidates=_nd(np.zeros((1000, 4, 2), np.float32))))
    # the paper's request is well inside
    _decode(protocol.EfeRequest, M=5, N=5, candidates=_nd(np.zeros((8, 64, 2), np.float32)))


def test_a_list_of_maps_where_an_array_belongs_is_a_protocol_error():
    """Found by the long fuzz run: it raised TypeError, which no service caught."""
    text = _err(lambda: _decode(protocol.EfeRequest, candidates=[{"a": 1}, {"b": 2}]))
    assert "EfeRequest.candidates" in text and "numeric array" in text


def test_payload_over_the_cap_is_refused_before_unpacking():
    assert "exceeds the cap" in _err(lambda: protocol.decode(
        protocol.Plan, b"\x00" * (protocol.MAX_PAYLOAD_BYTES + 1)))


# ------------------------------------------------------------------ services keep serving


def _engine():
    return tiny_engine()


def _efe(b, seed=1, timeout=20.0):
    req = protocol.EfeRequest(candidates=np.full((2, 8, 2), 0.1, np.float32), M=1, N=1, seed=seed,
                              goal=protocol.Image.from_array(np.zeros((60, 80, 3), np.uint8)))
    return transport.request(b, protocol.key_efe(), req, protocol.EfeReply, timeout)


def test_world_model_worker_survives_a_reply_it_cannot_build(zenoh_pair):
    """An EFE whose terms overflow (inf) made building the reply raise outside any try: the
    worker died and every later EFE timed out. Now it answers reply_err and keeps serving."""
    a, b, _ = zenoh_pair
    engine = _engine()
    real = engine.efe_many

    def overflowing(calls, with_bump=False):
        out = real(calls, with_bump=True)
        return [(epi * np.inf, ext, bump) if call.seed == 666 else (epi, ext, bump)
                for call, (epi, ext, bump) in zip(calls, out, strict=True)]

    engine.efe_many = overflowing
    svc = WorldModelService(a, engine, ["tb4"], engine.kind).start()
    try:
        wait_alive(b, protocol.key_alive("tb4", "worldmodel", "*"))
        with pytest.raises(transport.RemoteError, match="epistemic must be finite"):
            _efe(b, seed=666)
        # an empty goal image: a reply_err naming the field, not a crash and a timeout
        bad = protocol.EfeRequest(candidates=np.zeros((1, 4, 2), np.float32), M=1, N=1,
                                  goal=protocol.Image(encoding="png", shape=(60, 80, 3), data=b""))
        with pytest.raises(transport.RemoteError, match="goal.image.data is empty"):
            transport.request(b, protocol.key_efe(), bad, protocol.EfeReply, 10.0)
        assert _efe(b, seed=1).epistemic.shape == (2, 8)
        assert svc.thread.is_alive()
    finally:
        svc.close()


def test_world_model_pending_list_is_bounded_with_a_clear_refusal(zenoh_pair):
    a, b, _ = zenoh_pair
    engine = _engine()
    svc = WorldModelService(a, engine, ["tb4"], engine.kind).start()
    try:
        wait_alive(b, protocol.key_alive("tb4", "worldmodel", "*"))
        # observations of episode 1 at step 0: requests for step 1000 wait (up to 30 s)
        b.put(protocol.key_episode(), protocol.Episode(episode=1).encode())
        waiting = protocol.EfeRequest(candidates=np.zeros((1, 4, 2), np.float32), M=1, N=1,
                                      min_belief_step=1000, episode=1,
                                      goal=protocol.Image.from_array(np.zeros((60, 80, 3),
                                                                              np.uint8)))
        time.sleep(0.3)
        handles = [b.get(protocol.key_efe(), payload=waiting.encode(), timeout=5.0)
                   for _ in range(MAX_PENDING + 5)]
        errors = []
        for h in handles[MAX_PENDING:]:
            for reply in h:
                if reply.err is not None:
                    errors.append(reply.err.payload.to_bytes().decode())
        assert len(errors) == 5 and all(f"cap {MAX_PENDING}" in e for e in errors), errors
    finally:
        svc.close()


def test_policy_queue_is_bounded_and_the_next_request_is_served_promptly(zenoh_pair):
    a, b, _ = zenoh_pair
    policy = POLICIES["gsp"](model_config("gsp", "tiny"))
    slow = threading.Event()
    real = policy.propose_batch

    def propose_batch(calls):
        slow.wait(0.05)  # a model that takes a while per pass
        return real(calls)

    policy.propose_batch = propose_batch
    with serving(a, "tb4", policy):
        wait_alive(b, protocol.key_alive("tb4", "policy", "*"))
        req = propose_request(num_candidates=2).encode()
        t0 = time.monotonic()
        handles = [b.get(protocol.key_propose(), payload=req, timeout=20.0) for _ in range(300)]
        refused = served = 0
        for h in handles:
            for reply in h:
                if reply.err is not None:
                    assert f"cap {MAX_QUEUED}" in reply.err.payload.to_bytes().decode()
                    refused += 1
                else:
                    served += 1
        assert served >= MAX_QUEUED and refused >= 300 - 3 * MAX_QUEUED
        assert time.monotonic() - t0 < 10.0  # 300 requests did not queue up for minutes
        t1 = time.monotonic()
        reply = transport.request(b, protocol.key_propose(), propose_request(2),
                                  protocol.ProposeReply, 5.0)
        assert reply.candidates.shape[0] == 2 and time.monotonic() - t1 < 2.0
