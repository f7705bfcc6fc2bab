"""``aifnav doctor``: what a robot's ROS graph offers the ``ros2`` bridge, and what is missing.

One look over Zenoh (issue 25), as a client of the robot's router: the rmw_zenoh liveliness
tokens (``@ros2_lv/**``) and zenoh-bridge-ros2dds's admin-space routes
(``@/*/ros2/route/topic/**``), both read by :mod:`aifnav.ros_graph`. From them, one screen:
which transport answers, which
distribution the type hashes tell (rmw_zenoh: ``RIHS01_…`` on Jazzy, ``TypeHashNotSupported`` on
Humble; ros2dds carries bare CDR and no hash), the topics and their types, and for each topic
the bridge needs (the velocity subscriber, odometry, the camera, the scan, the hazards) whether
it is there, with a one-line remedy where not; last, the ``aifnav serve bridge`` line that fits
what was seen. Exit status 0 when everything needed is there, 1 otherwise.

:func:`gather` is the only part that touches the network; :func:`diagnose` is a pure function of
what it saw and :func:`render` of that, so both are tested on values as well as on stand-in
robots of either transport (``tests/test_doctor.py``).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field

from aifnav import protocol, rmw_zenoh, ros_graph, ros_msgs, transport
from aifnav.ros_graph import PUB, RMW_ZENOH, ROS2DDS, SUB, Endpoint

AUTO = "auto"
BRIDGE_NODE = "aifnav_bridge"  # a running aifnav bridge's own node: not the robot's
SHOWN = 14  # topic lines on the screen; the rest are counted


@dataclass(frozen=True)
class Want:
    """What the bridge needs of one robot topic."""

    role: str
    topic: str  # as the bridge's flags name it, relative to --namespace
    kind: str  # SUB: a robot node must subscribe it; PUB: publish it
    types: tuple[str, ...]  # any one of these will do
    remedy: str  # the one line for when nothing is there
    required: bool = True


def wants(cmd_topic: str = protocol.ROS_CMD_VEL, image_topic: str = protocol.ROS_IMAGE,
          compressed: bool = False) -> list[Want]:
    """The robot topics a ``ros2`` bridge with these flags reads and writes."""
    image = ros_msgs.COMPRESSED_IMAGE if compressed else ros_msgs.IMAGE
    return [
        Want("velocity", cmd_topic, SUB, ros_graph.CMD_TYPES,
             "start the base's bringup (TurtleBot 4: turtlebot4_bringup, whose "
             "create3_republisher subscribes cmd_vel), or --cmd-topic NAME of what does"),
        Want("odometry", protocol.ROS_ODOM, PUB, (ros_msgs.ODOMETRY,),
             "start the base's bringup (the Create 3 publishes odom)"),
        Want("camera", image_topic, PUB, (image,),
             "start the camera (TurtleBot 4: the OAK-D node), or --image-topic NAME"),
        Want("scan", protocol.ROS_SCAN, PUB, (ros_msgs.LASER_SCAN,),
             "start the LiDAR driver (rplidar_ros), or run the bridge with --no-monitor (the "
             "collision monitor stops every plan while no scan comes)"),
        Want("hazards", protocol.ROS_HAZARD, PUB, (ros_msgs.HAZARD_DETECTION_VECTOR,),
             "start the base's bringup (the Create 3 publishes hazard_detection): without it no "
             "bump is counted"),
        Want("ir", protocol.ROS_IR, PUB, (ros_msgs.IR_INTENSITY_VECTOR,),
             "optional: the collision monitor then also sees what stands below the LiDAR's "
             "plane (the Create 3 publishes ir_intensity)", False),
        Want("kidnap", protocol.ROS_KIDNAP, PUB, (ros_msgs.KIDNAP_STATUS,),
             "optional: a lifted robot is then stopped", False),
        Want("battery", protocol.ROS_BATTERY, PUB, (ros_msgs.BATTERY_STATE,),
             "optional: observations then carry the charge", False),
        Want("dock", protocol.ROS_DOCK, PUB, (ros_msgs.DOCK_STATUS,),
             "optional: observations then carry the dock status", False),
        Want("tf", protocol.ROS_TF, PUB, (ros_msgs.TF_MESSAGE,),
             "optional: the view then draws the robot's own frames (robot_state_publisher, the "
             "base's odom → base_link)", False),
        Want("tf_static", protocol.ROS_TF_STATIC, PUB, (ros_msgs.TF_MESSAGE,),
             "optional: the view then draws the robot's fixed frames (robot_state_publisher)",
             False),
    ]


@dataclass
class Seen:
    """What one look at the robot's Zenoh found, as it came (``gather``)."""

    tokens: list[str] = field(default_factory=list)  # liveliness keys under @ros2_lv
    routes: list[tuple[str, bytes]] = field(default_factory=list)  # ros2dds admin replies
    error: str = ""  # the session could not open: why


