""":func:`train`: a run's legs in order, from a fresh start or a resume, into its run
directory (layout: :mod:`rvojax.training`)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

import rvojax.training.selection as selection
from rvojax.config import Leg, TrainConfig
from rvojax.policy import CheckpointError, save_policy
from rvojax.ppo import Runner, TrainState
from rvojax.training.checkpoints import CorruptCheckpointError, restore_newest_good
from rvojax.training.console import Clock, Console
from rvojax.training.legs import Session, StopRun, leg_template, run_leg, start_runner
from rvojax.training.metrics_log import MetricsLog, drop_records_after
from rvojax.training.progress import RunProgress
from rvojax.training.run_dir import (
    RunDirectory,
    RunWriteError,
    config_from_record,
    open_fresh,
    open_restart,
    require_directory,
    writing,
)
from rvojax.training.validation import make_validator
from rvojax.validation import ConfigError

Array = jax.Array


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns (``params``: the run's policy, i.e. the parameters'
    moving average, which is the learner's own parameters when ``ema_decay`` is 0)."""

    run_dir: Path
    params: Any
    iterations: int
    best_score: float
    completed: bool


@dataclasses.dataclass
class _Start:
    """Where a session starts: ``progress``, and the state to go on from (none on a
    fresh start): the runner when resumed inside a leg, else the learner and the run's
    env-step count carried into the next leg."""

    progress: RunProgress
    runner: Runner | None = None
    train_state: TrainState | None = None
    env_steps: Array | None = None
    last_checkpoint: int | None = None


def train(
    config: TrainConfig,
    run_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    tensorboard: bool = False,
    max_iterations: int | None = None,
    log: Callable[[str], None] = print,
) -> TrainResult:
    """Run (or resume) the curriculum in ``config`` into ``run_dir``.

    Args:
      config: the run configuration (on resume it must equal the stored one).
      run_dir: output directory; a fresh run refuses a directory that holds a training
        checkpoint, so nothing is overwritten (an attempt stopped before its first
        checkpoint is replaced, with a message).
      resume: continue from the newest checkpoint in ``run_dir`` that reads back whole
        (damaged newer ones are moved aside, with a message); without any checkpoint, start
        the stored config over from iteration 0.
      progress: show a progress bar.
      tensorboard: also write TensorBoard scalars (needs tensorboardX).
      max_iterations: stop (with a checkpoint) after this many iterations of the whole
        run in total, e.g. to split a run across sessions.
      log: where to print messages.

    Raises:
      TrainingDiverged: on NaN/Inf (the last good checkpoint is kept).
      RunWriteError: the run directory refused a write (the last good checkpoint is kept).
      CheckpointError: on an incompatible checkpoint, or every one damaged, when resuming.
      ConfigError: a directory that holds a run (fresh), or is being trained.
    """
    if max_iterations is not None and max_iterations < 1:
        raise ConfigError(f"max_iterations must be >= 1, got {max_iterations}")
    run = RunDirectory(Path(run_dir))
    if resume:
        require_directory(run.path)
    else:
        run.create()
    with run.locked():
        start = _open(run, config, resume, log)
        with writing(run.metrics):
            metrics = MetricsLog(run.metrics, tensorboard)
        console = Console(log, config.total_iterations, start.progress.iteration, bar=progress)
        try:
            session = Session(
                config,
                run,
                start.progress,
                metrics,
                make_validator(config),
                console,
                Clock(start.progress.wall_s),
                max_iterations,
                start.last_checkpoint,
            )
            return _run_legs(session, start)
        finally:
            console.close()
            metrics.close()


def _open(run: RunDirectory, config: TrainConfig, resume: bool, log) -> _Start:
    """Claim the (locked) directory and find where the session starts."""
    if not resume:
        open_fresh(run, config, log)
        return _Start(RunProgress())
    if not run.checkpoint_steps():
        open_restart(run, config, log)
        return _Start(RunProgress())
    template_of = functools.partial(_template_for, config, run)
    step, state, record = restore_newest_good(run.checkpoints, template_of, log)
    progress = RunProgress.from_record(record)
    # A session killed after its last checkpoint logged (and kept candidates for)
    # iterations that this one repeats.
    with writing(run.metrics):
        drop_records_after(run.metrics, progress.iteration)
    with writing(run.candidates):
        selection.drop_candidates_from(run.candidates, len(progress.candidate_scores))
    recorded = config_from_record(record, str(run.checkpoints))
    if recorded != config:  # extended (--extend-iterations, --max-minutes)
        run.write_config(config)
        _reopen_last_leg(config, recorded, progress, log)
    if progress.at_leg_boundary:
        return _Start(progress, None, state.train_state, state.env_steps, step)
    return _Start(progress, runner=state, last_checkpoint=step)


