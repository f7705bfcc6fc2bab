"""The certificates of ``aifnav certs`` (aifnav/certs.py), read back with ``cryptography``: who may
serve (the extended key usages) and which names each listener proves. The handshakes these
decide are in tests/test_security.py."""

from __future__ import annotations

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from aifnav import certs


def _cert(root, cn: str) -> x509.Certificate:
    return x509.load_pem_x509_certificate((root / cn / "cert.pem").read_bytes())


def _usages(cert: x509.Certificate) -> set:
    return set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)


def _names(cert: x509.Certificate) -> set[str]:
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {*san.get_values_for_type(x509.DNSName),
            *map(str, san.get_values_for_type(x509.IPAddress))}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("certs")
    certs.make_all(root, router_hosts=("192.168.1.10", "aifnav.lab"),
                   robot_hosts=("192.168.1.20",), names=("aifnav-operator-2",))
    return root


def test_only_the_listeners_may_serve(made):
    server, client = ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH
    want = {certs.ROUTER: {server}, certs.ROBOT: {server, client}}
    for cn in (*certs.CERTS, "aifnav-operator-2"):
        assert _usages(_cert(made, cn)) == want.get(cn, {client}), cn


def test_the_robot_and_the_router_name_different_hosts(made):
    router, robot = _names(_cert(made, certs.ROUTER)), _names(_cert(made, certs.ROBOT))
    assert not router & robot
    assert {"aifnav-router", "aifnav-router.local", "localhost", "127.0.0.1", "192.168.1.10",
            "aifnav.lab"} == router
    assert {"turtlebot4", "turtlebot4.local", "192.168.1.20"} == robot
    for cn in set(certs.CERTS) - {certs.ROUTER, certs.ROBOT}:  # clients prove no host
        assert _names(_cert(made, cn)) == {cn}


@pytest.mark.parametrize("robot_host", ["localhost", "LOCALHOST", "127.0.0.1", "192.168.1.10",
                                        "aifnav-router.local"])
def test_a_host_given_to_the_robot_and_the_router_is_refused(tmp_path, robot_host):
    with pytest.raises(ValueError, match="share"):
        certs.make_all(tmp_path, router_hosts=("192.168.1.10",), robot_hosts=(robot_host,))
    assert not (tmp_path / "ca.pem").exists()  # refused before anything is written


def test_the_cli_says_why_it_refuses_a_shared_host(tmp_path, capsys):
    from aifnav import cli

    with pytest.raises(SystemExit, match="robot's certificate would be valid for the router"):
        cli.main(["certs", "--out", str(tmp_path / "t"), "--robot-host", "127.0.0.1"])
    assert cli.main(["certs", "--out", str(tmp_path / "t"), "--robot-host", "10.0.0.5"]) == 0
    out = capsys.readouterr().out
    assert "CN=aifnav-router (server)" in out and "CN=turtlebot4 (server+client)" in out
    assert "CN=aifnav-viewer (client)" in out
    assert "10.0.0.5" in _names(_cert(tmp_path / "t", certs.ROBOT))
