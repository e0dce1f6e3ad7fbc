"""Figures: metric curves versus robot number, episode trajectories, training curves,
and what the network sees: RVO/VO cones, the reward landscape, episode animations.

Matplotlib (a core dependency) with the non-interactive Agg backend, so figures render on
headless machines. Every function takes plain arrays or JSON-style records (such as those
``results.json`` of :mod:`rvojax.evaluation` holds) and nothing of the evaluation itself,
so figures can be redrawn from ``results.json`` alone::

    from rvojax import rendering
    data = json.load(open("eval_out/orca/results.json"))
    rendering.plot_metrics(data["results"], "m.png", paper=data["paper"])

The cone, reward and animation figures draw dicts of arrays that :mod:`rvojax.figures`
reads out of a live :class:`~rvojax.env.EnvState` with the simulator's own kernels.

Units: positions in metres, speeds in m/s, travel times in steps of 0.1 s.
"""

from __future__ import annotations

import math
import os
import warnings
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
from matplotlib.patches import Circle, FancyArrowPatch, Rectangle
from matplotlib.patheffects import Normal, Stroke
from matplotlib.ticker import FormatStrFormatter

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
    styles: Mapping[str, Mapping[str, Any]],
) -> None:
    """One line per policy of metric ``key`` over the robot numbers (std as a band);
    ``styles[policy]`` overrides the line's matplotlib style."""
    for p, policy in enumerate(policies):
        rs = sorted(
            (r for r in results if r["policy"] == policy and r["scenario"] == scenario),
            key=lambda r: r["robots"],
        )
        if not rs:
            continue
        x = np.array([r["robots"] for r in rs])
        y = np.array([_finite(r[key]) for r in rs])
        style = {"marker": "o", "color": colors[p], "linewidth": 2, **styles.get(policy, {})}
        ax.plot(x, y, label=policy, **style)
        if std_key is not None:
            s = np.array([_finite(r[std_key]) for r in rs])
            ax.fill_between(x, y - s, y + s, color=style["color"], alpha=0.15, linewidth=0)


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
    styles: Mapping[str, Mapping[str, Any]] | None = None,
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
      styles: ``{policy: matplotlib line style}`` overriding a policy's colour, line
        style or marker (e.g. one colour per method, dashed for a second condition).

    Returns:
      The written path, or the figure when ``path`` is None.
    """
    styles = styles or {}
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
            _plot_policy_metric(ax, results, policies, scenario, key, std_key, colors, styles)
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
    count; ``candidate`` is the learner validated, 0 in a run without selection). ``n``
    is the robot number (int), or the setting's label such as ``"random 20"`` (str) in
    a run validated in several scenarios; :func:`validation_settings` orders them.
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
                "robots": {
                    int(n) if n.isdigit() else n: _finite(v.get("success_rate"))
                    for n, v in validation.items()
                },
            }
        )
    return curve


def validation_settings(curve: Sequence[Mapping[str, Any]]) -> list[int | str]:
    """Every setting of a :func:`validation_curve`, by scenario then robot number."""

    def order(setting: int | str) -> tuple[str, int]:
        if isinstance(setting, int):
            return "", setting
        scenario, _, robots = setting.rpartition(" ")
        return scenario, int(robots)

    return sorted({n for point in curve for n in point["robots"]}, key=order)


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
    robot_numbers = validation_settings(curve)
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
    discs: np.ndarray | None = None,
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
    that collided end in a red cross. Walls are thick black lines, static discs grey
    hatched discs.

    Args:
      positions: ``(T + 1, N, 2)`` positions (m), row 0 the start.
      goal: ``(N, 2)`` goals (m).
      radius: body radii, scalar or ``(N,)`` (m).
      active: ``(N,)`` robot slots to draw (default all).
      segments: ``(S, 2, 2)`` walls (m).
      discs: ``(M, 3)`` static discs ``[x, y, radius]`` (m).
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
    points += _draw_obstacles(ax, segments, discs)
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


def _draw_obstacles(
    ax: Axes, segments: Any = None, discs: Any = None, zorder: int = 1
) -> list[np.ndarray]:
    """Walls ``(S, 2, 2)`` as thick black lines and static discs ``(M, 3)`` ``[x, y, r]``
    as grey hatched discs (None: none); returns the points to keep in view."""
    points = []
    for a, b in np.asarray([] if segments is None else segments, np.float64).reshape(-1, 2, 2):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="0.1", linewidth=4, zorder=zorder)
        points.append(np.stack([a, b]))
    for x, y, r in np.asarray([] if discs is None else discs, np.float64).reshape(-1, 3):
        ax.add_patch(
            Circle((x, y), r, facecolor="0.55", edgecolor="0.1", hatch="//", zorder=zorder)
        )
        points.append(np.array([[x - r, y - r], [x + r, y + r]]))
    return points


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
        ``active``, ``segments``, ``discs``, ``collided``, ``arrival_step``, ``arrived``,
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
            discs=t.get("discs"),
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


# --- What the network sees: RVO/VO cones, reward landscape, episode animation ----------
#
# The functions below draw dicts of plain arrays that :mod:`rvojax.figures` extracts from
# a live :class:`~rvojax.env.EnvState` (through the simulator's own observation and
# reward kernels), so nothing here recomputes a cone or a reward.

# Neighbour colours: tab10 without green and red, which mark the desired and commanded
# velocities, and without grey, which marks robots the ego does not observe.
_CONE_COLORS = plt.get_cmap("tab10")(np.array([0, 1, 4, 5, 6, 8, 9]))
_VELOCITY_STYLE = {
    "velocity": dict(color="k", marker="o", label="current velocity $v$"),
    "desired": dict(color="tab:green", marker="*", label="desired velocity $v_{des}$"),
    "command": dict(color="tab:red", marker="D", label="commanded velocity $v_{cmd}$"),
}


def cone_colors(candidates: Sequence[int] | np.ndarray) -> np.ndarray:
    """``(len(candidates), 4)`` RGBA colours of neighbours by candidate index (cycling
    through seven hues), so a neighbour has one colour in every figure of a scene."""
    return _CONE_COLORS[np.asarray(candidates, int) % len(_CONE_COLORS)]


def _ray_angle(v: np.ndarray) -> float:
    return math.atan2(float(v[1]), float(v[0]))


def cone_polygon(apex: np.ndarray, left: np.ndarray, right: np.ndarray, reach: float) -> np.ndarray:
    """``(P, 2)`` outline of the cone ``{apex + s u}`` between unit rays ``right`` and
    ``left`` (counter-clockwise from right to left, the side :func:`rvojax.geometry.in_cone`
    calls inside), cut at distance ``reach`` (m/s): apex, then an arc."""
    start = _ray_angle(right)
    sweep = (_ray_angle(left) - start) % (2.0 * math.pi)
    theta = start + np.linspace(0.0, sweep, 33)
    return np.concatenate([apex[None], apex + reach * np.stack([np.cos(theta), np.sin(theta)], -1)])


def draw_cones(
    ax: Axes,
    apex: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    colors: np.ndarray,
    reach: float,
    *,
    fill: bool = True,
    halo: bool = False,
    labels: Sequence[str] | None = None,
    ids: Sequence[int] | None = None,
    gid_prefix: str = "",
) -> None:
    """Velocity-space cones, one per row of ``apex``, ``left``, ``right`` (all ``(K, 2)``:
    apex in m/s, unit rays).

    Each cone is a Line2D through ``[apex + reach * left, apex, apex + reach * right]``
    (gid ``"<prefix>cone <id>"``), an apex marker whose data is the apex itself (gid
    ``"<prefix>apex <id>"``; ``id`` is ``ids[k]``, default ``k``), an optional
    translucent fill (or, with ``halo``, a white outline that keeps the rays readable on a
    heatmap) and an optional label on its bisector (placed within the current view
    limits: set them first). Tests read the drawn geometry back through the gids.
    """
    ids = range(len(apex)) if ids is None else ids
    for k in range(len(apex)):
        a, lo, ro = (np.asarray(x[k], np.float64) for x in (apex, left, right))
        if fill:
            poly = cone_polygon(a, lo, ro, reach)
            ax.fill(poly[:, 0], poly[:, 1], color=colors[k], alpha=0.16, linewidth=0, zorder=1)
        rays = np.stack([a + reach * lo, a, a + reach * ro])
        ax.plot(
            rays[:, 0],
            rays[:, 1],
            color=colors[k],
            linewidth=1.6,
            zorder=3,
            gid=f"{gid_prefix}cone {ids[k]}",
            path_effects=[Stroke(linewidth=3.4, foreground="w"), Normal()] if halo else None,
        )
        ax.plot(
            a[0],
            a[1],
            "o",
            color=colors[k],
            markeredgecolor="k",
            markersize=6,
            zorder=5,
            gid=f"{gid_prefix}apex {ids[k]}",
        )
        if labels is not None:
            ax.text(
                *_label_anchor(ax, a, lo, ro, 0.45 + 0.1 * (k % 3)),
                labels[k],
                fontsize=8,
                color=colors[k],
                fontweight="bold",
                ha="center",
                va="center",
                zorder=6,
                bbox=dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.75, lw=0),
            )


def _label_anchor(
    ax: Axes, apex: np.ndarray, left: np.ndarray, right: np.ndarray, fraction: float
) -> np.ndarray:
    """A point on the cone's bisector ``fraction`` of the way from the apex to the edge
    of the current view (so each label sits inside its own cone, in sight)."""
    bisector = left + right
    if float(np.hypot(*bisector)) < 1e-6:  # a half-plane: the interior is left of right
        bisector = np.array([-right[1], right[0]])
    bisector = bisector / np.hypot(*bisector)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    pad = 0.08 * (x1 - x0)
    lows, highs = np.array([x0 + pad, y0 + pad]), np.array([x1 - pad, y1 - pad])
    # Largest step along the bisector that stays in the padded view (per axis).
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.where(bisector > 0, (highs - apex) / bisector, (lows - apex) / bisector)
    room = float(np.nanmin(np.where(np.abs(bisector) > 1e-9, steps, np.inf)))
    return apex + max(room, 0.0) * fraction * bisector


def _velocity_markers(ax: Axes, data: Mapping[str, Any], arrows: bool = True) -> None:
    """The ego's current, desired and commanded velocities as points (and arrows from the
    origin) in a velocity-space axes."""
    for key, style in _VELOCITY_STYLE.items():
        v = np.asarray(data[key], np.float64)
        if arrows:
            ax.annotate(
                "",
                v,
                (0.0, 0.0),
                zorder=7,
                arrowprops=dict(
                    arrowstyle="-|>", color=style["color"], lw=1.6, shrinkA=0, shrinkB=0
                ),
            )
        ax.plot(
            *v,
            linestyle="",
            markersize=9 if style["marker"] == "*" else 6,
            markeredgecolor="k",
            markeredgewidth=0.6,
            zorder=8,
            gid=f"velocity {key}",
            **style,
        )


def _speed_limit(ax: Axes, max_speed: float) -> None:
    ax.add_patch(
        Circle(
            (0.0, 0.0),
            max_speed,
            fill=False,
            edgecolor="0.45",
            linestyle="--",
            linewidth=1.0,
            zorder=2,
            label=f"speed limit {max_speed:g} m/s",
        )
    )
    ax.axhline(0.0, color="0.8", linewidth=0.8, zorder=0)
    ax.axvline(0.0, color="0.8", linewidth=0.8, zorder=0)


def _observed(data: Mapping[str, Any]) -> np.ndarray:
    """Indices of the neighbour slots that hold a real neighbour."""
    return np.flatnonzero(np.asarray(data["mask"], bool))


def _arrow(ax: Axes, start: np.ndarray, vector: np.ndarray, color: Any, lw: float = 1.4) -> None:
    """An arrow from ``start`` along ``vector``, clipped to the axes like the data."""
    if float(np.hypot(*vector)) < 1e-6:
        return
    arrow = FancyArrowPatch(
        start, start + vector, arrowstyle="-|>", mutation_scale=11, color=color, lw=lw, zorder=7
    )
    ax.add_patch(arrow)


def _square_view(ax: Axes, points: list[np.ndarray], pad: float) -> None:
    """Equal-aspect limits: the bounding square of ``points``, ``pad`` m wider."""
    allp = np.concatenate(points)
    centre = 0.5 * (allp.min(0) + allp.max(0))
    half = 0.5 * float(np.max(allp.max(0) - allp.min(0))) + pad
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")


def _world_neighbour(
    ax: Axes, data: Mapping[str, Any], k: int, color: Any, ego_p: np.ndarray
) -> list[np.ndarray]:
    """Slot ``k``'s label, its disc inflated by ``R_c`` (dotted: the cone is tangent to
    it) and its cone rays drawn from the ego's centre; returns points to keep in view."""
    f = np.asarray(data["neighbours"][k], np.float64)
    kind, index = str(data["source_kind"][k]), int(data["source_index"][k])
    if kind == "segment":
        anchor = np.asarray(data["segments"], np.float64).reshape(-1, 2, 2)[index].mean(0)
        reach = float(np.max(np.hypot(*(data["segments"][index] - ego_p).T)))
    else:
        anchor = np.asarray(data["neighbour_position"][k], np.float64)
        inflated = float(data["neighbour_radius"][k]) + float(data["ego_radius"])
        ax.add_patch(
            Circle(
                anchor,
                inflated,
                fill=False,
                edgecolor=color,
                linestyle=":",
                linewidth=1.2,
                zorder=3,
            )
        )
        reach = float(np.hypot(*(anchor - ego_p))) + inflated
    for ray in (f[2:4], f[4:6]):
        ax.plot(
            *np.stack([ego_p, ego_p + reach * ray]).T,
            color=color,
            linewidth=0.9,
            alpha=0.7,
            zorder=2,
        )
    ax.annotate(
        _cone_label(data, k),
        anchor,
        xytext=(9, 9),
        textcoords="offset points",
        color=color,
        fontsize=9,
        fontweight="bold",
        zorder=9,
        bbox=dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.8, lw=0),
    )
    return [anchor[None] - 0.5, anchor[None] + 0.5]


