"""Services run at presets.SERVICE_NICE where the host allows it (issue 23: leases under load)."""

from __future__ import annotations

import os
import subprocess
import sys

from aifnav import presets, transport

PROBE = """
import os, threading, time
from aifnav import transport
ready = threading.Event()
t = threading.Thread(target=lambda: (ready.set(), time.sleep(5)), daemon=True)
t.start(); ready.wait()  # a thread started before, as an import's would be
got = transport.apply_nice(3)
tids = os.listdir("/proc/self/task")
print(got, sorted({os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in tids}))
"""


def test_every_thread_of_the_process_takes_the_niceness():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         check=True, timeout=60).stdout.split()
    assert out == ["3", "[3]"]  # raising one's niceness needs no privilege


def test_without_the_privilege_it_keeps_its_niceness_and_says_so(monkeypatch, caplog):
    now = os.getpriority(os.PRIO_PROCESS, 0)

    def refuse(which, who, prio):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", refuse)
    with caplog.at_level("INFO", logger="aifnav.transport"):
        assert transport.apply_nice(now - 5) == now
    assert "needs root or CAP_SYS_NICE" in caplog.text
    assert presets.SERVICE_NICE < 0
