import argparse
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from aifnav import protocol, transport
from aifnav.stack import wait_listening


def _args(*argv):
    p = argparse.ArgumentParser()
    transport.add_zenoh_args(p)
    return p.parse_args(list(argv))


def test_flags_override_json5_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }')
    conf = transport.config_from_args(_args("--config", str(f), "--connect",
                                            "tcp/127.0.0.1:7999", "--no-multicast-scouting"))
    assert conf.get_json("mode") == '"client"'
    assert "127.0.0.1:7999" in conf.get_json("connect/endpoints")
    assert conf.get_json("scouting/multicast/enabled") == "false"
    conf = transport.config_from_args(_args("--mode", "peer", "--no-shm"))
    assert conf.get_json("mode") == '"peer"'
    assert conf.get_json("transport/shared_memory/enabled") == "false"


def test_request_reply_error_and_timeout(zenoh_pair):
    a, b, _ = zenoh_pair

    def handle(q):
        try:
            protocol.decode(protocol.Episode, transport.payload_bytes(q))
        except protocol.ProtocolError as exc:
            q.reply_err(str(exc).encode())
            return
        q.reply(q.key_expr, protocol.Episode(episode=9).encode())

    qbl = a.declare_queryable("aif/t/q", handle)
    time.sleep(0.3)
    assert transport.request(b, "aif/t/q", protocol.Episode(episode=1), protocol.Episode,
                             2.0).episode == 9
    bad = protocol.Plan(plan_id="x", actions=[[0, 0]])
    try:
        transport.request(b, "aif/t/q", bad, protocol.Episode, 2.0)
        raise AssertionError("expected RemoteError")
    except transport.RemoteError as exc:
        assert "Episode" in str(exc)
    qbl.undeclare()
    t0 = time.monotonic()
    try:
        transport.request(b, "aif/t/nobody", bad, protocol.Episode, 0.5)
        raise AssertionError("expected TimeoutError")
    except TimeoutError:
        assert time.monotonic() - t0 < 3.0


def test_a_query_dropped_unanswered_says_so_rather_than_a_timeout(zenoh_pair):
    """A query finalised with no reply (its answerer dropped it, went away, or a link lapsed)
    is not reported as the full timeout it never waited (issue 23, item 4)."""
    a, b, _ = zenoh_pair
    qbl = a.declare_queryable("aif/t/drop", lambda q: q.drop())
    time.sleep(0.3)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=r"ended after \d+\.\d s of its 30\.0 s"):
        transport.request(b, "aif/t/drop", protocol.Ask(), protocol.Episode, 30.0)
    assert time.monotonic() - t0 < 5.0
    qbl.undeclare()
    held = []  # a service that holds its query and never answers: the whole timeout passes
    slow = a.declare_queryable("aif/t/slow", held.append)
    time.sleep(0.3)
    with pytest.raises(TimeoutError, match=r"no reply within 0\.5 s"):
        transport.request(b, "aif/t/slow", protocol.Ask(), protocol.Episode, 0.5)
    slow.undeclare()
    held.clear()


def test_python_router_relays_between_clients(endpoint):
    """`aifnav router` in its own process joins two clients that know only the router."""
    proc = subprocess.Popen([sys.executable, "-m", "aifnav.cli", "router", "--listen", endpoint,
                             "--no-multicast-scouting"])
    try:
        # a loaded machine imports the router's zenoh slowly: wait for it, not a fixed time
        wait_listening(int(endpoint.rsplit(":", 1)[1]), 60.0,
                       lambda: proc.poll() is None or pytest.fail("router exited"))
        got = threading.Event()
        c1 = zenoh.open(transport.local_config(connect=endpoint, mode="client"))
        c2 = zenoh.open(transport.local_config(connect=endpoint, mode="client"))
        tok = transport.declare_alive(c1, "t", "svc", "k")
        seen = []
        c2.liveliness().declare_subscriber(protocol.key_alive_any("t"),
                                           lambda s: seen.append(str(s.key_expr)), history=True)
        sub = c2.declare_subscriber("aif/t/obs", lambda s: got.set())
        time.sleep(0.5)
        c1.put("aif/t/obs", b"x")
        assert got.wait(3.0)
        assert "aif/t/alive/svc/k" in seen
        tok.undeclare()
        sub.undeclare()
        c1.close()
        c2.close()
    finally:
        proc.terminate()
        assert proc.wait(5.0) == 0
