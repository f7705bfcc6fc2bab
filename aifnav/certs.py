"""``aifnav certs --out DIR``: a development CA and one certificate per host or service.

The common names (CN) are the ones ``deploy/tls-router.json5``'s ACL names, so the ACL can say
who may write and read each key (obs from the bridge, plans from the selector, ``cmd_vel`` from
the robot side, goal and episode from operators). Layout, as the deploy configs expect it under
``/etc/aifnav/tls``::

    DIR/ca.pem  DIR/ca.key           the CA (keep ca.key off the robots: it signs new hosts)
    DIR/<cn>/cert.pem  DIR/<cn>/key.pem

ECDSA P-256 keys (what rustls, zenoh's TLS, verifies fastest), SHA-256, one year by default. Only
the listeners' certificates (the router's, the robot's) may serve, and they name different hosts;
every other one is a client certificate (:data:`USAGES`). This is development tooling: a
production fleet uses its own PKI with the same CNs and usages.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ROUTER = "aifnav-router"
ROBOT = "turtlebot4"
# CN → what it is; the ACL in deploy/tls-router.json5 names each of these (but the router's own)
CERTS: dict[str, str] = {
    ROUTER: "the router (server certificate; clients check its name)",
    "aifnav-bridge": "robot bridge: writes obs and cmd_vel, reads plans",
    "aifnav-selector": "selector: writes plans and its heartbeat",
    "aifnav-worldmodel": "world model: reads obs, answers EFE",
    "aifnav-policy": "policy: answers propose (CEM asks EFE)",
    "aifnav-operator": "people and eval: goal, episode, plan reports, bridge state/reset",
    "aifnav-viewer": "aifnav view: reads obs, goal, plans, plan reports, presence; writes nothing",
    ROBOT: "the robot's zenoh-bridge-ros2dds: camera, odom, hazards in; cmd_vel out",
}
# The names each listener proves to its clients. They share none: the robot's certificate (its
# key lives on the robot) must not be valid for the router, or a robot could pose as the router
# to every service. The router keeps localhost / 127.0.0.1 (a one-host stack and the tests);
# the robot is reached by its own name, and its addresses come from --robot-host.
ROUTER_NAMES = ("aifnav-router", "aifnav-router.local", "localhost", "127.0.0.1")
ROBOT_NAMES = ("turtlebot4", "turtlebot4.local")
SERVER_AUTH, CLIENT_AUTH = ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH
# What each certificate may prove: only a listener is a TLS server, so a stolen service or
# operator key cannot pose as the router. The robot's zenoh-bridge-ros2dds is both: its own router
# for the bridge (tls-turtlebot4.json5), and a client of the aifnav router when the bridge runs
# without --robot-config. Every other CN (and every --name) is a client only.
USAGES = {ROUTER: (SERVER_AUTH,), ROBOT: (SERVER_AUTH, CLIENT_AUTH)}


def usages_of(cn: str) -> tuple[x509.ObjectIdentifier, ...]:
    return USAGES.get(cn, (CLIENT_AUTH,))


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "aifnav dev"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    os.chmod(path, 0o600)


def make_ca(out: Path, days: int = 365, cn: str = "aifnav dev CA"):
    """A self-signed CA in ``out`` (ca.pem, ca.key) → (certificate, key)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    out.mkdir(parents=True, exist_ok=True)
    (out / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(out / "ca.key", key)
    return cert, key


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host.lower())


