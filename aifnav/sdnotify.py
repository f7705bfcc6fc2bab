"""systemd's notify protocol (``sd_notify``) with no dependency: one datagram per state.

``Type=notify`` units get ``READY=1`` once a service serves; with ``WatchdogSec=`` they get
``WATCHDOG=1`` every half period from :class:`Watchdog`, but only while the service's worker
threads are alive, so a frozen process (SIGSTOP, a deadlock that stops the pinging thread) or a
dead worker stops the pings and systemd restarts the service. Outside systemd
(``NOTIFY_SOCKET`` unset) every call is a no-op.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Sequence

log = logging.getLogger(__name__)


def notify(state: str) -> bool:
    """Send ``state`` (e.g. ``READY=1``) to ``$NOTIFY_SOCKET``; False when there is none."""
    path = os.environ.get("NOTIFY_SOCKET", "")
    if not path:
        return False
    addr = "\0" + path[1:] if path.startswith("@") else path  # '@': abstract namespace
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        try:
            s.sendto(state.encode(), addr)
        except OSError as exc:
            log.warning("sd_notify %s to %s failed: %s", state, path, exc)
            return False
    return True


def watchdog_period() -> float | None:
    """Seconds between pings systemd expects (``WATCHDOG_USEC``), None if no watchdog is set or
    it is meant for another process (``WATCHDOG_PID``)."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    return int(usec) / 1e6


class Watchdog:
    """``READY=1`` now, then ``WATCHDOG=1`` every half period while ``threads`` all live."""

    def __init__(self, threads: Sequence[threading.Thread] = ()) -> None:
        self.threads = list(threads)
        self.period = watchdog_period()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)

    def start(self) -> Watchdog:
        notify("READY=1")
        if self.period:
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period / 2):
            dead = [t.name for t in self.threads if not t.is_alive()]
            if dead:
                log.error("worker thread(s) %s died: no more watchdog pings, systemd restarts "
                          "this service", dead)
                notify(f"STATUS=worker {', '.join(dead)} died")
                return
            notify("WATCHDOG=1")

    def stop(self) -> None:
        notify("STOPPING=1")
        self._stop.set()
