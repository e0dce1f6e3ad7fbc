"""The evaluation's figures: :mod:`rvojax.rendering`'s plots fed with the results and
the paper's reference numbers (rendering itself knows nothing of the evaluation).

Needs matplotlib (a core dependency); importing this module imports it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rvojax import rendering
from rvojax.evaluation.paper import PAPER_RESULTS
from rvojax.evaluation.policies import policy_label
from rvojax.evaluation.protocol import SettingResult


def _plotted(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Records as the metric plot draws them: the paper's speed (the team speed) as the
    speed, and the conditions in the policy's label when both were run."""
    several = len({r.get("conditions", "physical") for r in records}) > 1
    out = []
    for r in records:
        r = dict(r)
        if several:
            r["policy"] = f"{r['policy']} ({r.get('conditions', 'physical')})"
        if r.get("team_speed_mean") is not None:
            r["avg_speed_mean"], r["avg_speed_std"] = r["team_speed_mean"], r["team_speed_std"]
        out.append(r)
    return out


def _styles(records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """One colour per policy, solid for the physical conditions and dashed with square
    markers for the authors', keyed by the labels :func:`_plotted` gives."""
    if len({r.get("conditions", "physical") for r in records}) < 2:
        return {}
    import matplotlib.pyplot as plt

    policies = list(dict.fromkeys(r["policy"] for r in records))
    colors = plt.get_cmap("tab10")(np.arange(len(policies)) % 10)
    styles = {}
    for p, policy in enumerate(policies):
        styles[f"{policy} (physical)"] = {"color": colors[p]}
        styles[f"{policy} (authors)"] = {"color": colors[p], "linestyle": "--", "marker": "s"}
    return styles


def plot_metrics(
    records: Sequence[Mapping[str, Any]], path: str | Path | None = None, dpi: int = 120
) -> Any:
    """:func:`rvojax.rendering.plot_metrics` of success, travel time and the paper's
    (team) speed, with the paper's RL-RVO and NH-ORCA curves
    (:data:`~rvojax.evaluation.paper.PAPER_RESULTS`) as references; a policy's two
    conditions share its colour (authors' dashed)."""
    return rendering.plot_metrics(
        _plotted(records), path, paper=PAPER_RESULTS, dpi=dpi, styles=_styles(records)
    )


def write_figures(
    results: Sequence[SettingResult], out: Path, plot_robots: int | None
) -> list[Path]:
    """``metrics.png`` and one ``trajectories_<policy>[-authors].png`` per policy and
    conditions (episode 0 of every scenario at ``plot_robots`` robots, where recorded)
    in ``out``."""
    written = [plot_metrics([r.to_json() for r in results], out / "metrics.png")]
    for policy, conditions in dict.fromkeys((r.policy, r.conditions) for r in results):
        panels = [
            (r.scenario, r.trajectory)
            for r in results
            if (r.policy, r.conditions) == (policy, conditions)
            and r.trajectory is not None
            and r.robots == plot_robots
        ]
        if panels:
            suffix = "" if conditions == "physical" else f"-{conditions}"
            path = out / f"trajectories_{policy_label(policy)}{suffix}.png"
            label = policy if conditions == "physical" else f"{policy} ({conditions})"
            written.append(rendering.plot_trajectory_panels(panels, path, policy=label))
    return written
