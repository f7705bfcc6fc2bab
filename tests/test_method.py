"""One method, one config (aifnav/method.py): resolution, files, the flags each service takes,
the same value wherever a method is named (stack, systemd unit, eval nav), the decision as a pure
function. The lockstep run that repeats the decisions of before the move: test_reproducible.py."""

from __future__ import annotations

import argparse
import re
import typing
from pathlib import Path

import numpy as np
import pytest

from aifnav import cli, method, method_cli, paths
from aifnav.method import MethodConfig, resolve
from aifnav.models import decision, efe
from aifnav.stack import Stack, StackSpec

ROOT = Path(__file__).resolve().parent.parent


def _parse(words: tuple[str, ...], argv: list[str]) -> argparse.Namespace:
    """``argv`` as the ``aifnav <words>`` command parses it (its module's own flags)."""
    module = __import__(cli.COMMANDS[words][0], fromlist=["add_args"])
    parser = argparse.ArgumentParser()
    module.add_args(parser)
    return parser.parse_args(argv)


def _service_method(argv: list[str]) -> MethodConfig:
    """The method the command line ``argv`` (``serve <service> ...``) resolves."""
    words = tuple(argv[:2])
    return method_cli.method_from_args(_parse(words, argv[2:]))


# ------------------------------------------------------------------ resolution


def test_every_method_resolves_at_the_cpu_preset_and_names_itself():
    for name in method.METHODS:
        cfg = resolve(name)
        assert cfg.name == name and cfg.preset == "cpu"
        assert (cfg.sampling.M, cfg.sampling.N) == (2, 2)
    assert resolve("paper", "paper").sampling.M == 5  # the paper's 5 × 5, one flag away
    assert resolve().name == method.DEFAULT_METHOD == "outcome-higher-kl-driven"
    assert resolve().world_model.outcome == "outcome"
    assert resolve().world_model.feature == "feature-driven"  # f with its driven head
    paper = resolve("paper")
    assert paper.efe.mode == "full" and paper.world_model.outcome is None
    assert paper.policy.kind == "diffusion" and paper.world_model.kind == "mtrssm"


def test_overlays_change_only_what_they_name():
    base, strict = resolve("outcome").model_dump(), resolve("outcome-strict").model_dump()
    diff = {(s, k) for s in base if isinstance(base[s], dict) for k in base[s]
            if base[s][k] != strict[s][k]}
    assert diff == {("efe", "bump_preference")}
    assert resolve("outcome-replan16").planning.execute == 16
    assert resolve("outcome-cem").planning.propose_timeout == 900.0
    assert method.METHODS["outcome"] == {"world_model": {"outcome": "outcome"},  # not mutated
                                         "planning": {"stop_on_bump": True}}
    assert resolve("outcome").planning.stop_on_bump and not resolve("paper").planning.stop_on_bump


def test_the_registries_hold_the_kinds_the_config_names():
    from aifnav.eval.bounds import BOUNDS
    from aifnav.models.policy.registry import POLICIES
    from aifnav.models.worldmodel.registry import WORLD_MODELS

    assert set(method.POLICY_KINDS) == set(POLICIES)
    assert set(method.WORLD_MODEL_KINDS) == set(WORLD_MODELS)
    assert set(method.BOUND_KINDS) == set(BOUNDS)
    fields = {"policy": method.PolicySection.model_fields["kind"],
              "world_model": method.WorldModelSection.model_fields["kind"]}
    assert set(typing.get_args(fields["policy"].annotation)) == set(POLICIES)
    assert set(typing.get_args(fields["world_model"].annotation)) == set(WORLD_MODELS)


def test_a_written_method_reads_back_equal_and_a_json5_file_overlays_a_base(tmp_path):
    cfg = resolve("outcome-extrinsic", overrides={"sampling": {"M": 3}})
    assert resolve(cfg.write(tmp_path / "m.json")) == cfg
    f = tmp_path / "mine.json5"
    f.write_text("// my robot: the default, replanning sooner\n"
                 "{base: 'outcome', planning: {execute: 16,}, sampling: {N: 4}}\n")
    mine = resolve(f)
    assert mine.name == "mine" and mine.preset == "cpu"
    assert mine.planning.execute == 16 and (mine.sampling.M, mine.sampling.N) == (2, 4)
    assert mine.world_model.outcome == "outcome"
    assert resolve(f, "paper").sampling.M == 5


