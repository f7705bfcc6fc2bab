"""The import graph of the project (ARCHITECTURE.md): one way down, no circle, models off the wire.

Read from the source with ``ast``, every import counted, also those inside functions (a lazy
import hides an arrow from start-up time, not from the design).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Lowest first: a module may import its own layer and the layers before it, never one after it.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("base", ("aifnav", "aifnav.presets", "aifnav.protocol", "aifnav.atomic", "aifnav.episodes",
              "aifnav.paths", "aifnav.image", "aifnav.method", "aifnav.method_cli",
              "aifnav.proximity")),
    ("wire", ("aifnav.certs", "aifnav.sdnotify", "aifnav.transport", "aifnav.stack",
              "aifnav.router", "aifnav.client")),
    ("sim", ("aifnav.sim",)),
    ("data", ("aifnav.data", "aifnav.ros_msgs", "aifnav.rmw_zenoh", "aifnav.ros_graph",
              "aifnav.view")),
    ("models", ("aifnav.models",)),
    ("train", ("aifnav.train",)),
    ("eval", ("aifnav.eval",)),
    ("app", ("aifnav.demo", "aifnav.cli", "aifnav.doctor")),
    ("services", ("services",)),
]

# DESIGN §2: "Only services/ and aifnav/transport.py import zenoh."
ZENOH_UNDER_AIFNAV = {"aifnav.transport"}


def _modules() -> dict[str, Path]:
    mods = {}
    for base in ("aifnav", "services"):
        for path in (ROOT / base).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


MODULES = _modules()


def _imports(name: str) -> tuple[set[str], set[str]]:
    """(project modules, top-level external packages) that module ``name`` imports."""
    tree = ast.parse(MODULES[name].read_text())
    package = name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]
    inner, outer = set(), set()

    def add(target: str) -> None:
        if target in MODULES:
            inner.add(target)
        elif target.split(".")[0] not in ("aifnav", "services"):
            outer.add(target.split(".")[0])

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, *([base] if base else [])])
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                add(sub if sub in MODULES else base)
    inner.discard(name)
    return inner, outer


GRAPH = {name: _imports(name) for name in MODULES}


def _layer(name: str) -> int:
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    assert rank is not None, f"{name} is in no layer of LAYERS"
    return rank


def test_every_module_is_in_a_layer():
    for name in MODULES:
        _layer(name)


def test_no_import_runs_back_up():
    upward = []
    for name, (inner, _) in GRAPH.items():
        for target in inner:
            if _layer(target) > _layer(name):
                upward.append(f"{name} ({LAYERS[_layer(name)][0]}) imports {target} "
                              f"({LAYERS[_layer(target)][0]})")
    assert not upward, "\n".join(sorted(upward))


def test_nothing_under_aifnav_imports_a_service():
    """Eval nav and the demo drive running services through aifnav.client (wire layer), exactly
    as a user would (DESIGN §2: "nav (through the client)"), not through services/client."""
    found = {name: sorted(t for t in inner if t.startswith("services"))
             for name, (inner, _) in GRAPH.items() if name.startswith("aifnav")}
    assert not {k: v for k, v in found.items() if v}


def test_services_import_no_other_service():
    """A service is Zenoh wiring over aifnav: the policy service's CEM scores with
    aifnav.models.efe, not with the selector."""
    for name, (inner, _) in GRAPH.items():
        if name.startswith("services."):
            own = ".".join(name.split(".")[:2])
            others = {t for t in inner if t.startswith("services.")
                      and not t.startswith(own + ".") and t != own}
            assert not others, f"{name} imports {sorted(others)}"


def test_only_transport_imports_zenoh_under_aifnav():
    direct = {name for name, (_, outer) in GRAPH.items()
              if name.startswith("aifnav") and "zenoh" in outer}
    assert direct == ZENOH_UNDER_AIFNAV


def _closure(name: str) -> set[str]:
    seen, todo = set(), [name]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += GRAPH[m][0]
    return seen


def _defines_module(path: Path) -> bool:
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ClassDef):
            for base in node.bases:
                if ast.unparse(base) in ("nn.Module", "torch.nn.Module", "Module",
                                         "nn.Sequential"):
                    return True
    return False


NN_MODULES = sorted(name for name, path in MODULES.items() if _defines_module(path))


def test_the_nn_modules_are_found():
    assert "aifnav.models.worldmodel.mtrssm" in NN_MODULES
    assert "aifnav.models.policy.diffusion" in NN_MODULES
    assert all(name.startswith("aifnav.models.") for name in NN_MODULES), NN_MODULES


@pytest.mark.parametrize("name", NN_MODULES)
def test_no_nn_module_reaches_zenoh_or_argparse(name):
    """Not directly, nor through anything it imports: models run with no network and no CLI."""
    reached = {ext for m in _closure(name) for ext in GRAPH[m][1]}
    assert "zenoh" not in reached and "argparse" not in reached, (name, sorted(reached))


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n.startswith("aifnav.models")))
def test_models_are_pure(name):
    """aifnav/models/: torch and numpy, no zenoh, no argparse, however indirectly."""
    reached = {ext for m in _closure(name) for ext in GRAPH[m][1]}
    assert not reached & {"zenoh", "argparse"}, (name, sorted(reached))


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one node."""
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_import_cycle():
    """Every project import, module by module: no strongly connected component beyond one."""
    cycles = _cycles({name: inner for name, (inner, _) in GRAPH.items()})
    assert not cycles, cycles


def _unit(name: str) -> str:
    """The top-level unit a module belongs to: a package or module right under aifnav/
    (aifnav.data, aifnav.ros_msgs), or one service (services.client)."""
    return ".".join(name.split(".")[:2])


def test_no_import_cycle_between_units():
    """A circle through two units is a circle of the design even where no module imports itself
    back (aifnav.ros_msgs → aifnav.data.dataset while aifnav.data.bag → aifnav.ros_msgs)."""
    units: dict[str, set[str]] = {}
    for name, (inner, _) in GRAPH.items():
        units.setdefault(_unit(name), set()).update(_unit(t) for t in inner)
    for unit, targets in units.items():
        targets.discard(unit)
    cycles = _cycles(units)
    assert not cycles, cycles
