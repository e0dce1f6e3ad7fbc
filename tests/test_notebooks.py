"""The notebooks run top to bottom (code cells executed in order, figures off-screen)."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


def code_cells(path: Path) -> list[str]:
    notebook = json.loads(path.read_text())
    return ["".join(cell["source"]) for cell in notebook["cells"] if cell["cell_type"] == "code"]


def test_there_are_notebooks():
    assert NOTEBOOKS, "notebooks/ holds no .ipynb"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path: Path, monkeypatch: pytest.MonkeyPatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "show", lambda *a, **k: None)
    namespace: dict = {"__name__": "__notebook__"}
    for index, source in enumerate(code_cells(path)):
        try:
            exec(compile(source, f"{path.name}[cell {index}]", "exec"), namespace)
        except Exception as error:  # pragma: no cover - the message names the cell
            raise AssertionError(f"{path.name} code cell {index} failed: {error!r}") from error
    plt.close("all")
    if path.name == "quickstart.ipynb":
        results = namespace["results"]
        assert [r.policy for r in results] == ["default", "orca"]
        assert all(0.0 <= r.success_rate <= 1.0 for r in results)
        # The shipped policy navigates: most 10-robot circle episodes succeed.
        assert results[0].success_rate >= 0.8
