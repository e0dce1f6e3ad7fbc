"""Fork a run at its candidate selection, with other stages after it.

A run with candidate selection keeps each candidate's learner at the selection in
``RUN/candidates/<c>/``. :func:`fork_at_selection` writes a new run directory that stands
exactly where ``RUN`` stood when it chose (its metrics log up to the selection, the kept
candidates, a training checkpoint at the selection recording the candidates' scores)
under a config whose stages after the selection differ. Resumed (``python train.py
--resume OUT``), the chosen learner trains the new stages exactly as a fresh run of the
changed config would: the same optimiser state, schedule position, keys and environments,
and the stages before the selection, unchanged, are not trained again. So a variant of a
recipe's last stage gets the seed spread of whole runs at the cost of that stage; the
fork of an unchanged config repeats ``RUN``'s own later stages iteration for iteration
(on the machine and versions the resume is bit-exact on).

The best score so far is the run's at its selection; its ``best/`` policy comes along
only if the run still holds that one (a run's later best replaces it), so a fork whose
later stages never beat that score hands over ``final/``, as a run directory without
``best/`` does.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from rvojax.config import TrainConfig
from rvojax.policy import POLICY_FILE, CheckpointError, read_policy
from rvojax.training import selection
from rvojax.training.checkpoints import save_training_checkpoint
from rvojax.training.legs import leg_template
from rvojax.training.progress import RunProgress
from rvojax.training.run_dir import RunDirectory, require_directory, stored_config
from rvojax.validation import ConfigError


def check_fork(config: TrainConfig, forked: TrainConfig) -> None:
    """Refuse a fork that changes anything the candidates trained or were scored with.

    Raises:
      ConfigError: a run without selection at a stage boundary, or ``forked`` differs
        from ``config`` elsewhere than in the stages after the selection.
    """
    if not selection.selecting(config) or config.selection.extra_iterations:
        raise ConfigError(
            "fork: the run must select among candidates at a stage boundary "
            "(selection.candidates > 1, selection.extra_iterations = 0)"
        )
    first = config.selection.stages
    # TrainConfig itself requires a stage after the selection.
    if (
        forked.stages[:first] != config.stages[:first]
        or dataclasses.replace(config, stages=forked.stages) != forked
    ):
        raise ConfigError(
            f"fork: only stages {first} and later (those after the selection) may change"
        )


def _selection_point(run: RunDirectory) -> tuple[list[str], list[dict[str, Any]]]:
    """The metrics log's lines up to and including the selection record, and those
    records parsed (the selection record last)."""
    lines, records = [], []
    for line in run.metrics.read_text().splitlines():
        lines.append(line)
        records.append(json.loads(line) if line.strip() else {})
        if "selection" in records[-1]:
            return lines, records
    raise CheckpointError(f"{run.metrics} has no selection record: the run has not chosen")


def fork_at_selection(run: str | Path, out: str | Path, config: TrainConfig) -> RunProgress:
    """Write the fork of ``run`` under ``config`` into the new directory ``out``
    (module docstring); returns the progress it stands at.

    Raises:
      ConfigError: ``config`` changes more than the stages after the selection.
      CheckpointError: ``run`` is no run past its selection, or ``out`` is not empty.
    """
    source, destination = RunDirectory(Path(run)), RunDirectory(Path(out))
    require_directory(source.path)
    check_fork(stored_config(source.path), config)
    if destination.path.exists() and any(destination.path.iterdir()):
        raise CheckpointError(f"{destination.path} is not empty: a fork needs a new directory")
    lines, records = _selection_point(source)
    chosen = records[-1]
    progress = RunProgress(
        leg=next(i for i in range(len(config.legs)) if selection.takes_over(config.legs, i)),
        iteration=int(chosen["iteration"]),
        candidate_scores=[float(s) for s in chosen["selection"]["scores"]],
        best_score=max((r["score"] for r in records if "score" in r), default=-math.inf),
        wall_s=float(chosen["wall_s"]),
    )
    destination.create()
    destination.write_config(config)
    destination.metrics.write_text("\n".join(lines) + "\n")
    shutil.copytree(source.candidates, destination.candidates)
    # The run's best/ from before its selection (a later one is the run's own, not the
    # fork's); the fork's first better validation writes its own.
    best = source.path / "best" / POLICY_FILE
    if best.is_file() and read_policy(best)[2].get("iteration", math.inf) <= progress.iteration:
        shutil.copytree(best.parent, destination.path / "best")
    # At a leg boundary a resume takes only the step count from the checkpoint's runner
    # and restores the chosen learner from candidates/ (legs.start_runner).
    learner = selection.fresh_train_state(config, selection.learner_key(config, 0))
    runner = leg_template(config, config.legs[progress.leg - 1], learner)
    env_steps = max((r["env_steps"] for r in records if "env_steps" in r), default=0)
    runner = runner.replace(env_steps=jnp.asarray(env_steps, runner.env_steps.dtype))
    save_training_checkpoint(
        destination.checkpoints, progress.iteration, runner, progress.to_record(config)
    )
    return progress
