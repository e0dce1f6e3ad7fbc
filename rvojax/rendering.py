"""Figures: metric curves versus robot number, episode trajectories, training curves.

Matplotlib (a core dependency) with the non-interactive Agg backend, so figures render on
headless machines. Every function takes plain arrays or JSON-style records (such as those
``results.json`` of :mod:`rvojax.evaluation` holds) and nothing of the evaluation itself,
so figures can be redrawn from ``results.json`` alone::

    from rvojax import rendering
    data = json.load(open("eval_out/orca/results.json"))
    rendering.plot_metrics(data["results"], "m.png", paper=data["paper"])

Units: positions in metres, speeds in m/s, travel times in steps of 0.1 s.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

PathLike = str | os.PathLike

# The paper's reference curves, drawn in neutral tones so our policies stand out.
_PAPER_STYLE = {
    "RL-RVO": dict(color="0.25", linestyle="--", marker="s"),
    "NH-ORCA": dict(color="0.6", linestyle=":", marker="^"),
}
_METRICS = (
    ("success_rate", None, "success rate"),
    ("travel_time_mean", "travel_time_std", "travel time (steps)"),
    ("avg_speed_mean", "avg_speed_std", "average speed (m/s)"),
)


def robot_colors(n: int) -> np.ndarray:
    """``(n, 4)`` RGBA colours, distinct per robot (tab10/tab20, then a hue wheel)."""
    if n <= 10:
        return plt.get_cmap("tab10")(np.arange(n))
    if n <= 20:
        # tab20 interleaves dark/light pairs; take darks first so neighbours differ most.
        order = np.concatenate([np.arange(0, 20, 2), np.arange(1, 20, 2)])[:n]
        return plt.get_cmap("tab20")(order)
    return plt.get_cmap("hsv")(np.linspace(0.0, 1.0, n, endpoint=False))


def _finite(x: Any) -> float:
    return math.nan if x is None else float(x)


PaperTable = Mapping[str, Mapping[str, Mapping[Any, Sequence[float | None]]]]


def _paper_rows(paper: PaperTable | None) -> dict[str, dict[str, dict[int, list[float]]]]:
    """``paper`` with integer robot numbers and ``None`` as NaN, so the in-memory table
    and its ``results.json`` copy (string keys, ``null``) draw the same."""
    return {
        method: {
            scenario: {int(n): [_finite(v) for v in row] for n, row in rows.items()}
            for scenario, rows in scenarios.items()
        }
        for method, scenarios in (paper or {}).items()
    }


def _plot_policy_metric(
    ax: Axes,
    results: Sequence[Mapping[str, Any]],
    policies: Sequence[str],
    scenario: str,
    key: str,
    std_key: str | None,
    colors: np.ndarray,
) -> None:
    """One line per policy of metric ``key`` over the robot numbers (std as a band)."""
    for p, policy in enumerate(policies):
        rs = sorted(
            (r for r in results if r["policy"] == policy and r["scenario"] == scenario),
            key=lambda r: r["robots"],
        )
        if not rs:
            continue
        x = np.array([r["robots"] for r in rs])
        y = np.array([_finite(r[key]) for r in rs])
        ax.plot(x, y, marker="o", color=colors[p], label=policy, linewidth=2)
        if std_key is not None:
            s = np.array([_finite(r[std_key]) for r in rs])
            ax.fill_between(x, y - s, y + s, color=colors[p], alpha=0.15, linewidth=0)


def _plot_paper_metric(
    ax: Axes,
    paper: Mapping[str, Mapping[str, Mapping[int, Sequence[float]]]],
    scenario: str,
    col: int,
) -> None:
    """The paper's methods as grey reference lines (column ``col`` of the metrics)."""
    for method, table in paper.items():
        ref = table.get(scenario, {})
        if not ref:
            continue
        xs = sorted(ref)
        ys = [ref[n][[0, 1, 3][col]] for n in xs]
        ax.plot(
            xs,
            ys,
            label=f"{method} (paper)",
            markersize=4,
            **_PAPER_STYLE.get(method, dict(color="0.5", linestyle="--", marker="x")),
        )


def _figure_legend(fig: Figure, axes: np.ndarray) -> None:
    """One legend below the panels, one entry per label across all of them."""
    handles: dict[str, Any] = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="lower center",
        ncol=min(len(handles), 6),
        frameon=False,
    )