@pytest.mark.parametrize("overrides, field, value", [
    ({"sampling": {"M": "zero"}}, "sampling.M", "'zero'"),
    ({"sampling": {"N": 0}}, "sampling.N", "0"),
    ({"efe": {"mode": "greedy"}}, "efe.mode", "'greedy'"),
    ({"efe": {"bump_preference": 1.5}}, "efe.bump_preference", "1.5"),
    ({"planning": {"execute": 65}}, "planning.execute", "65"),
    ({"world_model": {"kind": "lstm"}}, "world_model.kind", "'lstm'"),
    ({"policy": {"speed": 1}}, "policy.speed", "1"),
])
def test_bad_values_are_refused_naming_the_field_and_the_value(overrides, field, value):
    with pytest.raises(ValueError) as err:
        resolve("outcome", overrides=overrides)
    assert field in str(err.value) and value in str(err.value)


def test_bad_names_and_files_are_refused_clearly(tmp_path):
    with pytest.raises(ValueError, match="method must be one of .* got 'ourz'"):
        resolve("ourz")
    with pytest.raises(ValueError, match="preset must be one of .* got 'gpu'"):
        resolve("outcome", "gpu")
    bad = tmp_path / "bad.json5"
    bad.write_text("{sampling: {M: 2,")
    with pytest.raises(ValueError, match="is not json5"):
        resolve(bad)
    bad.write_text("{base: 'ourz'}")
    with pytest.raises(ValueError, match="base must be one of .* got 'ourz'"):
        resolve(bad)


# ------------------------------------------------------------------ flags


def test_each_service_takes_flags_of_its_own_sections_only():
    def flags(words):
        module = __import__(cli.COMMANDS[words][0], fromlist=["add_args"])
        parser = argparse.ArgumentParser()
        module.add_args(parser)
        return {o for a in parser._actions for o in a.option_strings if "." in o}

    sel, wm, pol = (flags(("serve", w)) for w in ("selector", "worldmodel", "policy"))
    assert {"--sampling.M", "--efe.mode", "--planning.execute"} <= sel
    assert not any(f.startswith(("--world_model.", "--policy.")) for f in sel)
    assert {"--world_model.outcome", "--efe.bump_preference"} <= wm
    assert not any(f.startswith(("--planning.", "--policy.")) for f in wm)
    assert {"--policy.kind", "--sampling.M"} <= pol
    generated = {f"--{s}.{k}" for s in method.SECTIONS for k in method.SECTIONS[s].model_fields}
    assert flags(("eval", "nav")) == generated  # eval nav launches every service


def test_overrides_on_the_command_line_and_the_efe_mode_apart_from_zenohs():
    cfg = _service_method(["serve", "selector", "--method", "outcome", "--planning.execute",
                           "16", "--planning.overlap", "none", "--efe.bump_term", "false",
                           "--mode", "client"])
    assert cfg.planning.execute == 16 and cfg.planning.overlap is None
    assert cfg.efe.bump_term is False and cfg.efe.mode == "full"
    assert _parse(("serve", "selector"), ["--mode", "client"]).mode == "client"
    with pytest.raises(SystemExit):  # the EFE mode is no value of --mode any more
        _parse(("serve", "selector"), ["--mode", "only-extrinsic"])
    with pytest.raises(SystemExit, match="sampling.M"):
        _service_method(["serve", "selector", "--sampling.M", "-1"])


# ------------------------------------------------------------------ one value everywhere


def _unit_argv(unit: str, env: dict[str, str]) -> list[str]:
    text = (ROOT / "deploy" / "systemd" / unit).read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
    words = line.split("=", 1)[1].split()[1:]  # drop the executable
    return [re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], w) for w in words]


def _env_file() -> dict[str, str]:
    lines = (ROOT / "deploy" / "aifnav.env").read_text().splitlines()
    return dict(ln.split("=", 1) for ln in lines if ln and not ln.startswith("#"))


@pytest.mark.parametrize("name", list(method.METHODS))
def test_stack_systemd_and_eval_nav_resolve_the_same_method(name, tmp_path):
    nav = method_cli.method_from_args(_parse(("eval", "nav"), ["--method", name]))
    stack = Stack(StackSpec(method=nav), tmp_path).commands()
    services = ["selector", "worldmodel", "policy"]
    from_stack = {s: _service_method(stack[s]) for s in services}
    env = {**_env_file(), "AIFNAV_METHOD": name}
    units = {s: _service_method(_unit_argv(f"aifnav-{s}.service", env)) for s in services}
    for s in services:
        assert from_stack[s] == nav, s
        if nav.world_model.bound is None:  # the units deploy methods, not the sim's bounds
            assert units[s] == nav, s
    # a unit names the method and nothing of it: no method setting is raw argv
    for s in services:
        argv = _unit_argv(f"aifnav-{s}.service", env)
        assert not any(w.startswith(("--efe", "--sampling", "--planning", "--policy.",
                                     "--world_model", "--kind", "--checkpoint", "--overlap"))
                       for w in argv), argv