@dataclass(frozen=True)
class Options:
    """The bridge flags the look is judged against (the same names as ``serve bridge``'s)."""

    ros_transport: str = AUTO  # AUTO | ros2dds | rmw_zenoh
    namespace: str = ""
    domain_id: int = 0
    cmd_topic: str = protocol.ROS_CMD_VEL
    image_topic: str = protocol.ROS_IMAGE
    compressed: bool = False
    connect: tuple[str, ...] = ()


@dataclass(frozen=True)
class Check:
    role: str
    ok: bool
    text: str  # what was found
    remedy: str = ""  # when not ok: the one line that fixes it
    required: bool = True


@dataclass
class Report:
    transport: str  # ROS2DDS | RMW_ZENOH | "none"
    found: str  # what tells the transport
    distro: str  # what the type hashes tell ("" when nothing was seen)
    endpoints: list[Endpoint]
    checks: list[Check]
    command: str  # the serve bridge line that fits

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks if c.required)

    @property
    def code(self) -> int:
        return 0 if self.ok else 1


# --------------------------------------------------------------------------- the look


def gather(session: transport.Session, timeout: float = 3.0) -> Seen:
    """Every rmw_zenoh token and every zenoh-bridge-ros2dds topic route the session reaches."""
    seen = Seen()
    for reply in session.liveliness().get(ros_graph.RMW_ZENOH_GRAPH, timeout=timeout):
        if reply.ok is not None:
            seen.tokens.append(str(reply.ok.key_expr))
    for reply in session.get(ros_graph.ROS2DDS_ROUTES, timeout=timeout):
        if reply.ok is not None:
            seen.routes.append((str(reply.ok.key_expr), transport.payload_bytes(reply.ok)))
    return seen


# --------------------------------------------------------------------------- the judgement


def _parse(seen: Seen) -> tuple[list[Endpoint], list[Endpoint], set[int], int]:
    """(rmw_zenoh endpoints of the robot, ros2dds endpoints, rmw_zenoh domains with a node,
    the number of tokens or routes that were not as the specs spell them)."""
    rmw, dds, domains, odd = [], [], set(), 0
    for key in seen.tokens:
        try:
            entity = rmw_zenoh.parse_token(key)
        except protocol.ProtocolError:
            odd += 1  # e.g. zenoh-bridge-ros2dds < 1.1's own route tokens
            continue
        if entity.node_name == BRIDGE_NODE:
            continue
        domains.add(entity.domain_id)
        ep = ros_graph.from_rmw_token(key)
        if ep is not None:
            rmw.append(ep)
    for key, payload in seen.routes:
        try:
            dds.append(ros_graph.parse_ros2dds_route(key, payload))
        except protocol.ProtocolError:
            odd += 1
    return rmw, dds, domains, odd


def _distro(endpoints: list[Endpoint]) -> str:
    hashes = {e.type_hash for e in endpoints}
    if not hashes:
        return ""
    if hashes == {rmw_zenoh.TYPE_HASH_NOT_SUPPORTED}:
        return "humble (every type hash is TypeHashNotSupported)"
    if rmw_zenoh.TYPE_HASH_NOT_SUPPORTED in hashes:
        return "mixed: some nodes send type hashes, some TypeHashNotSupported (Humble)"
    store = ros_msgs.typestore("jazzy")
    other = sorted({e.msgtype for e in endpoints if e.msgtype in store.fielddefs
                    and store.hash_rihs01(e.msgtype) != e.type_hash})
    if other:
        return (f"RIHS01 type hashes, not Jazzy's for {', '.join(other)} (a later distro?): "
                f"the bridge uses the robot's")
    return "jazzy (RIHS01 type hashes, Jazzy's)"


def _names(eps: list[Endpoint]) -> str:
    return ", ".join(sorted({e.topic for e in eps}))