def plot_metrics(
    results: Sequence[Mapping[str, Any]],
    path: PathLike | None = None,
    paper: PaperTable | None = None,
    dpi: int = 120,
) -> Figure | Path:
    """Success rate, travel time and average speed versus robot number.

    One row per scenario, one column per metric, one line per policy (std as a shaded
    band, like the paper's Fig. 7), with reference methods (the paper's RL-RVO and
    NH-ORCA) as grey lines where they report the scenario.

    Args:
      results: records with ``policy``, ``scenario``, ``robots`` and ``success_rate``,
        ``travel_time_mean`` / ``_std``, ``avg_speed_mean`` / ``_std`` (``None`` where
        undefined).
      path: PNG file to write; ``None`` returns the figure instead.
      paper: ``{method: {scenario: {robots: (success, tt, tt_std, speed, speed_std)}}}``
        reference numbers (robot numbers may be strings and values ``None``, as in
        ``results.json``'s ``paper``); default: no reference lines.
        :func:`rvojax.evaluation.figures.plot_metrics` passes the paper's.
      dpi: resolution of the PNG.

    Returns:
      The written path, or the figure when ``path`` is None.
    """
    paper_rows = _paper_rows(paper)
    policies = list(dict.fromkeys(r["policy"] for r in results))
    scenarios = list(dict.fromkeys(r["scenario"] for r in results))
    fig, axes = plt.subplots(
        len(scenarios), 3, figsize=(13, 3.4 * len(scenarios) + 0.6), squeeze=False
    )
    colors = plt.get_cmap("tab10")(np.arange(max(len(policies), 1)) % 10)
    for row, scenario in enumerate(scenarios):
        xs_all = {r["robots"] for r in results if r["scenario"] == scenario}
        for table in paper_rows.values():
            xs_all |= set(table.get(scenario, {}))
        for col, (key, std_key, label) in enumerate(_METRICS):
            ax = axes[row, col]
            _plot_policy_metric(ax, results, policies, scenario, key, std_key, colors)
            _plot_paper_metric(ax, paper_rows, scenario, col)
            if key == "success_rate":
                ax.set_ylim(-0.03, 1.03)
            ax.set_title(f"{scenario}: {label}", fontsize=10)
            ax.set_xlabel("robots")
            ax.set_xticks(sorted(xs_all))
            ax.grid(True, alpha=0.3)
    _figure_legend(fig, axes)
    fig.tight_layout(rect=(0, 0.06 if len(scenarios) > 1 else 0.1, 1, 1))
    return _finish(fig, path, dpi)


