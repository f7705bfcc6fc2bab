"""Checkpoint defaults come from the package (aifnav.paths), so commands work from any directory."""

from __future__ import annotations

import argparse
import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from aifnav import paths
from aifnav.eval import collect, rank
from aifnav.eval import outcome as eval_outcome
from aifnav.train import outcome as train_outcome

ROOT = Path(__file__).resolve().parent.parent


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "AIFNAV_MODELS"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return {**env, **extra}


def test_models_is_the_checkout_models_folder_unless_aifnav_models_is_set(tmp_path):
    show = [sys.executable, "-c", "from aifnav import paths; print(paths.model_dir('feature'))"]
    here = subprocess.run(show, cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          check=True)
    assert Path(here.stdout.strip()) == ROOT / "models" / "feature"
    there = subprocess.run(show, cwd=tmp_path, env=_env(AIFNAV_MODELS=str(tmp_path / "ck")),
                           capture_output=True, text=True, check=True)
    assert Path(there.stdout.strip()) == tmp_path / "ck" / "feature"


@pytest.mark.parametrize(("module", "dest", "name"), [
    (rank, "feature", "feature"),
    (eval_outcome, "feature", "feature"),
    (train_outcome, "feature", "feature"),
    (collect, "policy", "diffusion"),
])
def test_checkpoint_defaults_are_committed_checkpoints_from_any_cwd(module, dest, name, tmp_path,
                                                                    monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = argparse.ArgumentParser()
    module.add_args(parser)
    default = Path(parser.get_default(dest))
    assert default.is_absolute() and default == paths.model_dir(name)
    assert (default / "config.json").is_file(), default


def test_no_argparse_default_is_relative_to_the_cwd():
    """No ``default="models/..."`` left in any add_argument of the code."""
    found = []
    for base in ("aifnav", "services", "benchmarks"):
        for path in (ROOT / base).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
                    for kw in node.keywords:
                        v = getattr(kw.value, "value", None)
                        if kw.arg == "default" and isinstance(v, str) and (
                                v == "models" or v.startswith("models/")):
                            found.append(f"{path.relative_to(ROOT)}:{node.lineno} {v!r}")
    assert not found, found


def test_eval_rank_runs_outside_the_checkout(tmp_path, monkeypatch):
    """The issue's failure: ``--feature`` defaulted to ``models/feature`` under the cwd. In this
    process (the CLI as its entry point calls it), so torch is not imported a second time."""
    from aifnav import cli

    out = tmp_path / "rank"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    assert cli.main(["eval", "rank", "--checkpoints", str(paths.model_dir("mtrssm")),
                     "--policy", str(paths.model_dir("diffusion")), "--states", "1",
                     "--candidates", "2", "--horizon", "8", "--warmup", "2",
                     "--out", str(out)]) == 0
    meta = json.loads((out / "rank.json").read_text())
    assert Path(meta["args"]["feature"]) == ROOT / "models" / "feature"
    assert list(meta["models"]) == ["mtrssm"]