def make_cert(out: Path, ca_cert, ca_key, cn: str, days: int = 365, hosts: tuple[str, ...] = (),
              usages: tuple[x509.ObjectIdentifier, ...] = (CLIENT_AUTH,)) -> Path:
    """``out/<cn>/{cert,key}.pem`` signed by the CA; ``hosts``: DNS names / IPs it serves as;
    ``usages``: its extended key usages (``SERVER_AUTH`` for a listener, ``CLIENT_AUTH`` for a
    session that connects)."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    sans = list(dict.fromkeys([x509.DNSName(cn), *map(_san, hosts)]))
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.ExtendedKeyUsage(list(usages)), critical=False)
            .sign(ca_key, hashes.SHA256()))
    d = out / cn
    d.mkdir(parents=True, exist_ok=True)
    (d / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _write_key(d / "key.pem", key)
    return d


def make_all(out: Path, days: int = 365, router_hosts: tuple[str, ...] = (),
             names: tuple[str, ...] = (), robot_hosts: tuple[str, ...] = ()) -> list[str]:
    """The CA and a certificate for every CN of :data:`CERTS` (and ``names``). The router's and
    the robot's (its zenoh-bridge-ros2dds listens for the bridge) also name their hosts, which
    must differ: ValueError names a host given to both, before anything is written."""
    hosts = {ROUTER: (*ROUTER_NAMES, *router_hosts), ROBOT: (*ROBOT_NAMES, *robot_hosts)}
    shared = {_san(h) for h in hosts[ROUTER]} & {_san(h) for h in hosts[ROBOT]}
    if shared:
        raise ValueError(f"router and robot hosts share {sorted(g.value for g in shared)!s}: "
                         f"the robot's certificate would be valid for the router (give the "
                         f"robot its own address, e.g. --robot-host 192.168.1.20)")
    ca_cert, ca_key = make_ca(out, days)
    made = []
    for cn in (*CERTS, *names):
        make_cert(out, ca_cert, ca_key, cn, days, hosts.get(cn, ()), usages_of(cn))
        made.append(cn)
    return made


@dataclass
class CertInfo:
    path: str
    cn: str
    not_after: datetime.datetime
    issuer: str


def describe(cert_path: str | Path) -> CertInfo:
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return CertInfo(str(cert_path), cns[0].value if cns else "", cert.not_valid_after_utc,
                    cert.issuer.rfc4514_string())


def check(ca_path: str | Path, cert_path: str | Path, key_path: str | Path) -> CertInfo:
    """Raise ValueError naming the file and what is wrong: missing, unreadable, expired, not
    signed by the CA, or not the key of the certificate."""
    for what, p in (("CA certificate", ca_path), ("certificate", cert_path), ("key", key_path)):
        if not Path(p).is_file():
            raise ValueError(f"{what} {p} does not exist (make them with `aifnav certs --out "
                             f"DIR`, then point the config at DIR)")
    try:
        ca = x509.load_pem_x509_certificate(Path(ca_path).read_bytes())
        cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
        key = serialization.load_pem_private_key(Path(key_path).read_bytes(), password=None)
    except ValueError as exc:
        raise ValueError(f"cannot read {ca_path} / {cert_path} / {key_path} as PEM: {exc}") from exc
    info = describe(cert_path)
    now = datetime.datetime.now(datetime.timezone.utc)
    if not (cert.not_valid_before_utc <= now <= cert.not_valid_after_utc):
        raise ValueError(f"certificate {cert_path} (CN={info.cn}) is not valid now: "
                         f"{cert.not_valid_before_utc} .. {cert.not_valid_after_utc}")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as exc:
        raise ValueError(f"certificate {cert_path} (CN={info.cn}, issuer {info.issuer}) is not "
                         f"signed by the CA {ca_path}: {exc or type(exc).__name__}") from exc
    if key.public_key().public_numbers() != cert.public_key().public_numbers():
        raise ValueError(f"key {key_path} is not the key of certificate {cert_path}")
    return info


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="directory for ca.pem and <cn>/*.pem")
    parser.add_argument("--days", type=int, default=365)
    parser.add_argument("--router-host", action="append", default=[], metavar="NAME|IP",
                        help="another name or address clients reach the router by (repeatable)")
    parser.add_argument("--robot-host", action="append", default=[], metavar="NAME|IP",
                        help="another name or address the bridge reaches the robot by "
                             "(repeatable; none of the router's)")
    parser.add_argument("--name", action="append", default=[], metavar="CN",
                        help="an extra certificate (e.g. a second operator; add it to the ACL)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing CA")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if (out / "ca.pem").exists() and not args.force:
        raise SystemExit(f"{out / 'ca.pem'} exists: a new CA would invalidate every certificate "
                         f"it signed (--force to replace it)")
    try:
        made = make_all(out, args.days, tuple(args.router_host), tuple(args.name),
                        tuple(args.robot_host))
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    for cn in made:
        uses = "+".join({SERVER_AUTH: "server", CLIENT_AUTH: "client"}[u] for u in usages_of(cn))
        print(f"{out / cn}/cert.pem  CN={cn} ({uses})  {CERTS.get(cn, '(extra)')}")
    print(f"{out / 'ca.pem'}  the CA; keep {out / 'ca.key'} off the robots")
    return 0


# ------------------------------------------------------------------ the router's ACL

ROLES = ("bridge", "selector", "worldmodel", "policy", "operator", "viewer", "robot")
ROLE_CN = {"bridge": "aifnav-bridge", "selector": "aifnav-selector",
           "worldmodel": "aifnav-worldmodel", "policy": "aifnav-policy",
           "operator": "aifnav-operator", "viewer": "aifnav-viewer", "robot": "turtlebot4"}
# The viewer (aifnav view, services/view) reads what the view draws and nothing else: obs, goal,
# plans, the goal and plan-report queryables (the report carries the EFE terms), presence. It
# may not write goal, episode or plans, reset or teleport the bridge, nor ask the world model's
# EFE or the policy's proposals (computations that cost the robot's planning time).

# the robot topics the bridge reads (services/robot_bridge/ros2.py), bare and under a namespace
_ROS_TOPICS = ["oakd/**", "odom", "hazard_detection", "scan", "kidnap_status", "battery_state",
               "dock_status", "tf", "tf_static"]
_ROS_IN = _ROS_TOPICS + [f"*/{t}" for t in _ROS_TOPICS]
# key group → (key expressions, writers, readers) for publications
PUBLISH: dict[str, tuple[list[str], tuple[str, ...], tuple[str, ...]]] = {
    "obs": (["aif/*/obs"], ("bridge",), ("selector", "worldmodel", "operator", "viewer")),
    "plan": (["aif/*/plan"], ("selector",), ("bridge", "operator", "viewer")),
    "heartbeat": (["aif/*/selector/heartbeat"], ("selector",), ("bridge",)),
    "goal": (["aif/*/goal"], ("operator", "selector"), ("selector", "worldmodel", "viewer")),
    "episode": (["aif/*/episode"], ("operator",), ("bridge", "selector", "worldmodel")),
    "cmd_vel": (["cmd_vel", "*/cmd_vel"], ("bridge",), ("robot",)),
    "robot_topics": (_ROS_IN, ("robot",), ("bridge",)),
    # the robot's own /tf and /tf_static, relayed by the bridge for the view
    "tf": (["aif/*/tf"], ("bridge",), ("operator", "viewer")),
}
# key group → (key expressions, who answers, who asks) for queries
QUERY: dict[str, tuple[list[str], tuple[str, ...], tuple[str, ...]]] = {
    "goal_query": (["aif/*/goal"], ("selector", "worldmodel"),
                   ("operator", "viewer", "selector", "worldmodel")),
    "propose": (["aif/*/policy/propose"], ("policy",), ("selector",)),
    "efe": (["aif/*/worldmodel/efe"], ("worldmodel",), ("selector", "policy")),
    "report": (["aif/*/selector/plan"], ("selector",), ("operator", "viewer")),
    "bridge": (["aif/*/bridge/reset", "aif/*/bridge/state"], ("bridge",), ("operator",)),
    # zenoh-bridge-ros2dds's admin space, read only (no put is granted on it): the bridge asks
    # which type the robot's cmd_vel subscriber takes (aifnav.ros_graph), the operator's
    # `aifnav doctor` every route. Default deny drops these queries at the router's ingress
    # like any other (measured: tests/test_tf_relay.py), so without this the bridge falls
    # back to its --stamped guess and the doctor sees no ros2dds graph.
    "ros2_admin": (["@/*/ros2/**"], ("robot",), ("bridge", "operator")),
    # what zenoh-bridge-ros2dds latched for TRANSIENT_LOCAL topics (/tf_static): its
    # PublicationCache's queryable (services/robot_bridge/ros_link.py, LATCHED), whose replies
    # carry the topic's own key
    "ros2_latched": (["@ros2_pub_cache/*/tf_static", "@ros2_pub_cache/*/*/tf_static",
                      "tf_static", "*/tf_static"], ("robot",), ("bridge",)),
}
# role → the service name of its presence token (aif/<robot>/alive/<name>/<kind>); the view's
# is watched by no service (protocol.Alive names the ones it watches), so it moves nothing
TOKENS = {"bridge": "bridge", "selector": "selector", "worldmodel": "worldmodel",
          "policy": "policy", "viewer": "view"}


def _rule(rid: str, messages: list[str], flow: str, keys: list[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": keys}


def acl_config() -> dict:
    """Default deny; each key's writers and readers by certificate CN (deploy/tls-router.json5).

    ingress = what a client sends the router, egress = what the router passes on to a client:
    a put is allowed in from its writers only and out to its readers only; a query in from its
    askers only and out to its answerers only, their replies the other way."""
    rules: list[dict] = []
    grants: dict[str, list[str]] = {r: [] for r in ROLES}

    def grant(roles, rid, messages, flow, keys):
        rules.append(_rule(rid, messages, flow, keys))
        for r in roles:
            grants[r].append(rid)

    for g, (keys, writers, readers) in PUBLISH.items():
        grant(writers, f"{g}-write", ["put", "delete"], "ingress", keys)
        grant(writers, f"{g}-see-readers", ["declare_subscriber"], "egress", keys)
        grant(readers, f"{g}-subscribe", ["declare_subscriber"], "ingress", keys)
        grant(readers, f"{g}-receive", ["put", "delete"], "egress", keys)
    for g, (keys, answerers, askers) in QUERY.items():
        grant(answerers, f"{g}-serve", ["declare_queryable", "reply"], "ingress", keys)
        grant(answerers, f"{g}-receive-queries", ["query"], "egress", keys)
        grant(askers, f"{g}-ask", ["query"], "ingress", keys)
        grant(askers, f"{g}-receive-replies", ["reply", "declare_queryable"], "egress", keys)
    for r, s in TOKENS.items():  # a service may hold its own presence token only
        grant((r,), f"alive-{s}", ["liveliness_token"], "ingress", [f"aif/*/alive/{s}/*"])
    watchers = ("bridge", "selector", "worldmodel", "policy", "operator", "viewer")
    alive = ["aif/*/alive/**"]
    grant(watchers, "alive-watch-in", ["declare_liveliness_subscriber", "liveliness_query"],
          "ingress", alive)
    grant(watchers, "alive-watch-out", ["liveliness_token", "reply",
                                        "declare_liveliness_subscriber"], "egress", alive)
    ros_lv = ["@ros2_lv/**"]  # zenoh-bridge-ros2dds announces its ROS graph here
    grant(("robot",), "ros2-graph-in", ["liveliness_token", "declare_liveliness_subscriber",
                                        "liveliness_query"], "ingress", ros_lv)
    grant(("robot",), "ros2-graph-out", ["liveliness_token", "reply"], "egress", ros_lv)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": r, "cert_common_names": [ROLE_CN[r]]} for r in ROLES],
        "policies": [{"id": f"{r}-policy", "rules": grants[r], "subjects": [r]} for r in ROLES],
    }


def robot_acl_config() -> dict:
    """The robot's own router (its zenoh-bridge-ros2dds): default deny, and the bridge alone may
    command it, read its topics and ask its admin space and latched topics (its own ROS side is
    local, under no ACL). ``aifnav doctor`` against this router runs as the bridge
    (``--config tls-bridge-robot.json5``): the operator's CN is not one it names."""
    full = acl_config()
    policy = next(p for p in full["policies"] if p["subjects"] == ["bridge"])
    keep = [r for r in policy["rules"] if r.startswith(("cmd_vel-", "robot_topics-",
                                                         "ros2_admin-", "ros2_latched-"))]
    return {"enabled": True, "default_permission": "deny",
            "rules": [r for r in full["rules"] if r["id"] in keep],
            "subjects": [s for s in full["subjects"] if s["id"] == "bridge"],
            "policies": [{"id": "bridge-policy", "rules": keep, "subjects": ["bridge"]}]}


TLS_DIR = "/etc/aifnav/tls"


def tls_section(cn: str, listen: bool, tls_dir: str = TLS_DIR) -> dict:
    side = "listen" if listen else "connect"
    return {"root_ca_certificate": f"{tls_dir}/ca.pem",
            f"{side}_private_key": f"{tls_dir}/{cn}/key.pem",
            f"{side}_certificate": f"{tls_dir}/{cn}/cert.pem",
            "enable_mtls": True}
