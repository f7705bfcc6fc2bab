"""Presence from the token stream, and its resync from a liveliness query (issue 23)."""

from __future__ import annotations

import time

from aifnav import protocol, transport


def test_a_stream_that_ends_wrong_is_put_right_by_a_query():
    p = protocol.Presence(("worldmodel", "policy"))
    key = protocol.key_alive("tb4", "worldmodel", "cpu")
    assert p.update(key, True) == ("worldmodel", False)
    # a lease flap: the new link's PUT delivered before the old link's DELETE
    assert p.update(key, True) == ("worldmodel", False)
    assert p.update(key, False) == ("worldmodel", True)
    assert p.missing() == ["worldmodel", "policy"]
    back = p.resync([key, protocol.key_alive("tb4", "selector", "main"), "aif/tb4/not/a/token"])
    assert back == ["worldmodel"]
    assert p.missing() == ["policy"] and p["worldmodel"] == {"cpu"}
    assert p.resync([]) == [] and p.missing() == ["worldmodel", "policy"]  # the query rules


def test_alive_now_finds_the_tokens_another_peer_holds(zenoh_pair):
    a, b, _ = zenoh_pair
    token = transport.declare_alive(a, "tb4", "worldmodel", "cpu")
    deadline = time.monotonic() + 5.0
    keys: list[str] = []
    while time.monotonic() < deadline and not keys:
        keys = transport.alive_now(b, protocol.key_alive_any("tb4"))
    assert keys == [protocol.key_alive("tb4", "worldmodel", "cpu")]
    token.undeclare()
    while time.monotonic() < deadline and keys:
        keys = transport.alive_now(b, protocol.key_alive_any("tb4"))
    assert keys == []
