"""``aifnav view``: the loop live in Foxglove, and recorded as MCAP with ``--record FILE.mcap``.

Keys (DESIGN §3), all read-only: subscribes ``obs``, ``goal`` and ``tf`` (the robot's own
tree); asks the selector's goal queryable once at start and ``selector/plan`` at
``--report-hz``; holds ``alive/view/foxglove``.
What it hears goes to :class:`aifnav.view.channels.View`, whose context has the Foxglove SDK's
WebSocket server (open ``ws://HOST:PORT`` in the Foxglove app: "Open connection" → "Foxglove
WebSocket") and, with ``--record``, an MCAP writer. Nothing here can move the robot.
"""

from __future__ import annotations

import argparse
import logging
import threading

import foxglove
import zenoh

from aifnav import protocol, transport
from aifnav.view.channels import View

log = logging.getLogger("aifnav.view")

# 8765 is foxglove_bridge's default (and the SDK's): on a host that also runs the bridge (the
# robot, or a TurtleBot 4 owner's laptop) whichever starts second fails to bind, and a client
# told ws://host:8765 opens whichever won. One above stays out of its way (issue 25).
DEFAULT_PORT = 8766


class ViewService:
    """Feeds a :class:`View` from one robot's keys."""

    def __init__(self, session: zenoh.Session, view: View, robot: str = protocol.DEFAULT_ROBOT,
                 report_hz: float = 5.0, timeout: float = 2.0) -> None:
        if not report_hz > 0:
            raise ValueError(f"report_hz must be positive, got {report_hz!r}")
        self.session, self.view, self.robot = session, view, robot
        self.period, self.timeout = 1.0 / report_hz, timeout
        self.stop = threading.Event()
        self.errors = 0
        self._decls = [
            session.declare_subscriber(protocol.key_obs(robot),
                                       self._decoded(protocol.Observation, view.on_obs)),
            session.declare_subscriber(protocol.key_goal(robot),
                                       self._decoded(protocol.Goal, view.on_goal)),
            session.declare_subscriber(protocol.key_tf(robot),
                                       self._decoded(protocol.TfMessage, view.on_tf)),
            transport.declare_alive(session, robot, "view", "foxglove"),
        ]
        self._thread = threading.Thread(target=self._poll, name="view-reports", daemon=True)

    def _decoded(self, cls, handler):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                handler(protocol.decode(cls, transport.payload_bytes(sample)))
            except protocol.ProtocolError as exc:
                self.errors += 1
                log.warning("dropped malformed %s: %s", cls.__name__, exc)
        return on_sample

    def start(self) -> ViewService:
        try:  # the goal set before we started, if a selector holds one
            self.view.on_goal(transport.request(self.session, protocol.key_goal(self.robot),
                                                protocol.Ask(), protocol.Goal, self.timeout))
        except (TimeoutError, transport.RemoteError, protocol.ProtocolError) as exc:
            log.info("no goal yet: %s", exc)
        self._thread.start()
        return self

    def _poll(self) -> None:
        while not self.stop.is_set():
            try:
                report = transport.request(self.session, protocol.key_selector_plan(self.robot),
                                           protocol.Ask(), protocol.PlanReport, self.timeout)
                if self.view.on_report(report):
                    log.debug("decision n=%d drawn", report.n)
            except (TimeoutError, transport.RemoteError, protocol.ProtocolError) as exc:
                log.debug("no plan report: %s", exc)
            self.stop.wait(self.period)

    def close(self) -> None:
        self.stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self.timeout + 1.0)
        for d in reversed(self._decls):
            d.undeclare()


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default=protocol.DEFAULT_ROBOT)
    parser.add_argument("--host", default="127.0.0.1",
                        help="address of the Foxglove WebSocket server (0.0.0.0: every interface)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"port of the Foxglove WebSocket server (default {DEFAULT_PORT}: "
                             f"foxglove_bridge has 8765)")
    parser.add_argument("--record", default=None, metavar="FILE.mcap",
                        help="also write every channel to this MCAP file")
    parser.add_argument("--report-hz", type=float, default=5.0,
                        help="how often to ask the selector for its plan report")
    transport.add_zenoh_args(parser)


def run(args: argparse.Namespace) -> int:
    view = View(foxglove.Context())
    server = foxglove.start_server(name=f"aifnav {args.robot}", host=args.host, port=args.port,
                                   context=view.context)
    if args.record:
        view.record(args.record)
    stop = transport.StopFlag().install()
    with transport.open_session(transport.config_from_args(args)) as session:
        svc = ViewService(session, view, args.robot, args.report_hz).start()
        log.info("view of %s on ws://%s:%d%s", args.robot, args.host, server.port,
                 f", recording {args.record}" if args.record else "")
        stop.wait()
        svc.close()
    server.stop()
    view.close()
    return 0