def _check(want: Want, eps: list[Endpoint], opts: Options) -> Check:
    name = rmw_zenoh.fully_qualified(want.topic, opts.namespace)
    mine = [e for e in eps if e.topic == name and e.kind == want.kind and e.nodes]
    verb = "subscribes" if want.kind == SUB else "publishes"
    types = sorted({e.msgtype for e in mine})
    nodes = ", ".join(sorted({n for e in mine for n in e.nodes}))
    if mine and set(types) & set(want.types):
        text = f"{name} {', '.join(types)} ({nodes})"
        if want.role == "velocity":
            text += "; the bridge publishes this type (it follows the robot's)"
        return Check(want.role, True, text, required=want.required)
    if mine:
        if want.role == "camera" and set(types) & {ros_msgs.IMAGE, ros_msgs.COMPRESSED_IMAGE}:
            fix = "drop --compressed" if ros_msgs.IMAGE in types else "add --compressed"
        elif want.role == "velocity":
            fix = ("the bridge can publish only Twist or TwistStamped: --cmd-topic NAME of a "
                   "Twist or TwistStamped input (e.g. a twist_mux input)")
        else:
            fix = f"the bridge reads {' or '.join(want.types)}"
        return Check(want.role, False, f"{name} {verb} as {', '.join(types)} ({nodes})", fix,
                     want.required)
    # not there: the same name under another namespace, or the right type under another name
    leaf = "/" + want.topic.strip("/")
    elsewhere = [e for e in eps if e.kind == want.kind and e.nodes and e.topic.endswith(leaf)
                 and set(want.types) & {e.msgtype}]
    if elsewhere:
        ns = sorted({e.topic[: -len(leaf)].strip("/") for e in elsewhere})
        flags = " or ".join(f"--namespace {n}" if n else "no --namespace" for n in ns)
        fix = f"seen as {_names(elsewhere)}: {flags}"
    else:
        typed = [e for e in eps if e.kind == want.kind and e.nodes and e.msgtype in want.types]
        flag = {"velocity": "--cmd-topic", "camera": "--image-topic"}.get(want.role)
        if typed and flag:
            fix = f"{flag} NAME, one of {_names(typed)}"
        else:
            fix = want.remedy
    what = "nothing on the robot " + verb + " it"
    if not want.required:  # one line: it costs the robot nothing it needs
        return Check(want.role, False, f"{name}: {what} ({fix})", "", False)
    return Check(want.role, False, f"{name}: {what}", fix, want.required)


def diagnose(seen: Seen, opts: Options = Options()) -> Report:
    """What ``seen`` offers a bridge started with ``opts``, and what is missing."""
    wanted = wants(opts.cmd_topic, opts.image_topic, opts.compressed)
    if seen.error:
        checks = [Check("reach", False, seen.error,
                        "check the address and port (rmw_zenohd and zenoh-bridge-ros2dds listen "
                        "on 7447) and that this machine can reach the robot")]
        return Report("none", "no session", "", [], checks, "")
    rmw, dds, domains, odd = _parse(seen)
    rmw_here = [e for e in rmw if e.domain_id == opts.domain_id]
    found = {RMW_ZENOH: rmw_here, ROS2DDS: dds}
    if opts.ros_transport == AUTO:
        chosen = RMW_ZENOH if rmw_here else ROS2DDS if dds else "none"
    else:
        chosen = opts.ros_transport
    eps = found.get(chosen, [])
    lines = []
    if rmw_here:
        lines.append(f"rmw_zenoh: {len(rmw_here)} endpoint tokens in domain {opts.domain_id}")
    if dds:
        zids = {k.split("/")[1] for k, _ in seen.routes}
        lines.append(f"ros2dds: {len(dds)} routes in {len(zids)} zenoh-bridge-ros2dds admin "
                     f"space{'s' if len(zids) > 1 else ''}")
    if odd:
        lines.append(f"{odd} tokens or routes not as rmw_zenoh or zenoh-bridge-ros2dds spell them")
    checks = []
    if eps:
        checks.append(Check("transport", True, chosen))
    else:
        other = [t for t, e in found.items() if e and t != chosen]
        other_domains = sorted(domains - {opts.domain_id})
        if chosen in (RMW_ZENOH, "none") and other_domains:
            fix = (f"the robot's rmw_zenoh graph is in ROS_DOMAIN_ID "
                   f"{', '.join(map(str, other_domains))}: --domain-id {other_domains[0]}")
        elif other:
            fix = f"the robot answers on {other[0]}: --ros-transport {other[0]}"
        else:
            fix = ("on a DDS robot (the stock TurtleBot 4) run zenoh-bridge-ros2dds there; on "
                   "rmw_zenoh connect to the robot's rmw_zenohd with its nodes running")
        what = ("no ROS graph: neither rmw_zenoh liveliness tokens nor a zenoh-bridge-ros2dds "
                "admin space answered") if chosen == "none" else f"nothing seen over {chosen}"
        checks.append(Check("transport", False, what, fix))
    distro = (_distro(eps) if chosen == RMW_ZENOH else
              "not on the wire: ros2dds carries bare CDR, no type hash" if eps else "")
    if eps:
        checks += [_check(w, eps, opts) for w in wanted]
    return Report(chosen, "; ".join(lines) or "nothing", distro, eps, checks,
                  _command(chosen, eps, opts, distro))


