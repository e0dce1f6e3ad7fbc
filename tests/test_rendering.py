"""Figures: metric curves and trajectory plots are written as valid PNGs from plain
arrays and JSON-style records, and the helpers behave at the edges."""

from __future__ import annotations

import math
import struct

import matplotlib.pyplot as plt
import numpy as np
import pytest

from rvojax import rendering

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    """``(width, height)`` in pixels, read from the IHDR chunk of a PNG file."""
    blob = path.read_bytes()
    assert blob.startswith(PNG_MAGIC) and blob[12:16] == b"IHDR"
    return struct.unpack(">II", blob[16:24])


def fake_results() -> list[dict]:
    rows = []
    for policy, offset in (("orca", 0.0), ("default", 0.05)):
        for scenario in ("circle", "random"):
            for n in (6, 10, 14, 16, 20):
                rows.append(
                    dict(
                        policy=policy,
                        scenario=scenario,
                        robots=n,
                        success_rate=1.0 - n / 40 + offset,
                        # No successful episode: travel time undefined (None in JSON).
                        travel_time_mean=None if n == 20 and policy == "orca" else 60 + 3 * n,
                        travel_time_std=None if n == 20 and policy == "orca" else 5.0,
                        avg_speed_mean=1.2 - n / 50,
                        avg_speed_std=0.05,
                    )
                )
    return rows


def test_plot_metrics_writes_png(tmp_path):
    path = rendering.plot_metrics(fake_results(), tmp_path / "sub" / "metrics.png")
    assert path == tmp_path / "sub" / "metrics.png"
    width, height = png_size(path)
    assert width > 1000 and height > 600  # two scenario rows, three metric columns
    # Without a path the figure is returned (3 metrics x 2 scenarios + nothing else).
    fig = rendering.plot_metrics(fake_results()[:5])
    assert len(fig.axes) == 3
    assert {t.get_text() for t in fig.legends[0].get_texts()} == {"orca"}  # no references
    plt.close(fig)


def test_plot_metrics_reference_lines_from_results_json_form():
    """Reference numbers as ``results.json`` stores them (string robot numbers, ``null``
    for a missing std) draw like the in-memory table (integer keys, NaN)."""
    stored = {
        "RL-RVO": {
            "circle": {"6": [1.0, 78.29, 4.48, 1.09, 0.06], "8": [1.0, 83.75, None, 1.04, None]}
        }
    }
    memory = {
        "RL-RVO": {
            "circle": {6: (1.0, 78.29, 4.48, 1.09, 0.06), 8: (1.0, 83.75, math.nan, 1.04, math.nan)}
        }
    }
    drawn = []
    for paper in (stored, memory):
        fig = rendering.plot_metrics(fake_results()[:5], paper=paper)
        travel = fig.axes[1]
        (line,) = [x for x in travel.lines if x.get_label() == "RL-RVO (paper)"]
        drawn.append((list(line.get_xdata()), list(line.get_ydata())))
        assert [int(t) for t in travel.get_xticks()] == [6, 8, 10, 14, 16, 20]
        plt.close(fig)
    # The stored numbers pass through unchanged (no arithmetic): exact.
    assert drawn[0] == drawn[1] == ([6, 8], [78.29, 83.75])


def circle_episode(n: int = 6, steps: int = 40):
    """Robots on a 4 m circle driving straight to the antipodes at 1.5 m/s (they pass
    through the centre; fine for a drawing)."""
    angle = 2 * math.pi * np.arange(n) / n
    start = 4.0 * np.stack([np.cos(angle), np.sin(angle)], -1)
    goal = -start
    frac = np.clip(np.arange(steps + 1) * 0.15 / 8.0, 0.0, 1.0)[:, None, None]
    positions = start[None] + frac * (goal - start)[None]
    return positions, goal


def test_plot_trajectories_on_given_axes_and_to_file(tmp_path):
    positions, goal = circle_episode()
    fig, ax = plt.subplots()
    out = rendering.plot_trajectories(
        positions,
        goal,
        collided=np.array([True, False, False, False, False, False]),
        arrival_step=np.array([0, 30, 30, 30, 30, 30]),
        segments=np.array([[[-5.0, 5.0], [5.0, 5.0]]]),
        title="test",
        ax=ax,
    )
    assert out is ax and ax.get_title() == "test"
    assert ax.get_aspect() == 1.0
    lo, hi = ax.get_ylim()
    assert lo < -4.0 and hi > 5.0  # robots and the wall are in view
    plt.close(fig)
    path = rendering.plot_trajectories(positions, goal, path=tmp_path / "t.png")
    assert png_size(path)[0] > 300


