"""mTLS and the default-deny ACL by certificate CN (deploy/tls-router.json5), with real sessions.

The router runs the shipped config (only the certificate paths and the port replaced). Refused:
no certificate, a certificate of another CA, a CN the ACL does not name, a listed CN writing
a key it may not write (the viewer: any key), and a certificate without the server usage, or
without the router's names, in the router's place; the intended hosts all work.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from aifnav import certs, protocol, transport
from aifnav.stack import wait_listening

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
ROBOT_IP = "127.0.0.2"  # the robot's own address (--robot-host): the router keeps 127.0.0.1


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    root = tmp_path_factory.mktemp("tls")
    certs.make_all(root / "ours", names=("intruder",), robot_hosts=(ROBOT_IP,))
    certs.make_all(root / "other")  # the same CNs from another CA
    return root


def _conf(path: Path, tls_dir: Path, cn: str | None, endpoint: str, router: bool = False):
    conf = zenoh.Config.from_file(str(path))
    side = "listen" if router else "connect"
    conf.insert_json5(f"{side}/endpoints", json.dumps([endpoint]))
    tls = {"root_ca_certificate": str(tls_dir / "ca.pem"), "enable_mtls": True}
    if cn is not None:
        tls |= {f"{side}_certificate": str(tls_dir / cn / "cert.pem"),
                f"{side}_private_key": str(tls_dir / cn / "key.pem")}
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


@pytest.fixture(scope="module")
def tls_net(pki):
    port = free_port()
    conf = _conf(DEPLOY / "tls-router.json5", pki / "ours", certs.ROUTER,
                 f"tls/127.0.0.1:{port}", router=True)
    conf.insert_json5("scouting/delay", "0")  # no 500 ms wait for scouting, which is off
    router = zenoh.open(conf)
    opened: dict[tuple[str, str], zenoh.Session] = {}

    def client(cn: str | None, ca: str = "ours"):
        """A session as ``cn`` (certificate of CA ``ca``); one per CN and CA, shared by the
        tests of this module (each declares and undeclares its own subscribers)."""
        if cn is None or (cn, ca) not in opened:
            conf = _conf(DEPLOY / "tls-operator.json5", pki / ca, cn, f"tls/localhost:{port}")
            opened[cn, ca] = zenoh.open(conf)  # a refused connection raises here
        return opened[cn, ca]

    yield client, port, pki
    for s in opened.values():
        s.close()
    router.close()


def _delivered(writer, reader, key: str, payload: bytes = b"x", wait: float = 3.0) -> bool:
    """Whether ``writer``'s puts on ``key`` reach ``reader`` within ``wait`` s: put again every
    20 ms until one does (the subscriber takes a moment to reach the router)."""
    got = threading.Event()
    sub = reader.declare_subscriber(key, lambda s: got.set())
    deadline = time.monotonic() + wait
    try:
        while time.monotonic() < deadline:
            writer.put(key, payload)
            if got.wait(0.02):
                return True
        return False
    finally:
        sub.undeclare()


def _refused(writer, rightful, reader, key: str) -> bool:
    """Whether ``writer``'s put on ``key`` is kept from ``reader`` while ``rightful``'s reaches
    it. Once a put of ``rightful`` made it through (the router knows the subscriber), ``writer``
    puts, then ``rightful`` once more (a control); when the control has arrived, a put the router
    let through before it would have arrived too."""
    got: list[bytes] = []
    sub = reader.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    try:
        deadline = time.monotonic() + 3.0
        while b"probe" not in got:
            assert time.monotonic() < deadline, f"the rightful writer's {key} never arrived"
            rightful.put(key, b"probe")
            time.sleep(0.02)
        writer.put(key, b"forbidden")
        rightful.put(key, b"control")
        deadline = time.monotonic() + 3.0
        while b"control" not in got:
            assert time.monotonic() < deadline, f"the control {key} never arrived"
            time.sleep(0.005)
        time.sleep(0.1)  # and a margin
        return b"forbidden" not in got
    finally:
        sub.undeclare()


def _read(path: Path) -> dict:
    """The deploy configs are JSON under // comment lines (valid json5)."""
    return json.loads("\n".join(line for line in path.read_text().splitlines()
                                if not line.startswith("//")))


