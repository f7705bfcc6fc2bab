"""benchmarks/gpu.sh, the one prepared GPU run, also runs on CPU (``--device cpu``, tiny sizes,
8 imagined steps a candidate, a short fleet): every step exits 0 and writes its table under --out,
and the report names them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from aifnav import method

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_gpu_script_runs_on_cpu_with_tiny_sizes(tmp_path):
    out = tmp_path / "gpu"
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        ["bash", str(ROOT / "benchmarks" / "gpu.sh"), "--device", "cpu", "--presets", "tiny",
         "--repeats", "1", "--options", "plain", "--variants", "new", "--batch-robots", "2",
         "--steps", "8", "--fleet-preset", "tiny",
         # the fleet's window opens at the first plan (at most 30 s after the start) and lasts 1 s
         "--fleet-robots", "1", "--fleet-seconds", "1", "--fleet-warmup", "30",
         # a loaded 2-core machine: the limits that fit a GPU's 10-minute call are too tight here
         "--step-limit", "600", "--budget", "1500", "--out", str(out)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    decision = (out / "decision-plain.md").read_text()
    assert "| tiny | new | 1×2 | 8 |" in decision  # 8 imagined steps: --steps reached it
    fleet = (out / "fleet-tiny" / "table.md").read_text()
    assert fleet.startswith("| robots | decisions/s") and "\n| 1 |" in fleet
    assert (out / "fleet-tiny" / "fleet.png").stat().st_size > 0
    # with no --method and no --render the fleet runs what it would run: the default method on
    # rendered frames, and the decisions say so (issue 24)
    label = method.resolve(method.DEFAULT_METHOD, "tiny").label()
    (row,) = json.loads((out / "fleet-tiny" / "fleet.json").read_text())
    assert row["method"] == label and row["render"] is True and f"method {label}" in fleet
    assert row["methods_seen"] == [label] and row["method_mismatch"] == [], row
    assert "idle share, worst robot" in fleet
    assert 0.0 <= row["idle"]["r0"]["idle_share"] <= 1.0 and row["idle"]["r0"]["steps"] > 0
    assert row["idle_share_max"] == row["idle"]["r0"]["idle_share"]
    report = (out / "README.md").read_text()
    batch = (out / "batch-tiny.md").read_text()
    assert "| 2 |" in batch and "8 imagined steps" in batch
    for step in ("decision-plain", "batch-tiny", "fleet-tiny"):
        assert f"## {step} (exit 0" in report
