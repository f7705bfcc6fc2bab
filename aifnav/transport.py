"""Zenoh configuration and session helpers shared by every ``aifnav serve ...`` command.

The flags are those of the Zenoh examples: ``--mode --connect --listen --config``. A json5 file
(TLS, mTLS, ACL, ...: see ``deploy/``) is loaded first and the flags override it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import zenoh

from aifnav import presets, protocol, sdnotify

log = logging.getLogger(__name__)


ZENOH_MODES = ("peer", "client", "router")

# zenoh's types under names of this module, so the rest of aifnav (the client) annotates with
# them without importing zenoh: this stays the one module under aifnav/ that does.
Session = zenoh.Session
Sample = zenoh.Sample


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The Zenoh examples' flags."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=list(ZENOH_MODES), default=None,
                   help="zenoh session mode (default: peer)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--config", "-c", default=None, metavar="FILE.json5",
                   help="zenoh json5 configuration file, applied before the flags")
    g.add_argument("--no-multicast-scouting", action="store_true",
                   help="turn off multicast scouting (tests, isolated networks)")
    g.add_argument("--no-shm", action="store_true",
                   help="turn off shared memory (benchmarks: loopback then resembles a link)")
    g.add_argument("--lease-ms", type=int, default=presets.ZENOH_LEASE_MS,
                   help="link lease this session advertises: a peer that stops answering (frozen, "
                        "unplugged) is dropped after it (default %(default)s ms; a value set in "
                        "--config wins over this default)")
    g.add_argument("--nice", type=int, default=presets.SERVICE_NICE,
                   help="scheduling niceness of a service or router process (default "
                        "%(default)s; below the one it starts with needs root or CAP_SYS_NICE, "
                        "else it keeps that one and says so)")


def apply_nice(nice: int) -> int:
    """Every thread of this process to niceness ``nice`` (Linux's nice is per thread: setting
    only the calling one would leave the threads already started, e.g. by an import, behind);
    returns the niceness it runs at. Not allowed to raise its priority, it keeps the one it has
    (all its threads have it: the first refusal comes before any change)."""
    now = os.getpriority(os.PRIO_PROCESS, 0)
    if nice == now:
        return now
    try:
        for tid in os.listdir("/proc/self/task"):
            with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
    except PermissionError:
        log.info("runs at nice %d: nice %d needs root or CAP_SYS_NICE (the systemd units set "
                 "Nice=)", now, nice)
        return now
    return nice


_ZENOH_DEFAULT_LEASE = "10000"


def make_config(
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    multicast_scouting: bool = True,
    shared_memory: bool | None = None,
    lease_ms: int | None = presets.ZENOH_LEASE_MS,
) -> zenoh.Config:
    """Build a ``zenoh.Config``: json5 file first, then each explicit setting over it.

    ``lease_ms`` replaces zenoh's default link lease (10 s) unless the file sets its own: the
    dead-man (DESIGN §4) needs a frozen peer's liveliness gone in well under a second. Likewise
    ``presets.ZENOH_CONNECT_RETRY`` replaces zenoh's reconnect back-off (up to 4 s between tries)
    unless the file sets ``connect/retry``: plans resume within 2 s of a link coming back."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if lease_ms is not None and conf.get_json("transport/link/tx/lease") == _ZENOH_DEFAULT_LEASE:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
        conf.insert_json5("transport/link/tx/keep_alive", json.dumps(presets.ZENOH_KEEP_ALIVE))
    if conf.get_json("connect/retry") == "null":
        conf.insert_json5("connect/retry", json.dumps(presets.ZENOH_CONNECT_RETRY))
    if mode:
        conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if not multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(shared_memory))
    return conf


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    return make_config(
        mode=args.mode,
        connect=args.connect,
        listen=args.listen,
        config_file=args.config,
        multicast_scouting=not args.no_multicast_scouting,
        shared_memory=False if args.no_shm else None,
        lease_ms=getattr(args, "lease_ms", presets.ZENOH_LEASE_MS),
    )


def local_config(
    listen: str | None = None, connect: str | None = None, mode: str = "peer"
) -> zenoh.Config:
    """A loopback-only config with scouting off: what tests and the demo use. Zenoh still
    waits ``scouting/delay`` (500 ms) at every open for peers to scout; with the endpoints
    given there is nothing to wait for."""
    conf = make_config(
        mode=mode,
        listen=[listen] if listen else [],
        connect=[connect] if connect else [],
        multicast_scouting=False,
    )
    conf.insert_json5("scouting/delay", "0")
    return conf


