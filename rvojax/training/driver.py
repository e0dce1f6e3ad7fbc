""":func:`train`: a run's legs in order, from a fresh start or a resume, into its run
directory (layout: :mod:`rvojax.training`)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

import rvojax.training.selection as selection
from rvojax.config import Leg, TrainConfig
from rvojax.parallel import DataParallel, barrier, to_host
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
    devices: int | str | None = None,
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
      devices: where the iterations run: None or 1, one device (the plain jitted
        program); ``N``, data-parallel over the first N devices; ``"all"``, over every
        device (of every process: the default of a multi-process run, see
        :func:`rvojax.parallel.initialize_distributed`). An execution choice, not part
        of the config: a run may be resumed on another count, and the floats agree with
        the single-device run's to float tolerance. Every stage's ``num_envs`` must be
        divisible by it. In a multi-process run, process 0 writes the logs, policies
        and config; every process writes its part of the checkpoints, so ``run_dir``
        must be on a filesystem every process sees.

    Raises:
      TrainingDiverged: on NaN/Inf (the last good checkpoint is kept).
      RunWriteError: the run directory refused a write (the last good checkpoint is kept).
      CheckpointError: on an incompatible checkpoint, or every one damaged, when resuming;
        an ``init_policy`` that is missing or has another architecture.
      ConfigError: a directory that holds a run (fresh), or is being trained; a
        device count that is not available or does not divide ``num_envs``.
    """
    if max_iterations is not None and max_iterations < 1:
        raise ConfigError(f"max_iterations must be >= 1, got {max_iterations}")
    if config.init_policy is not None:
        selection.initial_policy_params(config)  # a missing or mismatched policy: before any work
    parallel = DataParallel.create(devices, config)
    writer = parallel is None or parallel.writer
    run = RunDirectory(Path(run_dir))
    if resume:
        require_directory(run.path)
    elif writer:
        run.create()
    with run.locked() if writer else contextlib.nullcontext():
        start = _open_every_process(run, config, resume, log, writer)
        metrics, console = _outputs(run, config, start, writer, progress, tensorboard, log)
        try:
            session = Session(
                config,
                run,
                start.progress,
                metrics,
                _validator(config, parallel),
                console,
                Clock(start.progress.wall_s),
                max_iterations,
                start.last_checkpoint,
                parallel,
            )
            return _run_legs(session, start)
        finally:
            console.close()
            metrics.close()


def _outputs(
    run: RunDirectory,
    config: TrainConfig,
    start: _Start,
    writer: bool,
    progress: bool,
    tensorboard: bool,
    log: Callable[[str], None],
) -> tuple[MetricsLog, Console]:
    """The session's metrics log and console; the processes other than process 0 of a
    multi-process run write and show nothing."""
    with writing(run.metrics):
        metrics = MetricsLog(run.metrics if writer else Path(os.devnull), tensorboard and writer)
    done = start.progress.iteration
    console = Console(
        log if writer else _silent, config.total_iterations, done, bar=progress and writer
    )
    return metrics, console


def _silent(message: str) -> None:
    """The log of the processes other than process 0: they show nothing."""


def _validator(config: TrainConfig, parallel: DataParallel | None) -> Callable[[Any], Any]:
    """The run's validator; a data-parallel run's takes the replicated global
    parameters, and validates a host copy of them on this process's own device."""
    validate = make_validator(config)
    if parallel is None:
        return validate
    return lambda params: validate(to_host(params))


def _open_every_process(
    run: RunDirectory, config: TrainConfig, resume: bool, log, writer: bool
) -> _Start:
    """Where the session starts, on every process: process 0 claims the directory
    (moving damaged checkpoints aside, trimming the log), then the other processes
    read the same start without writing or saying anything."""
    start = _open(run, config, resume, log) if writer else None
    barrier("rvojax.training.driver:open")
    return start if writer else _open(run, config, resume, _silent, writer=False)


def _open(run: RunDirectory, config: TrainConfig, resume: bool, log, writer=True) -> _Start:
    """Claim the (locked) directory and find where the session starts (``writer``
    False: only find it, for a process other than process 0)."""
    if not resume:
        if writer:
            open_fresh(run, config, log)
        return _Start(RunProgress())
    if not run.checkpoint_steps():
        if writer:
            open_restart(run, config, log)
        return _Start(RunProgress())
    template_of = functools.partial(_template_for, config, run)
    step, state, record = restore_newest_good(run.checkpoints, template_of, log)
    progress = RunProgress.from_record(record)
    if writer:
        _drop_repeated(run, progress)
    recorded = config_from_record(record, str(run.checkpoints))
    if recorded != config:  # extended (--extend-iterations, --max-minutes)
        if writer:
            run.write_config(config)
        _reopen_last_leg(config, recorded, progress, log)
    if progress.at_leg_boundary:
        return _Start(progress, None, state.train_state, state.env_steps, step)
    return _Start(progress, runner=state, last_checkpoint=step)


def _drop_repeated(run: RunDirectory, progress: RunProgress) -> None:
    """A session killed after its last checkpoint logged (and kept candidates for)
    iterations that this one repeats: drop them."""
    with writing(run.metrics):
        drop_records_after(run.metrics, progress.iteration)
    with writing(run.candidates):
        selection.drop_candidates_from(run.candidates, len(progress.candidate_scores))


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
            if _limit_reached(session):  # resumed at or past --max-iterations: train nothing
                (train_state, learner), stopped = _restored(session, start), True
            else:
                train_state, learner, stopped = _walk_legs(session, start), session.chosen, False
        except StopRun as stop:
            train_state, learner, stopped = stop.runner.train_state, stop.candidate, True
        return _finish(session, train_state, learner, stopped)
    except RunWriteError as error:
        raise session.write_failed(error) from error


def _limit_reached(session: Session) -> bool:
    """Whether an unfinished run already stands at its iteration limit."""
    limit, progress = session.max_iterations, session.progress
    unfinished = progress.leg < len(session.config.legs)
    return limit is not None and unfinished and progress.iteration >= limit


def _restored(session: Session, start: _Start) -> tuple[TrainState, int]:
    """The resumed learner's state and index, as the checkpoint holds them."""
    leg = _saved_leg(session.config, session.progress)
    state = start.runner.train_state if start.runner is not None else start.train_state
    return state, selection.learner_of(leg, session.chosen)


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
    params = train_state.ema_params
    if session.writer:
        with writing(final):
            save_policy(final, params, session.config, extra=extra)
    if session.parallel is not None:  # global arrays: a process-local copy
        params = jax.tree.map(jnp.asarray, to_host(params))
    return TrainResult(
        session.run.path,
        params,
        progress.iteration,
        progress.best_score,
        not stopped,
    )
