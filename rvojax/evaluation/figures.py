"""The evaluation's figures: :mod:`rvojax.rendering`'s plots fed with the results and
the paper's reference numbers (rendering itself knows nothing of the evaluation).

Needs matplotlib (a core dependency); importing this module imports it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rvojax import rendering
from rvojax.evaluation.paper import PAPER_RESULTS
from rvojax.evaluation.policies import policy_label
from rvojax.evaluation.protocol import SettingResult


def plot_metrics(
    records: Sequence[Mapping[str, Any]], path: str | Path | None = None, dpi: int = 120
) -> Any:
    """:func:`rvojax.rendering.plot_metrics` with the paper's RL-RVO and NH-ORCA curves
    (:data:`~rvojax.evaluation.paper.PAPER_RESULTS`) as references."""
    return rendering.plot_metrics(records, path, paper=PAPER_RESULTS, dpi=dpi)


def write_figures(
    results: Sequence[SettingResult], out: Path, plot_robots: int | None
) -> list[Path]:
    """``metrics.png`` and one ``trajectories_<policy>.png`` per policy (episode 0 of
    every scenario at ``plot_robots`` robots, where recorded) in ``out``."""
    written = [plot_metrics([r.to_json() for r in results], out / "metrics.png")]
    for policy in dict.fromkeys(r.policy for r in results):
        panels = [
            (r.scenario, r.trajectory)
            for r in results
            if r.policy == policy and r.trajectory is not None and r.robots == plot_robots
        ]
        if panels:
            path = out / f"trajectories_{policy_label(policy)}.png"
            written.append(rendering.plot_trajectory_panels(panels, path, policy=policy))
    return written