class ConnectError(SystemExit):
    """A session that could not open; the text says which endpoint, which certificate, what to
    check (a SystemExit, so a command ends with that text rather than a traceback)."""


def _json(conf: zenoh.Config, key: str):
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # noqa: BLE001 - absent keys read as None
        return None


def tls_files(conf: zenoh.Config) -> dict[str, str] | None:
    """The TLS files a config uses on its side (router: listen, else connect); None if no TLS
    endpoint is configured."""
    mode = _json(conf, "mode") or "peer"
    listen = _json(conf, "listen/endpoints") or []
    connect = _json(conf, "connect/endpoints") or []
    if isinstance(listen, dict):
        listen = listen.get(mode, [])
    if isinstance(connect, dict):
        connect = connect.get(mode, [])
    side = "listen" if mode == "router" else "connect"
    eps = listen if side == "listen" else connect
    if not any(str(e).startswith(("tls/", "quic/")) for e in eps):
        return None
    tls = _json(conf, "transport/link/tls") or {}
    files = {"ca": tls.get("root_ca_certificate")}
    if tls.get("enable_mtls") or side == "listen":
        files |= {"cert": tls.get(f"{side}_certificate"), "key": tls.get(f"{side}_private_key")}
    files["endpoints"] = ", ".join(map(str, eps))
    return files


def check_tls(conf: zenoh.Config) -> str:
    """Refuse a TLS config whose files are missing, unreadable, expired or not from its CA,
    before zenoh gets to fail obscurely; → a line describing the certificate ('' if no TLS)."""
    files = tls_files(conf)
    if files is None:
        return ""
    from aifnav import certs  # cryptography loads only where TLS is configured (0.3 s a start)

    missing = [k for k in ("ca", "cert", "key") if k in files and not files[k]]
    if missing:
        raise ConnectError(f"TLS endpoint {files['endpoints']} but transport/link/tls names no "
                           f"{' / '.join(missing)} file")
    if "cert" not in files:
        return f"CA {files['ca']}"
    try:
        info = certs.check(files["ca"], files["cert"], files["key"])
    except ValueError as exc:
        raise ConnectError(f"TLS on {files['endpoints']}: {exc}") from exc
    return f"certificate {files['cert']} (CN={info.cn}), CA {files['ca']}"


@contextmanager
def open_session(conf: zenoh.Config) -> Iterator[zenoh.Session]:
    """A zenoh session that is always closed, so processes exit promptly.

    TLS files are checked first; a session that cannot open says which endpoint, which
    certificate and what to check."""
    session = open_checked(conf)
    try:
        yield session
    finally:
        session.close()


def open_checked(conf: zenoh.Config) -> zenoh.Session:
    who = check_tls(conf)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        mode = _json(conf, "mode") or "peer"
        eps = _json(conf, "connect/endpoints") or _json(conf, "listen/endpoints")
        hint = ""
        if who:
            hint = (f" with {who}. Check: the router is up and listens there; its certificate "
                    f"names the host you connect to; both certificates come from the same CA; "
                    f"your CN is one the router's ACL names (deploy/tls-router.json5)")
        raise ConnectError(f"zenoh session ({mode}) could not open on {eps}{hint}: {exc}") from exc


def declare_alive(session: zenoh.Session, robot: str, service: str, kind: str):
    """The liveliness token that tells others this service is up (DESIGN §3)."""
    return session.liveliness().declare_token(protocol.key_alive(robot, service, kind))


def alive_now(session: zenoh.Session, key: str, timeout: float = 1.0) -> list[str]:
    """The liveliness tokens matching ``key`` as a query finds them now (the router's view)."""
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout)
            if r.ok is not None]


def is_put(sample: zenoh.Sample) -> bool:
    """A sample that puts (a liveliness token declared); False for a delete (token gone)."""
    return sample.kind == zenoh.SampleKind.PUT


def payload_bytes(obj) -> bytes:
    """Sample/Query/Reply payload → bytes (empty when there is none)."""
    payload = getattr(obj, "payload", None)
    return b"" if payload is None else payload.to_bytes()