def test_the_shipped_acl_is_the_generated_one_and_default_deny():
    conf = zenoh.Config.from_file(str(DEPLOY / "tls-router.json5"))  # zenoh takes it
    acl = json.loads(conf.get_json("access_control"))
    assert acl["default_permission"] == "deny" and acl["enabled"]
    assert _read(DEPLOY / "tls-router.json5")["access_control"] == certs.acl_config()
    for name, cn in [(r, c) for r, c in certs.ROLE_CN.items() if r != "robot"] + [
            ("bridge-robot", "aifnav-bridge")]:  # every client connects as a CN the ACL names
        c = zenoh.Config.from_file(str(DEPLOY / f"tls-{name}.json5"))
        assert json.loads(c.get_json("mode")) == "client"
        assert f"/{cn}/" in json.loads(c.get_json("transport/link/tls"))["connect_certificate"]
    robot = _read(DEPLOY / "tls-turtlebot4.json5")  # the robot's own router: the bridge only
    assert robot["mode"] == "router" and robot["access_control"] == certs.robot_acl_config()
    assert robot["access_control"]["subjects"] == [{"id": "bridge",
                                                    "cert_common_names": ["aifnav-bridge"]}]


def test_intended_hosts_work(tls_net):
    client, _, _ = tls_net
    bridge, selector = client("aifnav-bridge"), client("aifnav-selector")
    wm, operator = client("aifnav-worldmodel"), client("aifnav-operator")
    robot = client("turtlebot4")
    assert _delivered(bridge, selector, protocol.key_obs())
    assert _delivered(bridge, wm, protocol.key_obs())
    assert _delivered(selector, bridge, protocol.key_plan())
    assert _delivered(selector, bridge, protocol.key_heartbeat())
    assert _delivered(operator, selector, protocol.key_goal())
    assert _delivered(operator, bridge, protocol.key_episode())
    assert _delivered(bridge, robot, protocol.ROS_CMD_VEL)
    assert _delivered(robot, bridge, protocol.ROS_ODOM)
    # queries: operator → bridge state, selector → world model EFE
    q = bridge.declare_queryable(protocol.key_bridge_state(),
                                 lambda q: q.reply(q.key_expr, b"state"))
    e = wm.declare_queryable(protocol.key_efe(), lambda q: q.reply(q.key_expr, b"efe"))
    time.sleep(0.4)
    assert [r.ok.payload.to_bytes() for r in operator.get(protocol.key_bridge_state(),
                                                          timeout=2.0) if r.ok] == [b"state"]
    assert [r.ok.payload.to_bytes() for r in selector.get(protocol.key_efe(), timeout=2.0)
            if r.ok] == [b"efe"]
    # an operator may not ask the world model directly, nor may the bridge ask for a proposal
    assert not [r for r in operator.get(protocol.key_efe(), timeout=1.0) if r.ok]
    q.undeclare()
    e.undeclare()
    # presence: the selector sees the bridge's token
    tok = transport.declare_alive(bridge, "tb4", "bridge", "sim")
    time.sleep(0.4)
    seen = [str(r.ok.key_expr) for r in selector.liveliness().get(protocol.key_alive_any(),
                                                                  timeout=2.0) if r.ok]
    assert "aif/tb4/alive/bridge/sim" in seen
    tok.undeclare()


@pytest.mark.parametrize("writer, key", [
    ("aifnav-policy", protocol.key_plan()),  # only the selector drives
    ("aifnav-viewer", protocol.key_plan()),  # the viewer writes nothing
    ("aifnav-viewer", protocol.key_goal()),
    ("aifnav-viewer", protocol.key_episode()),
    ("aifnav-viewer", protocol.ROS_CMD_VEL),
    ("aifnav-operator", protocol.ROS_CMD_VEL),  # only the bridge commands the robot
    ("aifnav-selector", protocol.ROS_CMD_VEL),
    ("aifnav-worldmodel", protocol.key_obs()),  # only the bridge observes
    ("aifnav-bridge", protocol.key_goal()),
    ("turtlebot4", protocol.key_plan()),
    ("intruder", protocol.key_plan()),  # a CN of our CA that the ACL does not name
    ("intruder", protocol.ROS_CMD_VEL),
])
def test_a_cn_writing_a_key_it_may_not_is_refused(tls_net, writer, key):
    client, _, _ = tls_net
    reader = client({protocol.key_plan(): "aifnav-bridge", protocol.ROS_CMD_VEL: "turtlebot4",
                     protocol.key_obs(): "aifnav-selector", protocol.key_goal(): "aifnav-selector",
                     protocol.key_episode(): "aifnav-bridge"}[key])
    # the same reader does get the key from its rightful writer (checked inside _refused)
    rightful = {protocol.key_plan(): "aifnav-selector", protocol.ROS_CMD_VEL: "aifnav-bridge",
                protocol.key_obs(): "aifnav-bridge", protocol.key_goal(): "aifnav-operator",
                protocol.key_episode(): "aifnav-operator"}[key]
    assert _refused(client(writer), client(rightful), reader, key)