def _draw_cone_world(ax: Axes, data: Mapping[str, Any], colors: np.ndarray) -> None:
    """World-frame panel of :func:`plot_rvo_cones`."""
    ego = int(data["ego"])
    ego_p = np.asarray(data["position"], np.float64)[ego]
    points = [ego_p[None] - 1.0, ego_p[None] + 1.0]
    points += _draw_obstacles(ax, data["segments"], data["discs"], zorder=2)
    _world_robots(ax, data, colors)
    ax.add_patch(
        Circle(
            ego_p,
            float(data["ego_radius"]),
            fill=False,
            edgecolor="k",
            linestyle="--",
            linewidth=1.0,
            zorder=4,
        )
    )
    ax.add_patch(
        Circle(
            ego_p,
            float(data["sensing_range"]),
            fill=False,
            edgecolor="0.6",
            linestyle="-.",
            linewidth=0.8,
            zorder=1,
        )
    )
    ax.annotate(
        f"ego R{ego}",
        ego_p,
        xytext=(0, -26),
        textcoords="offset points",
        ha="center",
        fontsize=9,
        fontweight="bold",
        zorder=9,
    )
    for k in _observed(data):
        points += _world_neighbour(ax, data, k, colors[k], ego_p)
    for key, style in _VELOCITY_STYLE.items():
        _arrow(ax, ego_p, np.asarray(data[key], np.float64), style["color"], lw=1.8)
    _square_view(ax, points, 0.4)
    _world_goal(ax, np.asarray(data["goal"], np.float64))
    ax.grid(True, alpha=0.25)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("world frame (arrows: velocity × 1 s)", fontsize=10)


