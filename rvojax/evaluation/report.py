"""Reports of an evaluation: the paper's Table III layout in markdown, ``results.json``,
and the output directory (checked writable before any work).

Units: travel times in steps of 0.1 s, speeds in m/s, action cost in ms per robot.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rvojax.evaluation.paper import PAPER_RESULTS, paper_json
from rvojax.evaluation.policies import policy_label
from rvojax.evaluation.protocol import CONDITIONS, EvaluationError, SettingResult

Row = dict[str, Any]

TABLE_NOTE = (
    "Conditions: physical = rvojax's simulator (turn rate bounded on both sides, no "
    "rounding, the policy's own action scale); authors = the rules of the simulator the "
    "paper was measured in (one-sided turn clip, 0.01 rounding of action, (v, w) and "
    "observation, cones on the unclipped command, zero-velocity neighbours static, a zero "
    "token for an empty neighbourhood, mu = 1.0, random square 9 m; docs/method.md "
    "section 9). The paper's columns stand beside the authors-conditions columns. "
    "Success: every robot reaches its goal (0.2 m) without a collision (true body "
    "contact) within the step limit. Travel time: episode length of the successful "
    "episodes (step at which the last robot arrives; population std). Team speed (the "
    "paper's average speed): per step the mean |v| over all robots, those already arrived "
    "counting 0, averaged over the episode; mean/std over all episodes. Per-robot speed "
    "(rvojax's): each robot's mean |v| over the steps it was moving, averaged over the "
    "robots. Action cost: median time of one jitted controller call for one environment "
    "divided by its robot count. Paper numbers: RL-RVO and NH-ORCA from Table III of Han "
    "et al. (RA-L 2022); 8-robot rows from its Table IV (no std)."
)

# (policy, conditions) column of our results.
Column = tuple[str, str]


def _num(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


def _pair(mean: float | None, std: float | None) -> str:
    if mean is None or math.isnan(mean):
        return "-"
    return f"{mean:.2f}/{_num(std)}"


def _paper_success(x: float) -> str:
    return "1" if x == 1.0 else f"{x:.2f}"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _ours(row: Row | None) -> tuple[str, str, str, str]:
    """Success, travel time, team speed and per-robot speed cells of one of our settings
    ("" when not run)."""
    if row is None:
        return "", "", "", ""
    return (
        _num(row["success_rate"]),
        _pair(row["travel_time_mean"], row["travel_time_std"]),
        _pair(row.get("team_speed_mean"), row.get("team_speed_std")),
        _pair(row["avg_speed_mean"], row["avg_speed_std"]),
    )


def _papers(ref: Sequence[float] | None) -> tuple[str, str, str]:
    """Success, travel time and speed cells of a paper row ("" when not reported)."""
    if not ref:
        return "", "", ""
    return _paper_success(ref[0]), _pair(ref[1], ref[2]), _pair(ref[3], ref[4])


def _label(column: Column, conditions: Sequence[str]) -> str:
    policy, condition = column
    return f"`{policy}`" if len(conditions) == 1 else f"`{policy}` {condition}"


def _scenario_section(
    rows: Sequence[Row],
    by: dict[tuple, Row],
    columns: Sequence[Column],
    conditions: Sequence[str],
    scenario: str,
    paper: bool,
) -> list[str]:
    """One scenario's Table III block: rows = robot numbers, column groups success /
    travel time / team speed (ours, then the paper's methods) and our per-robot speed."""
    robots = sorted({r["robots"] for r in rows if r["scenario"] == scenario})
    refs = [m for m in PAPER_RESULTS if paper and scenario in PAPER_RESULTS[m]]
    names = [_label(c, conditions) for c in columns] + [f"{m} (paper)" for m in refs]
    episodes = sorted({r["episodes"] for r in rows if r["scenario"] == scenario})
    out = [
        f"### {scenario} scenario (sensing range 4 m, "
        f"{'/'.join(map(str, episodes))} episodes per setting)",
        "",
    ]
    header = ["Robots"]
    for group in ("Success", "Travel time (steps) / std", "Team speed (m/s) / std"):
        header += [f"{group}: {n}" for n in names]
    header += [f"Per-robot speed (m/s) / std: {_label(c, conditions)}" for c in columns]
    out.append(_row(header))
    out.append("|" + "|".join(["---:"] * len(header)) + "|")
    for n in robots:
        ours = [_ours(by.get((*c, scenario, n))) for c in columns]
        papers = [_papers(PAPER_RESULTS[m][scenario].get(n)) for m in refs]
        success, travel, team, per_robot = zip(*ours, strict=True)
        cells = [str(n), *success]
        cells += [p[0] for p in papers] + list(travel) + [p[1] for p in papers]
        cells += list(team) + [p[2] for p in papers] + list(per_robot)
        out.append(_row(cells))
    out.append("")
    return out


def _failures_section(
    rows: Sequence[Row],
    by: dict[tuple, Row],
    columns: Sequence[Column],
    conditions: Sequence[str],
    scenarios: Sequence[str],
) -> list[str]:
    """Collisions (with, in brackets, those that hit a stopped robot), timeouts and
    action cost of every setting (ours only)."""
    out = ["### Failures and cost (ours)", ""]
    header = ["Scenario", "Robots"]
    groups = ("Collisions (with a stopped robot)", "Timeouts", "Action cost (ms/robot)")
    for group in groups:
        header += [f"{group}: {_label(c, conditions)}" for c in columns]
    out.append(_row(header))
    out.append("|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|")
    for scenario in scenarios:
        for n in sorted({r["robots"] for r in rows if r["scenario"] == scenario}):
            got = [by.get((*c, scenario, n)) for c in columns]
            cells = [scenario, str(n)]
            cells += [_collisions(r) if r else "" for r in got]
            cells += [str(r["timeouts"]) if r else "" for r in got]
            cells += [f"{r['action_cost_ms']:.4f}" if r else "" for r in got]
            out.append(_row(cells))
    out.append("")
    return out


def _collisions(row: Row) -> str:
    """``"12 (5)"``: collisions, then those whose first contact was a stopped robot
    (results written before that split was measured show the count alone)."""
    stopped = row.get("collisions_stopped_robot")
    return str(row["collisions"]) + ("" if stopped is None else f" ({stopped})")


def markdown_table(results: Sequence[SettingResult | Row], paper: bool = True) -> str:
    """Paper Table III layout: per scenario, rows = robot numbers, column groups success /
    travel time (mean/std) / team speed (mean/std), ours (per policy, physical conditions
    first, then authors) beside the paper's RL-RVO and NH-ORCA, and our per-robot speed;
    then collisions, timeouts and action cost per setting."""
    rows = [r.to_json() if isinstance(r, SettingResult) else dict(r) for r in results]
    for r in rows:
        r.setdefault("conditions", "physical")
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    conditions = [c for c in CONDITIONS if any(r["conditions"] == c for r in rows)]
    columns = [(p, c) for c in conditions for p in policies]
    columns = [c for c in columns if any((r["policy"], r["conditions"]) == c for r in rows)]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    by = {(r["policy"], r["conditions"], r["scenario"], r["robots"]): r for r in rows}
    out = []
    for scenario in scenarios:
        out += _scenario_section(rows, by, columns, conditions, scenario, paper)
    out += _failures_section(rows, by, columns, conditions, scenarios)
    out.append(TABLE_NOTE)
    return "\n".join(out) + "\n"


def default_out_dir(policies: Sequence[str]) -> Path:
    """``eval_out/<policy>[+<policy>...]`` (relative to the working directory)."""
    return Path("eval_out") / "+".join(policy_label(p) for p in policies)


def prepare_out_dir(out: Path) -> list[Path]:
    """Create ``out`` (with missing parents) and write and delete a probe file in it, so
    an unusable output directory is reported before any evaluation work.

    Returns:
      The directories created, deepest first (see :func:`discard_out_dir`).

    Raises:
      EvaluationError: ``out`` or one of its parents is a file, or ``out`` cannot be
        created or written to.
    """
    missing = []
    existing = out
    while not existing.exists() and existing != existing.parent:
        missing.append(existing)
        existing = existing.parent
    if existing == out and not out.is_dir():
        raise EvaluationError(f"--out {out} exists and is not a directory")
    if not existing.is_dir():
        raise EvaluationError(f"cannot write results to --out {out}: {existing} is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out, prefix=".rvojax-write-check-"):
            pass
    except OSError as error:
        discard_out_dir(missing)
        raise EvaluationError(f"cannot write results to --out {out}: {error}") from error
    return missing


def discard_out_dir(created: Sequence[Path]) -> None:
    """Remove the directories :func:`prepare_out_dir` created, where still empty (a run
    that failed or was interrupted leaves nothing behind)."""
    for directory in created:
        try:
            directory.rmdir()
        except OSError:
            return


def json_safe(x: Any) -> Any:
    """``x`` with NumPy scalars as Python numbers and non-finite floats as ``None``."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x


def write_outputs(
    results: Sequence[SettingResult],
    out: Path,
    meta: dict[str, Any],
    figures: bool,
    plot_robots: int | None,
) -> list[Path]:
    """Write ``results.json``, ``table.md`` and (optionally) the PNG figures to ``out``.

    Returns:
      The written files: table, results, then the figures.

    Raises:
      EvaluationError: a file cannot be written.
    """
    written = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        table = out / "table.md"
        table.write_text(markdown_table(results))
        data = out / "results.json"
        payload = {
            "meta": meta,
            "results": [r.to_json() for r in results],
            "paper": paper_json(),
        }
        data.write_text(json.dumps(json_safe(payload), indent=2) + "\n")
        written += [table, data]
        if figures:
            from rvojax.evaluation.figures import write_figures

            written += write_figures(results, out, plot_robots)
    except OSError as error:
        raise EvaluationError(f"cannot write results to {out}: {error}") from error
    return written