def test_an_unlisted_cn_cannot_fake_presence_or_query(tls_net):
    client, _, _ = tls_net
    intruder, selector = client("intruder"), client("aifnav-selector")
    tok = transport.declare_alive(intruder, "tb4", "bridge", "fake")
    time.sleep(0.4)
    seen = [str(r.ok.key_expr) for r in selector.liveliness().get(protocol.key_alive_any(),
                                                                  timeout=1.0) if r.ok]
    assert "aif/tb4/alive/bridge/fake" not in seen
    tok.undeclare()
    bridge = client("aifnav-bridge")
    q = bridge.declare_queryable(protocol.key_bridge_reset(), lambda q: q.reply(q.key_expr, b"r"))
    time.sleep(0.4)
    assert not [r for r in intruder.get(protocol.key_bridge_reset(), timeout=1.0) if r.ok]
    q.undeclare()


def _answers(session, key: str, timeout: float = 1.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout) if r.ok]


def test_the_viewer_reads_what_the_view_draws_and_asks_nothing_that_acts(tls_net):
    """What services/view asks for reaches the viewer; the queries that act (reset, which
    teleports in sim) or compute for it (EFE, propose) do not, while the operator's or the
    selector's same query, asked right after, is answered (so the refusal is no timing)."""
    client, _, _ = tls_net
    viewer, bridge, selector = (client("aifnav-viewer"), client("aifnav-bridge"),
                                client("aifnav-selector"))
    wm, policy, operator = (client("aifnav-worldmodel"), client("aifnav-policy"),
                            client("aifnav-operator"))
    assert _delivered(bridge, viewer, protocol.key_obs())
    assert _delivered(selector, viewer, protocol.key_plan())
    assert _delivered(operator, viewer, protocol.key_goal())
    report = protocol.PlanReport(status="ok", n=3)
    decls = [
        selector.declare_queryable(protocol.key_selector_plan(),
                                   lambda q: q.reply(q.key_expr, report.encode())),
        bridge.declare_queryable(protocol.key_bridge_reset(), lambda q: q.reply(q.key_expr, b"r")),
        bridge.declare_queryable(protocol.key_bridge_state(), lambda q: q.reply(q.key_expr, b"s")),
        wm.declare_queryable(protocol.key_efe(), lambda q: q.reply(q.key_expr, b"efe")),
        policy.declare_queryable(protocol.key_propose(), lambda q: q.reply(q.key_expr, b"p")),
        transport.declare_alive(bridge, "tb4", "bridge", "sim"),
    ]
    try:
        time.sleep(0.4)
        got = transport.request(viewer, protocol.key_selector_plan(), protocol.Ask(),
                                protocol.PlanReport, 2.0)
        assert (got.status, got.n) == ("ok", 3)
        for key, control in [(protocol.key_bridge_reset(), operator),
                             (protocol.key_bridge_state(), operator),
                             (protocol.key_efe(), selector), (protocol.key_propose(), selector)]:
            assert _answers(viewer, key) == [], key
            assert _answers(control, key, 2.0), key
        seen = [str(r.ok.key_expr) for r in viewer.liveliness().get(protocol.key_alive_any(),
                                                                    timeout=2.0) if r.ok]
        assert "aif/tb4/alive/bridge/sim" in seen
    finally:
        for d in reversed(decls):
            d.undeclare()


def _ca(tls_dir: Path):
    return (x509.load_pem_x509_certificate((tls_dir / "ca.pem").read_bytes()),
            serialization.load_pem_private_key((tls_dir / "ca.key").read_bytes(), None))


def _handshake(router_conf: zenoh.Config, client_conf: zenoh.Config) -> bool:
    """Whether a client session opens against a router of ``router_conf``."""
    router_conf.insert_json5("scouting/delay", "0")
    with zenoh.open(router_conf):
        try:
            zenoh.open(client_conf).close()
            return True
        except zenoh.ZError:
            return False


@pytest.mark.parametrize("usage", ["client only", "server"])
def test_a_service_certificate_cannot_serve_as_the_router(tmp_path, pki, usage):
    """The selector's key, even in a certificate naming the router's localhost, is refused by a
    client's handshake in the router's place: it lacks the server usage (the control, the same
    certificate with it, connects)."""
    ca_cert, ca_key = _ca(pki / "ours")
    usages = {"client only": certs.usages_of("aifnav-selector"),
              "server": (certs.SERVER_AUTH,)}[usage]
    certs.make_cert(tmp_path, ca_cert, ca_key, "aifnav-selector", hosts=("localhost",),
                    usages=usages)
    port = free_port()
    rogue = _conf(DEPLOY / "tls-router.json5", tmp_path, "aifnav-selector",
                  f"tls/127.0.0.1:{port}", router=True)
    rogue.insert_json5("transport/link/tls/root_ca_certificate",
                       json.dumps(str(pki / "ours" / "ca.pem")))
    bridge = _conf(DEPLOY / "tls-bridge.json5", pki / "ours", "aifnav-bridge",
                   f"tls/localhost:{port}")
    assert _handshake(rogue, bridge) is (usage == "server")