def _world_robots(ax: Axes, data: Mapping[str, Any], colors: np.ndarray) -> None:
    """Every robot present: the ego light with a thick rim, observed neighbours in their
    slot's colour, the others grey; each neighbour's velocity as a 1 s arrow."""
    ego = int(data["ego"])
    position = np.asarray(data["position"], np.float64)
    velocity = np.asarray(data["robot_velocity"], np.float64)
    slot_of_robot = {
        int(data["source_index"][k]): k
        for k in _observed(data)
        if data["source_kind"][k] == "robot"
    }
    for j in np.flatnonzero(np.asarray(data["present"], bool)):
        k = slot_of_robot.get(int(j))
        color = "0.93" if j == ego else ("0.8" if k is None else colors[k])
        ax.add_patch(
            Circle(
                position[j],
                float(data["radius"][j]),
                facecolor=color,
                edgecolor="k",
                linewidth=2.0 if j == ego else 0.8,
                zorder=4,
            )
        )
        if j != ego:
            _arrow(ax, position[j], velocity[j], "0.3" if k is None else colors[k], lw=1.1)


def _world_goal(ax: Axes, goal: np.ndarray) -> None:
    """The ego's goal as a star, or a note in the corner when it lies outside the view."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    if x0 <= goal[0] <= x1 and y0 <= goal[1] <= y1:
        ax.plot(*goal, marker="*", color="k", markersize=12, linestyle="", zorder=6)
        return
    ax.text(
        0.02,
        0.02,
        "ego goal ★ off view at ({:.1f}, {:.1f}) m".format(*(np.round(goal, 1) + 0.0)),
        transform=ax.transAxes,
        fontsize=8,
        zorder=9,
        bbox=dict(boxstyle="round,pad=0.2", facecolor="white", alpha=0.85, lw=0),
    )


def _world_legend() -> list[Line2D]:
    grey = "0.35"
    return [
        Line2D(
            [],
            [],
            marker="o",
            markersize=10,
            markerfacecolor="0.93",
            markeredgecolor="k",
            markeredgewidth=2,
            linestyle="",
            label="ego robot (body)",
        ),
        Line2D([], [], color="k", linestyle="--", label="ego virtual radius $R_c$"),
        Line2D([], [], color=grey, linestyle=":", label="neighbour inflated by $R_c$"),
        Line2D([], [], color=grey, linewidth=0.9, label="cone rays from the ego"),
        Line2D([], [], color="0.6", linestyle="-.", label="sensing range"),
        Line2D(
            [],
            [],
            marker="o",
            markersize=9,
            markerfacecolor="0.8",
            markeredgecolor="k",
            linestyle="",
            label="robot not observed",
        ),
        Line2D([], [], marker="*", markersize=11, color="k", linestyle="", label="ego goal"),
    ]


def _velocity_view(ax: Axes, data: Mapping[str, Any], apex: np.ndarray) -> float:
    """Square velocity-space limits holding the speed limit, the apexes and the ego's
    velocities; returns a ray length reaching past every edge (m/s)."""
    pts = [np.asarray(data[key], np.float64)[None] for key in _VELOCITY_STYLE] + [apex]
    half = max(1.15 * float(data["max_speed"]), float(np.max(np.abs(np.concatenate(pts)))) + 0.3)
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    return 4.0 * half


def _cone_label(data: Mapping[str, Any], k: int) -> str:
    """``"R2"``, with ``t_e`` and ``r_e`` below when the command is inside the cone."""
    t, r_e = float(data["collision_time"][k]), float(data["neighbours"][k][7])
    label = str(data["label"][k])
    return label if not math.isfinite(t) else f"{label}: $t_e$ = {t:.2f} s\n$r_e$ = {r_e:.2f} 1/s"


def _cone_table(ax: Axes, data: Mapping[str, Any], colors: np.ndarray) -> None:
    """The observed 8-vectors as a table, one row per slot (the last is the most
    dangerous), with ``t_e`` beside ``r_e``."""
    ax.axis("off")
    rows, row_colors = [], []
    for k in _observed(data):
        f = np.asarray(data["neighbours"][k], np.float64)
        t = float(data["collision_time"][k])
        rows.append(
            [
                str(k),
                str(data["label"][k]),
                f"({f[0]:+.2f}, {f[1]:+.2f})",
                f"({f[2]:+.2f}, {f[3]:+.2f})",
                f"({f[4]:+.2f}, {f[5]:+.2f})",
                f"{f[6]:.2f}",
                f"{f[7]:.3f}",
                "∞ (none)" if not math.isfinite(t) else f"{t:.2f}",
            ]
        )
        row_colors.append(colors[k])
    if not rows:
        ax.text(0.5, 0.5, "no neighbour in sensing range", ha="center", va="center")
        return
    header = [
        "slot",
        "neighbour",
        "[0:2] apex (m/s)",
        "[2:4] left ray",
        "[4:6] right ray",
        "[6] d (m)",
        "[7] $r_e$ (1/s)",
        "$t_e$ (s)",
    ]
    ax.set_title(
        "the neighbour block of the observation: one 8-vector per slot, as the network "
        "receives it (the last slot is the most dangerous, read last); $r_e = 1/(t_e + 0.2$ s)",
        fontsize=9,
    )
    table = ax.table(
        cellText=rows,
        colLabels=header,
        loc="upper center",
        cellLoc="center",
        colWidths=[0.05, 0.09, 0.15, 0.15, 0.15, 0.09, 0.1, 0.1],
    )
    table.auto_set_font_size(False)
    table.set_fontsize(8.5)
    table.scale(1.0, 1.25)
    for r, color in enumerate(row_colors, start=1):
        table[r, 1].get_text().set_color(color)
        table[r, 1].get_text().set_fontweight("bold")


def plot_rvo_cones(
    data: Mapping[str, Any], path: PathLike | None = None, dpi: int = 120
) -> Figure | Path:
    """What one robot observes, like the paper's Fig. 1: world frame | velocity space.

    Left, the world frame: the ego robot (its body and dashed virtual radius ``R_c``), its
    neighbours (coloured by observation slot; grey robots are in the world but not among
    the ``K`` observed), each observed disc inflated by ``R_c`` (the cone is tangent to
    it), walls, static discs, velocities as arrows of 1 s. Right, the velocity plane: each
    observed neighbour's RVO/VO cone (apex, left and right rays, the interior shaded), the
    speed limit, and the ego's current, desired and commanded velocities. Below, the
    ``K x 8`` neighbour block of the observation as numbers, with ``t_e``.

    Args:
      data: the dict of :func:`rvojax.figures.cone_data` (plain arrays read from the
        simulator's own observation of an :class:`~rvojax.env.EnvState`).
      path: PNG to write; ``None`` returns the figure.
      dpi: resolution of the PNG.
    """
    observed = _observed(data)
    colors = cone_colors(np.maximum(np.asarray(data["source"]), 0))
    features = np.asarray(data["neighbours"], np.float64)[observed]
    fig = plt.figure(figsize=(12.0, 7.0 + 0.22 * len(observed)))
    grid = fig.add_gridspec(
        3,
        2,
        height_ratios=[5.4, 1.0, 0.45 + 0.25 * len(observed)],
        hspace=0.12,
        wspace=0.18,
        left=0.06,
        right=0.98,
        top=0.92,
        bottom=0.02,
    )
    world, vel = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    _draw_cone_world(world, data, colors)
    _speed_limit(vel, float(data["max_speed"]))
    reach = _velocity_view(vel, data, features[:, :2] if len(observed) else np.zeros((1, 2)))
    draw_cones(
        vel,
        features[:, 0:2],
        features[:, 2:4],
        features[:, 4:6],
        colors[observed],
        reach,
        labels=[str(data["label"][k]) for k in observed],
        ids=observed,
    )
    _velocity_markers(vel, data)
    vel.grid(True, alpha=0.25)
    vel.set_xlabel("$v_x$ (m/s)")
    vel.set_ylabel("$v_y$ (m/s)")
    vel.set_title("velocity space: RVO/VO cones (shaded: inside)", fontsize=10)
    fig.suptitle(
        f"What robot {int(data['ego'])} observes: {len(observed)} of its "
        f"{int(data['in_range'])} neighbours in range (κ = {len(data['mask'])} slots); "
        "$t_e$: expected collision time of its command $v_{cmd}$",
        fontsize=11,
    )
    _legends_and_table(fig, grid, world, vel, data, colors)
    return _finish(fig, path, dpi)


def _legends_and_table(
    fig: Figure, grid: Any, world: Axes, vel: Axes, data: Mapping[str, Any], colors: np.ndarray
) -> None:
    """Legends in their own row under the panels (never over the data), then the table."""
    for column, handles in ((0, _world_legend()), (1, vel.get_legend_handles_labels()[0])):
        holder = fig.add_subplot(grid[1, column])
        holder.axis("off")
        holder.legend(
            handles=handles, loc="lower center", ncol=3 - column, fontsize=8, frameon=False
        )
    _cone_table(fig.add_subplot(grid[2, :]), data, colors)


def _reward_norm(reward: np.ndarray) -> Any:
    """Linear near zero, logarithmic beyond 1: the free-space slope (up to 0.3), the
    RVO penalties (down to about -6) and the danger penalties (down to -18) all stay
    distinguishable in one colour scale."""
    from matplotlib.colors import SymLogNorm

    finite = reward[np.isfinite(reward)]
    low, high = float(finite.min()), float(finite.max())
    return SymLogNorm(linthresh=1.0, linscale=1.0, vmin=min(low, -1.0), vmax=max(high, 0.3))


def plot_reward_landscape(
    data: Mapping[str, Any], path: PathLike | None = None, dpi: int = 120
) -> Figure | Path:
    """The RVO reward of one robot over the commanded-velocity plane, cones overlaid.

    A heatmap of paper eq. 5 for every command ``v_cmd`` of the grid (grey hatching:
    faster than the speed limit, never commanded), the cones of every neighbour in
    range (the reward judges all of them, not only the ``K`` observed), the ego's
    current velocity ``v``, its desired velocity ``v_des`` (where the free-space reward
    peaks) and the box ``v + mu a`` of this step's commands (``|a_i| <= 1``).

    Args:
      data: the dict of :func:`rvojax.figures.reward_landscape`.
      path: PNG to write; ``None`` returns the figure.
      dpi: resolution of the PNG.
    """
    fig, ax = plt.subplots(figsize=(7.4, 6.2), constrained_layout=True)
    _reward_heatmap(fig, ax, data)
    half = float(np.max(data["vx"]))
    _speed_limit(ax, float(data["max_speed"]))
    draw_cones(
        ax,
        np.asarray(data["apex"]),
        np.asarray(data["left"]),
        np.asarray(data["right"]),
        cone_colors(data["source"]),
        4.0 * half,
        fill=False,
        halo=True,
        labels=[str(x) for x in data["label"]],
    )
    _landscape_velocities(ax, data)
    return _finish(fig, path, dpi)


def episode_headings(positions: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``(T + 1, N)`` headings (rad) from ``(T + 1, N, 2)`` positions: the direction of
    each step's displacement (a unicycle moves along its heading), held while a robot
    stands; before its first move, toward its ``(N, 2)`` goal. For records that carry no
    ``heading`` array."""
    step = np.diff(positions, axis=0)
    moved = np.hypot(step[..., 0], step[..., 1]) > 1e-6
    to_goal = goal - positions[0]
    heading = np.empty(positions.shape[:2])
    heading[0] = np.arctan2(to_goal[:, 1], to_goal[:, 0])
    for t in range(len(step)):
        now = np.arctan2(step[t, :, 1], step[t, :, 0])
        heading[t + 1] = np.where(moved[t], now, heading[t])
    return heading


def episode_collision_steps(trajectory: Mapping[str, Any]) -> np.ndarray:
    """``(N,)`` step at which each robot collided (0: never): the record's
    ``collision_step`` if it has one, else, for robots flagged ``collided``, the step at
    which they reached their final position (a collided robot never moves again)."""
    if "collision_step" in trajectory:
        return np.asarray(trajectory["collision_step"], int)
    positions = np.asarray(trajectory["positions"], np.float64)
    collided = np.asarray(trajectory.get("collided", np.zeros(positions.shape[1])), bool)
    moved = np.any(np.abs(positions - positions[-1]) > 1e-6, axis=-1)  # (T + 1, N)
    last_off = np.where(moved.any(0), len(moved) - 1 - np.argmax(moved[::-1], axis=0), -1)
    return np.where(collided, np.maximum(last_off + 1, 1), 0)


class _EpisodeDrawing:
    """The artists of one episode frame, updated in place by :meth:`update` (one
    animation frame per call): body discs, heading ticks, trails, goals, collision
    crosses, walls, static discs and a step counter."""

    def __init__(self, ax: Axes, trajectory: Mapping[str, Any], trail: int | None) -> None:
        self.ax, self.trail = ax, trail
        positions = np.asarray(trajectory["positions"], np.float64)
        n = positions.shape[1]
        active = np.asarray(trajectory.get("active", np.ones(n, bool)), bool)
        self.index = np.flatnonzero(active)
        self.positions = positions[:, self.index]
        goal = np.asarray(trajectory["goal"], np.float64)[self.index]
        heading = trajectory.get("heading")
        self.heading = (
            episode_headings(self.positions, goal)
            if heading is None
            else np.asarray(heading, np.float64)[:, self.index]
        )
        self.radius = np.broadcast_to(trajectory.get("radius", 0.2), (n,))[self.index]
        self.arrival = np.asarray(trajectory.get("arrival_step", np.zeros(n, int)))[self.index]
        self.collision = episode_collision_steps(trajectory)[self.index]
        self.dt = float(trajectory.get("dt", 0.1))
        self.colors = robot_colors(len(self.index))
        self._static(trajectory, goal)
        self.discs = [Circle((0, 0), r, zorder=4) for r in self.radius]
        for disc, color in zip(self.discs, self.colors, strict=True):
            disc.set_facecolor(color)
            ax.add_patch(disc)
        self.ticks = [ax.plot([], [], color="k", linewidth=1.6, zorder=5)[0] for _ in self.index]
        self.trails = [
            ax.plot([], [], color=c, linewidth=1.6, alpha=0.7, zorder=3)[0] for c in self.colors
        ]
        (self.crosses,) = ax.plot(
            [], [], "x", color="red", markersize=11, markeredgewidth=2.8, zorder=7
        )
        # Robot numbers (the slot index, as "R<j>" in the cone figure) on the discs.
        self.names = [
            ax.text(0, 0, str(j), fontsize=8, ha="left", va="bottom", zorder=6) for j in self.index
        ]
        self.counter = ax.text(
            0.02,
            0.98,
            "",
            transform=ax.transAxes,
            va="top",
            fontsize=9,
            zorder=8,
            bbox=dict(boxstyle="round,pad=0.3", facecolor="white", alpha=0.85, lw=0),
        )

    def _static(self, trajectory: Mapping[str, Any], goal: np.ndarray) -> None:
        """Goals, walls, static discs and the view (which holds every position)."""
        ax = self.ax
        for g, color in zip(goal, self.colors, strict=True):
            ax.plot(
                *g,
                marker="*",
                color=color,
                markersize=12,
                markeredgecolor="k",
                markeredgewidth=0.5,
                linestyle="",
                zorder=2,
            )
        points = [goal, self.positions.reshape(-1, 2)]
        points += _draw_obstacles(ax, trajectory.get("segments"), trajectory.get("discs"))
        allp = np.concatenate(points)
        lo, hi = allp.min(0) - 0.8, allp.max(0) + 0.8
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_axisbelow(True)
        ax.grid(True, alpha=0.25)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")

    @property
    def last(self) -> int:
        return len(self.positions) - 1

    def update(self, t: int) -> list[Any]:
        """Draw step ``t`` (0: the start); returns the changed artists."""
        p, heading = self.positions[t], self.heading[t]
        crashed = (self.collision > 0) & (self.collision <= t)
        arrived = (self.arrival > 0) & (self.arrival <= t)
        first = 0 if self.trail is None else max(0, t - self.trail)
        for i, disc in enumerate(self.discs):
            disc.center = p[i]
            # Arrived robots stay in the world as static obstacles: drawn faded.
            disc.set_alpha(0.35 if arrived[i] else 0.9)
            disc.set_edgecolor("red" if crashed[i] else "k")
            disc.set_linewidth(2.2 if crashed[i] else 0.8)
            tip = p[i] + self.radius[i] * np.array([np.cos(heading[i]), np.sin(heading[i])])
            self.ticks[i].set_data([p[i, 0], tip[0]], [p[i, 1], tip[1]])
            # Beside the disc (a tick inside it would hide a number drawn there).
            self.names[i].set_position(p[i] + 1.25 * self.radius[i])
            track = self.positions[first : t + 1, i]
            self.trails[i].set_data(track[:, 0], track[:, 1])
        self.crosses.set_data(p[crashed, 0], p[crashed, 1])
        self.counter.set_text(
            f"step {t} / {self.last}  (t = {t * self.dt:.1f} s)\n"
            f"arrived {int(arrived.sum())}/{len(self.index)}, collided {int(crashed.sum())}"
        )
        return [*self.discs, *self.ticks, *self.trails, *self.names, self.crosses, self.counter]


def episode_legend(trail: int | None = 30, dt: float = 0.1) -> list[Line2D]:
    """Legend entries of :func:`plot_episode_frame` and :func:`animate_episode`."""
    grey = "0.35"
    trail_label = "path so far" if trail is None else f"path, last {trail * dt:g} s"
    return [
        Line2D(
            [],
            [],
            marker="o",
            markersize=10,
            color=grey,
            markeredgecolor="k",
            linestyle="",
            label="robot (body)",
        ),
        Line2D([], [], color="k", linewidth=1.6, label="heading"),
        Line2D([], [], color=grey, linewidth=1.6, label=trail_label),
        Line2D(
            [],
            [],
            marker="*",
            markersize=11,
            color=grey,
            markeredgecolor="k",
            linestyle="",
            label="goal",
        ),
        Line2D(
            [], [], marker="o", markersize=10, color=grey, alpha=0.35, linestyle="", label="arrived"
        ),
        Line2D(
            [],
            [],
            marker="x",
            markersize=9,
            color="red",
            markeredgewidth=2.5,
            linestyle="",
            label="collided",
        ),
    ]


def _episode_figure(
    trajectory: Mapping[str, Any], trail: int | None, title: str | None, size: float
) -> tuple[Figure, _EpisodeDrawing]:
    fig, ax = plt.subplots(figsize=(size, size + 0.5))
    drawing = _EpisodeDrawing(ax, trajectory, trail)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.legend(
        handles=episode_legend(trail, drawing.dt),
        loc="lower center",
        ncol=3,
        fontsize=8,
        frameon=False,
    )
    return fig, drawing


def plot_episode_frame(
    trajectory: Mapping[str, Any],
    step: int | None = None,
    path: PathLike | None = None,
    *,
    trail: int | None = 30,
    title: str | None = None,
    size: float = 5.5,
    dpi: int = 120,
) -> Figure | Path:
    """One frame of :func:`animate_episode`: the robots at ``step`` (None: the last).

    Args:
      trajectory: an episode record (see :func:`animate_episode`).
      step: the step to draw, 0 to ``T``.
      path: PNG to write; ``None`` returns the figure.
      trail: steps of path drawn behind each robot (None: all).
      title: axes title.
      size: figure width (inches).
      dpi: resolution of the PNG.
    """
    fig, drawing = _episode_figure(trajectory, trail, title, size)
    drawing.update(drawing.last if step is None else int(step))
    return _finish(fig, path, dpi)


def animate_episode(
    trajectory: Mapping[str, Any],
    path: PathLike,
    *,
    fps: int = 10,
    frame_every: int = 1,
    trail: int | None = 30,
    title: str | None = None,
    size: float = 5.5,
    dpi: int = 80,
    mp4: bool = True,
) -> list[Path]:
    """Animate one episode: a GIF (Pillow) at ``path`` and, where ffmpeg is installed and
    ``mp4``, an MP4 beside it (same name, ``.mp4``); without ffmpeg the MP4 is skipped
    with a warning.

    Each frame shows the robots' body discs with a heading tick, their recent paths,
    their goals (stars), walls and static discs, arrived robots faded, collided robots
    with a red outline and cross from their collision step on, and a step counter.

    Args:
      trajectory: an episode record: ``positions (T + 1, N, 2)`` (m) and ``goal (N, 2)``
        (m), optionally ``radius``, ``active``, ``segments (S, 2, 2)``, ``discs (M, 3)``,
        ``collided``, ``arrival_step`` (the keys of the evaluation's trajectory record,
        which :func:`plot_trajectories` draws), ``heading (T + 1, N)`` (rad; default
        :func:`episode_headings`), ``collision_step (N,)`` (default
        :func:`episode_collision_steps`) and ``dt`` (s, default 0.1).
        :func:`rvojax.figures.record_episode` records all of them.
      path: the GIF to write.
      fps: frames per second of the files.
      frame_every: draw every this many steps (the last step is always drawn).
      trail, title, size: as in :func:`plot_episode_frame`.
      dpi: resolution of the frames.
      mp4: also write the MP4 (when ffmpeg exists).

    Returns:
      The written paths: the GIF, then the MP4 if written.
    """
    from matplotlib import animation

    fig, drawing = _episode_figure(trajectory, trail, title, size)
    frames = list(range(0, drawing.last + 1, max(int(frame_every), 1)))
    if frames[-1] != drawing.last:
        frames.append(drawing.last)
    movie = animation.FuncAnimation(fig, drawing.update, frames=frames, blit=False)
    gif = Path(path)
    gif.parent.mkdir(parents=True, exist_ok=True)
    movie.save(gif, writer=animation.PillowWriter(fps=fps), dpi=dpi)
    written = [gif]
    if mp4 and animation.writers.is_available("ffmpeg"):
        movie.save(gif.with_suffix(".mp4"), writer=animation.FFMpegWriter(fps=fps), dpi=dpi)
        written.append(gif.with_suffix(".mp4"))
    elif mp4:
        warnings.warn(
            f"ffmpeg not found: MP4 skipped, only the GIF {gif} was written "
            "(install ffmpeg for MP4 output)",
            stacklevel=2,
        )
    plt.close(fig)
    return written


def _reward_heatmap(fig: Figure, ax: Axes, data: Mapping[str, Any]) -> None:
    """The reward over the reachable commands (hatched: beyond the speed limit), its
    colour bar, and square limits a little past the grid."""
    reward = np.asarray(data["reward"], np.float64)
    reachable = np.asarray(data["reachable"], bool)
    vx, vy = np.asarray(data["vx"]), np.asarray(data["vy"])
    shown = np.where(reachable, reward, np.nan)
    mesh = ax.pcolormesh(vx, vy, shown, norm=_reward_norm(shown), cmap="viridis", shading="auto")
    ax.contourf(
        vx, vy, (~reachable).astype(float), levels=[0.5, 1.5], colors="none", hatches=["///"]
    )
    bar = fig.colorbar(mesh, ax=ax, shrink=0.92)
    bar.set_label("reward per step (symmetric log scale)")
    bar.set_ticks(
        [t for t in (0.3, 0, -0.5, -1, -2, -5, -10, -18) if mesh.norm.vmin <= t <= mesh.norm.vmax]
    )
    bar.ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    half = float(vx.max())
    # A little past the grid, so markers on its edge (v_des at full speed) show whole.
    ax.set_xlim(-half - 0.08, half + 0.08)
    ax.set_ylim(-half - 0.08, half + 0.08)
    ax.set_aspect("equal")


def _landscape_velocities(ax: Axes, data: Mapping[str, Any]) -> None:
    """The ego's velocity, desired velocity and this step's command box, the labels
    and the legend of :func:`plot_reward_landscape`."""
    mu, v = float(data["action_scale"]), np.asarray(data["velocity"], np.float64)
    ax.add_patch(
        Rectangle(
            v - mu,
            2 * mu,
            2 * mu,
            fill=False,
            edgecolor="w",
            linestyle="--",
            linewidth=1.3,
            zorder=6,
        )
    )
    for key in ("velocity", "desired"):
        ax.plot(
            *np.asarray(data[key]),
            linestyle="",
            markersize=11 if key == "desired" else 7,
            markeredgecolor="w",
            zorder=8,
            **_VELOCITY_STYLE[key],
        )
    ax.set_xlabel("commanded $v_x$ (m/s)")
    ax.set_ylabel("commanded $v_y$ (m/s)")
    ax.set_title(
        f"RVO reward of robot {int(data['ego'])} for each command "
        "(cones: every neighbour in range)",
        fontsize=10,
    )
    handles, _ = ax.get_legend_handles_labels()
    # The box is white on the heatmap: its legend entry gets a dark face to show it.
    box = Rectangle(
        (0, 0),
        1,
        1,
        facecolor="0.3",
        edgecolor="w",
        linestyle="--",
        label=f"this step's commands $v + \\mu a$ (μ = {mu:g})",
    )
    ax.legend(
        handles=[*handles, box],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.1),
        ncol=2,
        fontsize=8,
        frameon=False,
    )