def _reopen_last_leg(
    config: TrainConfig, recorded: TrainConfig, progress: RunProgress, log
) -> None:
    """A finished run given more iterations goes on inside its last leg, from the
    runner it ended with (environments included), as if it had never stopped."""
    legs = config.legs
    if progress.leg == len(legs) and progress.iteration < config.total_iterations:
        last = legs[-1]
        progress.leg = len(legs) - 1
        progress.leg_iteration = recorded.legs[-1].end(recorded.stages) - last.start
    more = config.total_iterations - recorded.total_iterations
    limit = "none" if config.max_minutes is None else f"{config.max_minutes:g} min in all"
    log(
        f"extended: {more} more iterations ({config.total_iterations} in all); wall-time "
        f"limit {limit}"
    )


def _template_for(config: TrainConfig, run: RunDirectory, record: dict[str, Any]) -> Runner:
    """A Runner shaped like the one a checkpoint ``record`` was saved with."""
    if not config.continues(config_from_record(record, str(run.checkpoints))):
        raise CheckpointError(
            f"{run.path}: the checkpoint was written by a different config; resume with "
            "the stored config (python train.py --resume DIR, optionally with "
            "--extend-iterations or --max-minutes)"
        )
    try:
        leg = _saved_leg(config, RunProgress.from_record(record))
    except (KeyError, TypeError, ValueError) as error:
        raise CorruptCheckpointError(
            f"{run.checkpoints}: malformed progress record ({error!r})"
        ) from error
    learner = selection.fresh_train_state(config, selection.learner_key(config, 0))
    return leg_template(config, leg, learner)


def _saved_leg(config: TrainConfig, progress: RunProgress) -> Leg:
    """The leg whose runner a checkpoint with ``progress`` holds: at a leg boundary the
    one just finished, else the one in progress."""
    legs = config.legs
    index = progress.leg - 1 if progress.at_leg_boundary else progress.leg
    if not 0 <= index < len(legs):
        raise ValueError(f"leg {progress.leg} of {len(legs)}")
    return legs[index]


def _run_legs(session: Session, start: _Start) -> TrainResult:
    """The legs from ``start`` on, then the final policy (also at an early stop)."""
    try:
        try:
            train_state, learner, stopped = _walk_legs(session, start), session.chosen, False
        except StopRun as stop:
            train_state, learner, stopped = stop.runner.train_state, stop.candidate, True
        return _finish(session, train_state, learner, stopped)
    except RunWriteError as error:
        raise session.write_failed(error) from error


def _walk_legs(session: Session, start: _Start) -> TrainState:
    """Run the legs from ``start`` to the end; returns the last learner's state."""
    legs, progress = session.config.legs, session.progress
    runner, train_state = start.runner, start.train_state
    env_steps = jnp.zeros((), jnp.int32) if start.env_steps is None else start.env_steps
    for leg_index in range(progress.leg, len(legs)):
        if runner is None:
            runner = start_runner(session, leg_index, train_state, env_steps)
            first = legs[leg_index].start
        else:  # resumed inside this leg
            first = legs[leg_index].start + progress.leg_iteration
        runner = run_leg(session, leg_index, runner, first)
        train_state, env_steps, runner = runner.train_state, runner.env_steps, None
    return train_state


def _finish(session: Session, train_state: TrainState, learner: int, stopped: bool) -> TrainResult:
    """Keep the run's policy in ``final/`` and say how the run ended."""
    progress = session.progress
    extra: dict[str, Any] = {"iteration": progress.iteration, "candidate": learner}
    if stopped:
        extra["stopped_early"] = True
    final = session.run.path / "final"
    with writing(final):
        save_policy(final, train_state.ema_params, session.config, extra=extra)
    return TrainResult(
        session.run.path,
        train_state.ema_params,
        progress.iteration,
        progress.best_score,
        not stopped,
    )
