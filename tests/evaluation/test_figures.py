"""The evaluation's figures: written from results with the paper's reference curves,
on the default install."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from rvojax.evaluation.figures import plot_metrics, write_figures
from rvojax.evaluation.protocol import SettingResult

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def result(
    policy: str, scenario: str, robots: int, trajectory=None, conditions="physical"
) -> SettingResult:
    return SettingResult(
        policy=policy,
        conditions=conditions,
        scenario=scenario,
        robots=robots,
        episodes=2,
        success_rate=0.5,
        travel_time_mean=80.0,
        travel_time_std=2.0,
        avg_speed_mean=1.0,
        avg_speed_std=0.1,
        collisions=1,
        timeouts=0,
        action_cost_ms=0.01,
        seed=0,
        max_steps=300,
        mean_length=80.0,
        max_length=90,
        rollout_s=1.0,
        compile_s=1.0,
        cost_compile_s=0.1,
        robot_steps_per_s=1e4,
        arrived_fraction=0.75,
        avg_speed_success_mean=1.1,
        team_speed_mean=0.8,
        team_speed_std=0.1,
        trajectory=trajectory,
    )


def trajectory(n: int = 3) -> dict[str, np.ndarray]:
    start = np.stack([np.zeros(n), np.arange(n, dtype=float)], -1)
    positions = start[None] + np.linspace(0, 4, 41)[:, None, None] * np.array([1.0, 0.0])
    return dict(
        positions=positions,
        goal=start + np.array([4.0, 0.0]),
        radius=np.full(n, 0.2),
        active=np.ones(n, bool),
        segments=np.zeros((0, 2, 2)),
        arrived=np.ones(n, bool),
        collided=np.zeros(n, bool),
        arrival_step=np.full(n, 40),
        success=np.array(True),
        length=np.array(40),
    )


def test_write_figures_draws_metrics_and_each_policys_trajectories(tmp_path):
    results = [
        result("orca", "circle", 3, trajectory()),
        result("orca", "random", 3, trajectory()),
        result("orca", "circle", 6),
        result("runs/x/best", "circle", 3, trajectory()),
        result("runs/x/best", "circle", 6, trajectory()),  # not the plotted robot number
    ]
    written = write_figures(results, tmp_path, plot_robots=3)
    names = [p.name for p in written]
    assert names == ["metrics.png", "trajectories_orca.png", "trajectories_x-best.png"]
    for path in written:
        blob = path.read_bytes()
        assert blob.startswith(PNG_MAGIC) and len(blob) > 10_000


def test_metrics_figure_carries_the_papers_reference_curves():
    fig = plot_metrics([result("orca", "circle", 6).to_json()])
    labels = {t.get_text() for t in fig.legends[0].get_texts()}
    assert labels == {"orca", "RL-RVO (paper)", "NH-ORCA (paper)"}
    speed_axis = fig.axes[2]  # the paper's (team) speed, not the per-robot one
    assert [float(y) for y in speed_axis.lines[0].get_ydata()] == [0.8]
    plt.close(fig)


def test_both_conditions_are_labelled_and_drawn_apart(tmp_path):
    results = [
        result("orca", "circle", 6, trajectory(), conditions=c) for c in ("physical", "authors")
    ]
    fig = plot_metrics([r.to_json() for r in results])
    labels = {t.get_text() for t in fig.legends[0].get_texts()}
    assert {"orca (physical)", "orca (authors)"} <= labels
    physical, authors = fig.axes[0].lines[:2]  # one colour per method, authors' dashed
    assert tuple(physical.get_color()) == tuple(authors.get_color())
    assert (physical.get_linestyle(), authors.get_linestyle()) == ("-", "--")
    plt.close(fig)
    names = [p.name for p in write_figures(results, tmp_path, 6)]
    assert names == ["metrics.png", "trajectories_orca.png", "trajectories_orca-authors.png"]


def test_matplotlib_is_a_core_dependency():
    """The README's ``pip install -e .`` must draw eval.py's default figures."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    names = [d.split(">")[0].split("=")[0].split("[")[0].strip() for d in project["dependencies"]]
    assert "matplotlib" in names
    assert "matplotlib" in sys.modules  # importable where the package is
