"""The package's shape: imports flow one way through the layers (core math <- simulator <-
learning <- tools), no import cycles, and every public name stays importable."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

import rvojax

PACKAGE = Path(rvojax.__file__).parent

# Lower layers never import higher ones. A new module must be placed here.
LAYERS = {
    "rvojax.validation": 0,
    "rvojax.rules": 0,
    "rvojax.serialization": 0,
    "rvojax.geometry": 0,
    "rvojax.runtime": 0,
    "rvojax.kinematics": 1,
    "rvojax.observation": 1,
    "rvojax.reward": 1,
    "rvojax.scenarios": 1,
    "rvojax.env": 2,
    "rvojax.controller": 3,
    "rvojax.rollout": 3,
    "rvojax.baselines": 3,
    "rvojax.networks": 4,
    "rvojax.ppo": 4,
    "rvojax.config": 4,
    "rvojax.policy": 5,
    "rvojax.parallel": 5,
    "rvojax.rendering": 5,
    "rvojax.figures": 5,
    "rvojax.training": 6,
    "rvojax.evaluation": 6,
    "rvojax.export": 6,
    "rvojax.demo": 6,
    "rvojax.torch_import": 6,
}
# Packages of one layer that must not depend on each other.
SIBLINGS = [("rvojax.training", "rvojax.evaluation")]


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """rvojax modules ``path`` imports anywhere (also inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            # `from rvojax import geometry` names a module too.
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return {name for name in found if name.split(".")[0] == "rvojax"}


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {
        name: {m for m in _imports(path) if m in modules and m != name and m != "rvojax"}
        for name, path in modules.items()
    }


def _layer(module: str) -> int | None:
    best = None
    for prefix, layer in LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            best = layer
    return best


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in _graph() if m != "rvojax" and _layer(m) is None)
    assert not unplaced, f"place these modules in LAYERS: {unplaced}"


def test_imports_point_down_the_layers():
    upward = [
        (module, target)
        for module, targets in _graph().items()
        if module != "rvojax"
        for target in targets
        if None not in (_layer(target), _layer(module)) and _layer(target) > _layer(module)
    ]
    assert not upward, f"imports of a higher layer: {upward}"


def test_sibling_packages_are_independent():
    graph = _graph()
    crossing = [
        (module, target)
        for a, b in SIBLINGS
        for module, targets in graph.items()
        for target in targets
        for x, y in ((a, b), (b, a))
        if (module == x or module.startswith(x + ".")) and (target == y or target.startswith(y))
    ]
    assert not crossing, crossing


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                cycles.append([*path[path.index(target) :], target])
            elif target not in state:
                visit(target, [*path, target])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, cycles


def test_the_architecture_check_finds_a_cycle_and_an_upward_import(tmp_path, monkeypatch):
    """The checks above can fail: a fake package with an upward import and a cycle."""
    fake = tmp_path / "rvojax"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "geometry.py").write_text("from rvojax.env import x\n")
    (fake / "env.py").write_text("import rvojax.geometry\n")
    monkeypatch.setitem(globals(), "PACKAGE", fake)
    with pytest.raises(AssertionError, match="higher layer"):
        test_imports_point_down_the_layers()
    with pytest.raises(AssertionError):
        test_no_import_cycles()


@pytest.mark.parametrize("name", sorted(rvojax.__all__))
def test_every_public_name_imports(name):
    assert getattr(rvojax, name) is not None
    namespace: dict = {}
    exec(f"from rvojax import {name}", namespace)
    assert namespace[name] is getattr(rvojax, name)


@pytest.mark.parametrize(
    "module, names",
    [
        ("rvojax.policy", ["Policy", "load_policy", "make_inference_fn", "save_policy"]),
        ("rvojax.training", ["train", "TrainResult", "TrainingDiverged", "main"]),
        ("rvojax.evaluation", ["evaluate", "Evaluator", "EvaluationError", "main"]),
    ],
)
def test_package_entry_points(module, names):
    loaded = importlib.import_module(module)
    missing = [n for n in names if not hasattr(loaded, n)]
    assert not missing, f"{module} lacks {missing}"


def test_the_lock_file_pins_every_dependency():
    """``requirements-lock.txt`` pins (``==``) every dependency pyproject.toml names, core
    and test extra, so the README's exact-reproduction command installs all of them."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    root = PACKAGE.parent
    project = tomllib.loads((root / "pyproject.toml").read_text())["project"]
    wanted = project["dependencies"] + project["optional-dependencies"]["test"]
    name = lambda spec: re.split(r"[<>=!~\[ ;]", spec, maxsplit=1)[0].lower().replace("_", "-")
    pinned = {}
    for line in (root / "requirements-lock.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            package, _, version = line.partition("==")
            assert version, f"not pinned: {line!r}"
            pinned[package.lower()] = version
    missing = sorted({name(spec) for spec in wanted} - set(pinned))
    assert not missing, f"requirements-lock.txt lacks {missing}"