def test_plot_trajectory_panels_and_titles(tmp_path):
    positions, goal = circle_episode(n=4)
    base = dict(
        positions=positions,
        goal=goal,
        radius=np.full(4, 0.2),
        active=np.array([True, True, True, False]),  # an inactive slot is not drawn
        segments=np.zeros((0, 2, 2)),
        arrived=np.array([True, True, True, False]),
        collided=np.zeros(4, bool),
        arrival_step=np.array([30, 31, 32, 0]),
        success=np.array(True),
        length=np.array(32),
    )
    crash = {**base, "success": np.array(False), "collided": np.array([1, 1, 0, 0], bool)}
    late = {**base, "success": np.array(False), "arrived": np.array([1, 0, 0, 0], bool)}
    assert rendering.trajectory_title("circle", base) == "circle, 3 robots: success in 32 steps"
    assert rendering.trajectory_title("x", crash) == "x, 3 robots: collision at step 32"
    assert rendering.trajectory_title("x", late) == "x, 3 robots: timeout, 1/3 arrived"
    path = rendering.plot_trajectory_panels(
        [("circle", base), ("random", crash), ("corridor", late)],
        tmp_path / "panels.png",
        policy="orca",
    )
    width, height = png_size(path)
    assert width > 2 * height  # three panels side by side


@pytest.mark.parametrize("n", [1, 6, 14, 20, 33])
def test_robot_colors_are_distinct(n):
    colors = rendering.robot_colors(n)
    assert colors.shape == (n, 4)
    assert len({tuple(np.round(c, 4)) for c in colors}) == n


def training_log() -> list[dict]:
    records = []
    for it in range(1, 301):
        records.append({"iteration": it, "wall_s": 2.0 * it, "mean_reward": -1.0})
        if it % 100 == 0:
            records.append(
                {
                    "iteration": it,
                    "wall_s": 2.0 * it + 1.0,
                    "validation": {
                        "10": {"success_rate": it / 300},
                        "20": {"success_rate": None if it == 100 else it / 600},
                    },
                }
            )
    return records


def test_validation_curve_extracts_points_in_order():
    curve = rendering.validation_curve(training_log())
    assert [p["iteration"] for p in curve] == [100, 200, 300]
    assert curve[-1]["wall_s"] == 601.0
    assert curve[2]["robots"] == {10: 1.0, 20: 0.5}
    assert math.isnan(curve[0]["robots"][20])  # no episode finished: undefined, not 0


def test_training_curve_of_a_selection_run_breaks_between_learners():
    """Candidates 0, 1 and 2 validated in turn, then candidate 1 continued: each robot
    number's line is drawn in four pieces, none spanning two learners."""
    records = []
    for index, (it, learner) in enumerate([(1, 0), (2, 0), (3, 1), (4, 1), (5, 2), (6, 1)]):
        records.append(
            {
                "iteration": it,
                "wall_s": 60.0 * it,
                "candidate": learner,
                "validation": {"10": {"success_rate": 0.1 * index}},
            }
        )
    records.insert(5, {"iteration": 5, "wall_s": 300.0, "selection": {"chosen": 1}})
    curve = rendering.validation_curve(records)
    assert [p["candidate"] for p in curve] == [0, 0, 1, 1, 2, 1]
    assert rendering.validation_curve(training_log())[0]["candidate"] == 0
    fig = rendering.plot_training_curve(records)
    lines = [line for line in fig.axes[0].lines if line.get_marker() == "o"]  # not the rules
    pieces = sorted(tuple(np.round(line.get_xdata(), 6)) for line in lines)
    assert pieces == [(1.0, 2.0), (3.0, 4.0), (5.0,), (6.0,)]
    labels = [t.get_text().strip() for t in fig.axes[0].texts]
    assert labels == ["candidate 1", "candidate 2", "candidate 3", "candidate 2"]


def test_plot_training_curve_writes_png(tmp_path):
    path = rendering.plot_training_curve(training_log(), tmp_path / "curve.png", {10: 0.99})
    width, height = png_size(path)
    assert width > 300 and height > 200


def test_plot_training_curve_rejects_log_without_validation():
    with pytest.raises(ValueError, match="no validation"):
        rendering.plot_training_curve([{"iteration": 1, "wall_s": 1.0}])