def request(session: zenoh.Session, key: str, message, reply_cls, timeout: float):
    """One query → the first reply decoded as ``reply_cls``.

    Raises TimeoutError when nobody answers, RemoteError when the service answered with an error.
    """
    # No consolidation: the default holds replies back until the query completes, i.e. until
    # the timeout when a single queryable answers.
    t0 = time.monotonic()
    replies = session.get(key, payload=message.encode(), timeout=timeout,
                          consolidation=zenoh.ConsolidationMode.NONE)
    for reply in replies:
        if reply.ok is not None:
            return protocol.decode(reply_cls, reply.ok.payload.to_bytes())
        why = reply.err.payload.to_bytes().decode("utf-8", "replace")
        if why == "Timeout" and time.monotonic() - t0 >= 0.9 * timeout:
            break  # zenoh's own timeout comes as an error reply: it is no service's answer
        raise RemoteError(f"{key}: {why}")
    waited = time.monotonic() - t0
    if waited < 0.9 * timeout:  # finalised early: nobody answers, or the answerer or link went
        raise TimeoutError(f"{key}: no reply; the query ended after {waited:.1f} s of its "
                           f"{timeout:.1f} s (no service answers it, or the one that did went "
                           f"away or its link dropped)")
    raise TimeoutError(f"{key}: no reply within {timeout:.1f} s")


def request_all(session: zenoh.Session, key: str, message, reply_cls, timeout: float) -> list:
    """One query → every well-formed reply decoded as ``reply_cls`` (errors and junk skipped)."""
    out = []
    for reply in session.get(key, payload=message.encode(), timeout=timeout,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            try:
                out.append(protocol.decode(reply_cls, reply.ok.payload.to_bytes()))
            except protocol.ProtocolError as exc:
                log.warning("%s: malformed reply ignored: %s", key, exc)
    return out


def recover_episode(session: zenoh.Session, robot: str,
                    timeout: float = 1.0) -> protocol.Episode | None:
    """The running episode as the services holding it answer on ``episode`` (newest stamp), so a
    restarted service rejoins it; None when nobody holds one."""
    held = request_all(session, protocol.key_episode(robot), protocol.Ask(), protocol.Episode,
                       timeout)
    return max(held, key=lambda e: e.stamp) if held else None


def recover_goal(session: zenoh.Session, robot: str, timeout: float = 1.0) -> protocol.Goal | None:
    """The goal as the services holding it answer on ``goal`` (newest stamp); None if nobody."""
    held = request_all(session, protocol.key_goal(robot), protocol.Ask(), protocol.Goal, timeout)
    return max(held, key=lambda g: g.stamp) if held else None


class RemoteError(RuntimeError):
    """A queryable answered ``reply_err``."""


def serve_until(stop: StopFlag, threads=(), loops=()) -> None:
    """Block until SIGINT/SIGTERM while telling systemd the service is up and alive (READY=1,
    then watchdog pings while ``threads`` live and ``loops`` make progress, this main loop
    among them: aifnav.sdnotify)."""
    # it wakes every 0.5 s: 2 s without a tick is a main thread that no longer runs (the one
    # that takes the signals)
    main = sdnotify.Progress("main", 2.0)
    dog = sdnotify.Watchdog(threads, [main, *loops]).start()
    try:
        # a timed wait: an untimed one was seen to miss a SIGTERM that came right after a
        # SIGCONT (the router hung past its stop timeout in 4 of 8 runs)
        while not stop.wait(0.5):
            main.tick()
    finally:
        dog.stop()


class StopFlag:
    """Set by SIGINT/SIGTERM; services poll it or wait on it instead of ``while True: sleep``."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def install(self) -> StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self._event.set())
        return self

    def set(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)


def run_router(conf: zenoh.Config, stop: StopFlag) -> None:
    """A zenoh router in this Python process (no zenohd binary needed)."""
    conf.insert_json5("mode", '"router"')
    with open_session(conf) as session:
        log.info("zenoh router %s up on %s%s", session.info.zid(),
                 _json(conf, "listen/endpoints"),
                 " with access control" if (_json(conf, "access_control") or {}).get("enabled")
                 else "")
        serve_until(stop)
    log.info("router stopped")