def _command(chosen: str, eps: list[Endpoint], opts: Options, distro: str) -> str:
    if not eps:
        return ""
    words = ["aifnav serve bridge --backend ros2"]
    if chosen == RMW_ZENOH:
        words.append(f"--ros-transport rmw_zenoh --distro "
                     f"{'humble' if distro.startswith('humble') else 'jazzy'}")
        if opts.domain_id:
            words.append(f"--domain-id {opts.domain_id}")
    if opts.namespace:
        words.append(f"--namespace {opts.namespace}")
    if opts.cmd_topic != protocol.ROS_CMD_VEL:
        words.append(f"--cmd-topic {opts.cmd_topic}")
    cmd_name = rmw_zenoh.fully_qualified(opts.cmd_topic, opts.namespace)
    if any(e.topic == cmd_name and e.kind == SUB and e.msgtype == ros_msgs.TWIST_STAMPED
           for e in eps):
        words.append("--stamped")
    if opts.image_topic != protocol.ROS_IMAGE:
        words.append(f"--image-topic {opts.image_topic}")
    if opts.compressed:
        words.append("--compressed")
    words.append("--mode client" + "".join(f" --connect {c}" for c in opts.connect))
    return " ".join(words)


# --------------------------------------------------------------------------- the screen


def render(report: Report, where: str = "") -> str:
    """The report as one screen of text."""
    out = [f"aifnav doctor{' — ' + where if where else ''}",
           f"transport  {report.transport}  ({report.found})"]
    if report.distro:
        out.append(f"distro     {report.distro}")
    eps = sorted(report.endpoints, key=lambda e: (e.topic, e.kind, e.msgtype))
    if eps:
        out.append(f"topics     {len({e.topic for e in eps})} seen "
                   f"(pub: the robot publishes it, sub: the robot subscribes it)")
        for e in eps[:SHOWN]:
            nodes = ", ".join(e.nodes) if e.nodes else "no robot node"
            out.append(f"  {e.kind}  {e.topic:<30} {e.msgtype:<40} {nodes}")
        if len(eps) > SHOWN:
            out.append(f"  … and {len(eps) - SHOWN} more")
    out.append("the bridge needs")
    for c in report.checks:
        mark = "ok  " if c.ok else ("MISS" if c.required else "--  ")
        out.append(f"  {mark} {c.role:<10} {c.text}")
        if not c.ok and c.remedy:
            out.append(f"       {'':<10} → {c.remedy}")
    if report.command:
        out.append(f"run        {report.command}")
    out.append("ready: everything the bridge needs is there" if report.ok else
               "not ready: fix the MISS lines above")
    return "\n".join(out)


# --------------------------------------------------------------------------- the command


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ros-transport", choices=(AUTO, ROS2DDS, RMW_ZENOH), default=AUTO,
                        help="judge against this transport (default: whichever answers)")
    parser.add_argument("--namespace", default="", help="the robot's namespace, as for the bridge")
    parser.add_argument("--domain-id", type=int,
                        default=int(os.environ.get("ROS_DOMAIN_ID", "0") or 0),
                        help="rmw_zenoh: ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or 0)")
    parser.add_argument("--cmd-topic", default=protocol.ROS_CMD_VEL)
    parser.add_argument("--image-topic", default=protocol.ROS_IMAGE)
    parser.add_argument("--compressed", action="store_true",
                        help="the bridge would read the camera as CompressedImage")
    parser.add_argument("--timeout", type=float, default=3.0,
                        help="seconds to wait for the robot's answers (default %(default)s)")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    opts = Options(ros_transport=args.ros_transport, namespace=args.namespace,
                   domain_id=args.domain_id, cmd_topic=args.cmd_topic,
                   image_topic=args.image_topic, compressed=args.compressed,
                   connect=tuple(args.connect))
    conf = transport.make_config(mode=args.mode or "client", connect=args.connect,
                                 listen=args.listen, config_file=args.config,
                                 multicast_scouting=not args.no_multicast_scouting,
                                 lease_ms=args.lease_ms)
    try:
        with transport.open_session(conf) as session:
            seen = gather(session, args.timeout)
    except transport.ConnectError as exc:
        seen = Seen(error=str(exc))
    report = diagnose(seen, opts)
    print(render(report, ", ".join(args.connect)))
    return report.code