@pytest.mark.skipif(sys.platform != "linux", reason="127.0.0.2 is a loopback address on Linux")
def test_the_robot_certificate_is_valid_for_the_robot_not_for_the_router(pki):
    """The robot's own router (tls-turtlebot4.json5) reached at its own address works for the
    bridge (tls-bridge-robot.json5); put where the router is (127.0.0.1), a service connecting
    to the router's name is refused: the robot cannot pose as the router."""
    def robot(ip: str, port: int) -> zenoh.Config:
        return _conf(DEPLOY / "tls-turtlebot4.json5", pki / "ours", certs.ROBOT,
                     f"tls/{ip}:{port}", router=True)

    port = free_port()
    assert _handshake(robot(ROBOT_IP, port),
                      _conf(DEPLOY / "tls-bridge-robot.json5", pki / "ours", "aifnav-bridge",
                            f"tls/{ROBOT_IP}:{port}"))
    for name in ("localhost", "127.0.0.1"):
        port = free_port()
        assert not _handshake(robot("127.0.0.1", port),
                              _conf(DEPLOY / "tls-selector.json5", pki / "ours",
                                    "aifnav-selector", f"tls/{name}:{port}")), name


@pytest.mark.parametrize("case", ["no certificate", "wrong CA"])
def test_clients_without_a_certificate_of_our_ca_cannot_connect(tls_net, case):
    client, port, pki = tls_net
    with pytest.raises(zenoh.ZError):
        if case == "no certificate":
            client(None)
        else:
            client("aifnav-selector", ca="other")


def test_a_clear_message_names_endpoint_certificate_and_what_to_check(tls_net):
    _, port, pki = tls_net
    conf = _conf(DEPLOY / "tls-selector.json5", pki / "other", "aifnav-selector",
                 f"tls/localhost:{port}")
    with pytest.raises(transport.ConnectError) as info:
        transport.open_checked(conf)
    text = str(info.value)
    assert f"localhost:{port}" in text and "CN=aifnav-selector" in text
    assert "same CA" in text and "ACL" in text
    # a certificate of another CA than the one configured: refused before connecting
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(pki / "ours"
                                                                               / "ca.pem")))
    with pytest.raises(transport.ConnectError, match="not signed by the CA"):
        transport.open_checked(conf)


def test_router_cli_honours_its_config_and_refuses_missing_certificates(tmp_path, pki):
    port = free_port()
    conf = _read(DEPLOY / "tls-router.json5")
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    conf["transport"]["link"]["tls"] |= {
        "root_ca_certificate": str(pki / "ours" / "ca.pem"),
        "listen_certificate": str(pki / "ours" / certs.ROUTER / "cert.pem"),
        "listen_private_key": str(pki / "ours" / certs.ROUTER / "key.pem")}
    good = tmp_path / "router.json5"
    good.write_text(json.dumps(conf))
    proc = subprocess.Popen([sys.executable, "-m", "aifnav.cli", "router", "--config", str(good)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        wait_listening(port, 60.0, lambda: proc.poll() is None or pytest.fail("router exited"))
        sel = zenoh.open(_conf(DEPLOY / "tls-selector.json5", pki / "ours", "aifnav-selector",
                               f"tls/localhost:{port}"))
        sel.close()
        out = proc.stdout.read1().decode() if proc.stdout else ""
        assert f"tls/127.0.0.1:{port}" in out and "access control" in out
        assert "7447" not in out  # not the plain-TCP default it used to put in its place
    finally:
        proc.terminate()
        try:
            # a graceful exit is not what this test checks: a loaded machine took 20 s to
            # close the TLS listener once, the whole suite's biggest wait
            proc.wait(3)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    conf["transport"]["link"]["tls"]["listen_certificate"] = str(tmp_path / "absent.pem")
    bad = tmp_path / "bad.json5"
    bad.write_text(json.dumps(conf))
    res = subprocess.run([sys.executable, "-m", "aifnav.cli", "router", "--config", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "absent.pem does not exist" in res.stderr


def test_certs_cli_makes_a_ca_and_every_cn_the_acl_names(tmp_path):
    from aifnav import cli

    assert cli.main(["certs", "--out", str(tmp_path / "t")]) == 0
    for cn in certs.CERTS:
        info = certs.check(tmp_path / "t" / "ca.pem", tmp_path / "t" / cn / "cert.pem",
                           tmp_path / "t" / cn / "key.pem")
        assert info.cn == cn
    named = {c for s in certs.acl_config()["subjects"] for c in s["cert_common_names"]}
    assert named == set(certs.CERTS) - {certs.ROUTER}
    with pytest.raises(SystemExit, match="exists"):
        cli.main(["certs", "--out", str(tmp_path / "t")])

