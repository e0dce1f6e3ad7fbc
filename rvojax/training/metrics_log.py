"""The run's metrics log, ``RUN/metrics.jsonl``: one JSON object per line.

Three kinds of record, all with ``iteration`` (of the whole run) and ``wall_s``:

- per PPO iteration: ``stage``, ``robots``, ``candidate``, episode statistics
  (``episodes``, ``success_rate``, ``collision_rate``, ``mean_episode_length``,
  ``mean_reward``), the update's losses and ``env_steps``, ``robot_steps_per_s``;
- per validation: ``candidate``, ``validation`` (:func:`rvojax.training.validation.
  make_validator`'s results), ``score``, ``best``;
- once, with candidate selection: ``selection`` (``scores``, ``seeds``, ``chosen``).

Every record is flushed when written, so a killed run loses at most the line it was
writing; :func:`drop_records_after` trims the log back to a checkpoint on resume.
Optionally the numbers also go to TensorBoard (tensorboardX).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# The update's statistics copied from a PPO iteration's metrics into its record.
UPDATE_KEYS = (
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clip_fraction",
    "update_epochs",
    "samples",
)


class MetricsLog:
    """Appends records to ``path`` (and TensorBoard scalars under ``tensorboard/`` next
    to it, if asked and tensorboardX is installed)."""

    def __init__(self, path: Path, tensorboard: bool = False) -> None:
        self.file = path.open("a")
        self.writer = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                print("tensorboardX is not installed; logging JSON lines only", file=sys.stderr)
            else:
                self.writer = SummaryWriter(str(path.parent / "tensorboard"))

    def write(self, record: dict[str, Any]) -> None:
        """Append ``record`` as one line, flushed (OSError if the disk refuses it)."""
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.writer is not None:
            step = record.get("iteration", 0)
            for key, value in scalars(record):
                self.writer.add_scalar(key, value, step)

    def close(self) -> None:
        """Close the files; a failure here loses nothing (every record was flushed)."""
        try:
            self.file.close()
        except OSError:
            pass
        if self.writer is not None:
            self.writer.close()


def scalars(record: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, float]]:
    """``(slash/separated/name, number)`` for every number in a nested record."""
    for key, value in record.items():
        if isinstance(value, dict):
            yield from scalars(value, f"{prefix}{key}/")
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and value is not None:
            yield prefix + key, value


def iteration_record(metrics: dict[str, Any], stage: int, robots: int) -> dict[str, Any]:
    """The statistics part of an iteration's record from its (host) PPO ``metrics``:
    rates per finished episode (None when no episode finished)."""
    episodes = int(metrics["episodes"])
    record = {
        "stage": stage,
        "robots": robots,
        "episodes": episodes,
        "success_rate": float(metrics["successes"]) / episodes if episodes else None,
        "collision_rate": float(metrics["collisions"]) / episodes if episodes else None,
        "mean_episode_length": float(metrics["length_sum"]) / episodes if episodes else None,
        "mean_reward": float(metrics["mean_reward"]),
    }
    for key in UPDATE_KEYS:
        record[key] = float(metrics[key])
    return record


def drop_records_after(path: Path, iteration: int) -> None:
    """Drop the log records of iterations after the checkpoint a run resumes from: a run
    killed between checkpoints logged iterations that the resumed run repeats. Rewritten
    through a temporary file, so an interruption leaves the old log whole."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = [line for line in lines if logged_iteration(line) <= iteration]
    if len(kept) == len(lines):
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept))
    tmp.replace(path)


def logged_iteration(line: str) -> float:
    """A log line's iteration; a line cut short by a kill mid-write counts as after any."""
    try:
        return json.loads(line).get("iteration", 0)
    except json.JSONDecodeError:
        return math.inf
