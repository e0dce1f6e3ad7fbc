"""The evaluation package: public names, the ``-m`` entry point, and no import cycle
between it and the figures module."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import rvojax.evaluation

PACKAGE = Path(rvojax.evaluation.__file__).resolve().parents[1]  # rvojax/
REPO = PACKAGE.parent


def test_public_names_are_importable_from_the_package():
    for name in rvojax.evaluation.__all__:
        assert getattr(rvojax.evaluation, name) is not None, name
    for name in ("evaluate", "Evaluator", "EvaluationError", "resolve_policy", "main"):
        assert name in rvojax.evaluation.__all__
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("rvojax.evaluate")  # moved, no shim


def imports_of(path: Path) -> set[str]:
    """Every ``rvojax`` module a file imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("rvojax")}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("rvojax"):
            # ``from rvojax import rendering`` names a module, ``from rvojax.x import f`` not.
            for alias in node.names:
                candidate = f"{node.module}.{alias.name}"
                base = PACKAGE.parent / candidate.replace(".", "/")
                is_module = base.with_suffix(".py").exists() or (base / "__init__.py").exists()
                found.add(candidate if is_module else node.module)
    return found


def module_graph() -> dict[str, set[str]]:
    graph = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        graph[name] = imports_of(path)
    return graph


def test_rendering_and_evaluation_import_no_cycle():
    graph = module_graph()
    assert not {m for m in graph["rvojax.rendering"] if m.startswith("rvojax.")}
    # No evaluation module reaches itself again through its imports (the package
    # __init__ re-exports its modules, so the package itself is left out).
    ours = [m for m in graph if m.startswith("rvojax.evaluation.")]
    for start in ours:
        seen, stack = set(), [m for m in graph[start] if m != "rvojax.evaluation"]
        while stack:
            module = stack.pop()
            assert module != start, f"import cycle through {start}"
            if module in seen or module not in graph:
                continue
            seen.add(module)
            stack += [m for m in graph[module] if m != "rvojax.evaluation"]


def test_python_dash_m_runs_the_same_command_line():
    proc = subprocess.run(
        [sys.executable, "-m", "rvojax.evaluation", "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    for flag in ("--policy", "--scenarios", "--robots", "--episodes", "--seed", "--out"):
        assert flag in proc.stdout
    for flag in ("--json", "--no-figures", "--max-steps", "--plot-robots", "--no-cache"):
        assert flag in proc.stdout
    for flag in ("--workers", "--cache-dir", "--share-shapes", "--no-progress"):
        assert flag in proc.stdout