def validation_curve(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The validation points of a training metrics log (``metrics.jsonl`` records).

    Returns one ``{"iteration", "wall_s", "candidate", "robots": {n: success_rate}}``
    dict per validation, in log order (a resumed run's log continues the same iteration
    count; ``candidate`` is the learner validated, 0 in a run without selection).
    """
    curve = []
    for record in records:
        validation = record.get("validation")
        if not validation:
            continue
        curve.append(
            {
                "iteration": int(record["iteration"]),
                "wall_s": float(record["wall_s"]),
                "candidate": int(record.get("candidate", 0)),
                "robots": {int(n): _finite(v.get("success_rate")) for n, v in validation.items()},
            }
        )
    return curve


def plot_training_curve(
    records: Sequence[Mapping[str, Any]],
    path: PathLike | None = None,
    targets: Mapping[int, float] | None = None,
    dpi: int = 120,
) -> Figure | Path:
    """Validation success rate versus wall-clock minutes, one line per robot number.

    In a run with candidate selection the line breaks wherever the validated learner
    changes (a grey rule marks each change, labelled with the learner that follows), so
    no segment joins one candidate's score to another's.

    Args:
      records: the JSON records of a run's ``metrics.jsonl``.
      path: PNG file to write; ``None`` returns the figure instead.
      targets: ``{robots: success}`` horizontal reference lines (e.g. the paper's).
      dpi: resolution of the PNG.

    Raises:
      ValueError: the log holds no validation record.
    """
    curve = validation_curve(records)
    if not curve:
        raise ValueError("the metrics log holds no validation record")
    minutes = np.array([point["wall_s"] / 60.0 for point in curve])
    robot_numbers = sorted({n for point in curve for n in point["robots"]})
    colors = plt.get_cmap("tab10")(np.arange(len(robot_numbers)))
    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    learners = [point["candidate"] for point in curve]
    starts = [0] + [i for i in range(1, len(curve)) if learners[i] != learners[i - 1]]
    spans = list(zip(starts, [*starts[1:], len(curve)], strict=True))
    for color, n in zip(colors, robot_numbers, strict=True):
        success = np.array([point["robots"].get(n, math.nan) for point in curve])
        for index, (lo, hi) in enumerate(spans):
            ax.plot(
                minutes[lo:hi],
                success[lo:hi],
                marker="o",
                markersize=3,
                color=color,
                label=f"{n} robots" if index == 0 else None,
            )
        if targets and n in targets:
            ax.axhline(targets[n], color=color, linestyle=":", linewidth=1)
    if len(spans) > 1:
        for lo, _ in spans:
            # Between the last validation of one learner and the first of the next.
            x = minutes[lo] if lo == 0 else 0.5 * (minutes[lo - 1] + minutes[lo])
            if lo:
                ax.axvline(x, color="0.6", linewidth=0.8)
            ax.text(x, 1.09, f" candidate {learners[lo] + 1}", fontsize=7, va="top", color="0.4")
    ax.set_xlabel("wall time (min)")
    ax.set_ylabel("validation success rate")
    # Room above the curves for the candidates' labels.
    ax.set_ylim(-0.02, 1.1 if len(spans) > 1 else 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return _finish(fig, path, dpi)


def _draw_robot(
    ax: Axes,
    track: np.ndarray,
    goal: np.ndarray,
    radius: float,
    color: np.ndarray,
    collided: bool,
    marker_every: int,
) -> None:
    """One robot of :func:`plot_trajectories`: its ``(T, 2)`` path fading in, time dots,
    start and final body discs, goal star and (if it collided) a red cross."""
    if len(track) > 1:
        seg = np.stack([track[:-1], track[1:]], axis=1)
        fade = np.linspace(0.25, 1.0, len(seg))
        rgba = np.tile(color, (len(seg), 1))
        rgba[:, 3] = fade
        ax.add_collection(LineCollection(seg, colors=rgba, linewidths=1.8, zorder=2))
    if marker_every > 0 and len(track) > marker_every:
        dots = track[marker_every::marker_every]
        ax.plot(dots[:, 0], dots[:, 1], ".", color=color, markersize=3, zorder=3)
    ax.add_patch(Circle(track[0], radius, fill=False, edgecolor=color, linewidth=1.2, zorder=3))
    ax.add_patch(
        Circle(
            track[-1], radius, facecolor=color, edgecolor="k", linewidth=0.6, alpha=0.9, zorder=4
        )
    )
    ax.plot(
        *goal,
        marker="*",
        color=color,
        markersize=11,
        markeredgecolor="k",
        markeredgewidth=0.5,
        zorder=5,
    )
    if collided:
        ax.plot(*track[-1], marker="x", color="red", markersize=10, markeredgewidth=2.5, zorder=6)


def plot_trajectories(
    positions: np.ndarray,
    goal: np.ndarray,
    *,
    radius: np.ndarray | float = 0.2,
    active: np.ndarray | None = None,
    segments: np.ndarray | None = None,
    collided: np.ndarray | None = None,
    arrival_step: np.ndarray | None = None,
    marker_every: int = 10,
    title: str | None = None,
    ax: Axes | None = None,
    path: PathLike | None = None,
    dpi: int = 120,
) -> Axes | Path:
    """Robot paths of one episode, like the paper's Fig. 6.

    Each robot's path in its own colour, fading from light (start) to full colour
    (end), with a dot every ``marker_every`` steps (dense dots = slow), its start drawn as
    a hollow body disc, its goal as a star and its final pose as a filled disc; robots
    that collided end in a red cross. Walls are thick black lines.

    Args:
      positions: ``(T + 1, N, 2)`` positions (m), row 0 the start.
      goal: ``(N, 2)`` goals (m).
      radius: body radii, scalar or ``(N,)`` (m).
      active: ``(N,)`` robot slots to draw (default all).
      segments: ``(S, 2, 2)`` walls (m).
      collided: ``(N,)`` robots that collided.
      arrival_step: ``(N,)`` step of arrival (0: never); the path is cut there.
      marker_every: steps between time dots (0: none).
      title: axes title.
      ax: axes to draw on (a new figure otherwise).
      path: PNG to write (only when ``ax`` is None).
      dpi: resolution of the PNG.

    Returns:
      The axes, or the written path when ``path`` is given.
    """
    positions = np.asarray(positions, np.float64)
    goal = np.asarray(goal, np.float64)
    n = positions.shape[1]
    radius = np.broadcast_to(np.asarray(radius, np.float64), (n,))
    active = np.ones(n, bool) if active is None else np.asarray(active, bool)
    collided = np.zeros(n, bool) if collided is None else np.asarray(collided, bool)
    own_figure = ax is None
    if own_figure:
        fig, ax = plt.subplots(figsize=(6, 6))
    index = np.flatnonzero(active)
    colors = robot_colors(len(index))
    points = [goal[index]]
    for c, i in zip(colors, index, strict=True):
        end = positions.shape[0]
        if arrival_step is not None and arrival_step[i] > 0:
            end = int(arrival_step[i]) + 1
        track = positions[:end, i]
        points.append(track)
        _draw_robot(ax, track, goal[i], radius[i], c, bool(collided[i]), marker_every)
    if segments is not None and len(segments):
        for a, b in np.asarray(segments, np.float64):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.1", linewidth=4, zorder=1)
            points.append(np.stack([a, b]))
    allp = np.concatenate(points)
    lo, hi = allp.min(0) - 0.8, allp.max(0) + 0.8
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_axisbelow(True)  # grid under the walls and paths
    ax.grid(True, alpha=0.25)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title, fontsize=10)
    if own_figure:
        fig.tight_layout()
        if path is not None:
            return _finish(fig, path, dpi)
    return ax


def trajectory_title(scenario: str, trajectory: Mapping[str, Any]) -> str:
    """``"circle, 10 robots: success, 92 steps"`` for a trajectory record."""
    n = int(np.sum(trajectory["active"]))
    if bool(trajectory["success"]):
        outcome = f"success in {int(np.max(trajectory['arrival_step']))} steps"
    elif np.any(trajectory["collided"]):
        outcome = f"collision at step {int(trajectory['length'])}"
    else:
        arrived = int(np.sum(trajectory["arrived"]))
        outcome = f"timeout, {arrived}/{n} arrived"
    return f"{scenario}, {n} robots: {outcome}"


def plot_trajectory_panels(
    panels: Sequence[tuple[str, Mapping[str, Any]]],
    path: PathLike | None = None,
    policy: str | None = None,
    dpi: int = 120,
) -> Figure | Path:
    """One trajectory plot per scenario side by side.

    Args:
      panels: ``(scenario, trajectory)`` pairs; a trajectory is the dict kept by
        :class:`rvojax.evaluation.SettingResult` (``positions``, ``goal``, ``radius``,
        ``active``, ``segments``, ``collided``, ``arrival_step``, ``arrived``,
        ``success``, ``length``).
      path: PNG to write; ``None`` returns the figure.
      policy: policy name for the figure title.
      dpi: resolution of the PNG.
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 5.4), squeeze=False)
    for ax, (scenario, t) in zip(axes[0], panels, strict=True):
        plot_trajectories(
            t["positions"],
            t["goal"],
            radius=t["radius"],
            active=t["active"],
            segments=t.get("segments"),
            collided=t.get("collided"),
            arrival_step=t.get("arrival_step"),
            title=trajectory_title(scenario, t),
            ax=ax,
        )
    if policy:
        fig.suptitle(f"policy {policy}: episode 0", fontsize=12)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.legend(
        handles=marker_legend(),
        loc="lower center",
        bbox_to_anchor=(0.5, 0.005),
        ncol=5,
        frameon=False,
        fontsize=9,
    )
    return _finish(fig, path, dpi)


def marker_legend(marker_every: int = 10, dt: float = 0.1) -> list[Line2D]:
    """Legend entries explaining the trajectory markers (in neutral grey)."""
    grey = "0.35"

    def entry(label: str, **style: Any) -> Line2D:
        return Line2D([], [], **{"linestyle": "", "color": grey, **style}, label=label)

    return [
        entry("start", marker="o", markerfacecolor="none", markeredgecolor=grey, markersize=9),
        entry("goal", marker="*", markeredgecolor="k", markersize=11),
        entry("final position", marker="o", markeredgecolor="k", markersize=9),
        entry(f"path, dot every {marker_every * dt:g} s", marker=".", linestyle="-"),
        entry("collision", marker="x", color="red", markeredgewidth=2.5, markersize=9),
    ]


def _finish(fig: Figure, path: PathLike | None, dpi: int) -> Figure | Path:
    if path is None:
        return fig
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