def test_the_units_run_the_default_method():
    assert _env_file()["AIFNAV_METHOD"] == method.DEFAULT_METHOD


def test_the_stack_passes_only_the_method_file(tmp_path):
    spec = StackSpec(method=resolve("render-extrinsic-bump"), models=Path("M"), seed=3)
    cmds = Stack(spec, tmp_path).commands()
    assert cmds["worldmodel"][:2] == ["serve", "bound"]
    for s in ("selector", "worldmodel", "policy"):
        i = cmds[s].index("--method")
        assert resolve(cmds[s][i + 1]) == spec.method
        assert not any(w.startswith(("--efe", "--sampling", "--planning", "--world_model"))
                       for w in cmds[s])


# ------------------------------------------------------------------ the decision, off the wire


def _terms(c=4, t=6, seed=0, bump=True):
    rng = np.random.default_rng(seed)
    return decision.Terms(rng.random((c, t)), rng.random((c, t)),
                          rng.random((c, t)) * 3 if bump else None)


@pytest.mark.parametrize("name", ["paper", "only-extrinsic", "only-epistemic", "outcome",
                                  "outcome-nobump", "outcome-replan16"])
def test_decide_is_propose_score_combine_choose(name):
    cfg = resolve(name)
    cands = np.random.default_rng(1).normal(size=(4, 2 + 6, 2)).astype(np.float32)
    terms = _terms()
    seen = []

    def score(futures):
        seen.append(futures)
        return terms

    d = decision.decide(lambda: cands, score, 3, cfg.efe, cfg.planning.execute)
    assert np.array_equal(seen[0], cands[:, 2:])  # scored are the futures a_{t+1:t+T_F}
    it = efe.iteration(3, cfg.planning.execute)
    bump = terms.bump if cfg.efe.bump_term else None
    assert np.array_equal(d.G, efe.combine(terms.epistemic, terms.extrinsic, it, cfg.efe.mode,
                                           bump))
    assert d.chosen == int(np.argmin(d.G))
    assert np.array_equal(d.actions, cands[d.chosen, 2:2 + cfg.planning.execute])
    assert d.precision == efe.precision(it)
    # CEM scores with the same combination
    _, g = decision.evaluate(cands[:, 2:], score, 3, cfg.efe, cfg.planning.execute)
    assert np.array_equal(g, d.G)


def test_the_bump_term_enters_g_only_where_the_method_says():
    t = _terms()
    with_bump = decision.combine(t, 0, resolve("outcome").efe)
    without = decision.combine(t, 0, resolve("outcome-nobump").efe)
    assert np.allclose(with_bump - without, t.bump.mean(1), atol=1e-6)


@pytest.mark.parametrize("name", list(method.METHODS))
def test_every_method_finds_its_committed_checkpoints_from_any_directory(name, tmp_path,
                                                                         monkeypatch):
    monkeypatch.chdir(tmp_path)  # defaults come from the package, not the working directory
    args = _parse(("eval", "nav"), ["--method", name])
    cfg, models = method_cli.method_from_args(args), Path(args.models)
    assert models.is_absolute() and models == paths.MODELS
    wm, folders = cfg.world_model, []
    if wm.bound in (None, "render"):
        folders += [wm.checkpoint or wm.kind, wm.feature]
    if wm.bound is None and wm.outcome:
        folders.append(wm.outcome)
    if cfg.policy.kind != "cem":
        folders.append(cfg.policy.checkpoint or cfg.policy.kind)
    for folder in folders:
        assert (method.checkpoint_dir(models, folder) / "config.json").is_file(), folder


def test_the_rollout_computes_the_methods_epistemic_value_or_none():
    assert method.rollout_epistemic(resolve()) == "higher-kl"  # the default
    assert method.rollout_epistemic(resolve("outcome")) == "lower-kl"
    assert method.rollout_epistemic(resolve("outcome-extrinsic")) is None  # nothing to roll
    # without an outcome model the rollout answers the extrinsic term: it still runs
    assert method.rollout_epistemic(resolve("only-extrinsic")) == "lower-kl"
