"""One leg of a run: its compiled PPO iteration, the runner it starts from, and its
iterations with everything that follows each one (log, validation, candidate keeping,
checkpoint, stop).

The jitted work is one PPO iteration (:func:`rvojax.ppo.make_iteration`); this module
steps it on the host, so a run can log, validate, checkpoint and stop at any iteration.
A :class:`Session` holds the collaborators a leg works with: the run's
:class:`~rvojax.training.progress.RunProgress`, the metrics log, the validator, the run
directory (checkpoints, policies) and the console.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import rvojax.training.selection as selection
from rvojax.config import Leg, TrainConfig
from rvojax.env import EnvParams, NavigationEnv, conditions_batch
from rvojax.networks import NetworkConfig
from rvojax.parallel import DataParallel, agree
from rvojax.policy import save_policy
from rvojax.ppo import (
    PPOConfig,
    Runner,
    TrainState,
    init_runner,
    init_train_state,
    make_iteration,
)
from rvojax.scenarios import Scenario
from rvojax.training.checkpoints import save_training_checkpoint
from rvojax.training.console import Clock, Console
from rvojax.training.metrics_log import MetricsLog, iteration_record
from rvojax.training.progress import RunProgress
from rvojax.training.run_dir import RunDirectory, RunWriteError, writing
from rvojax.training.validation import Results, validation_score

Array = jax.Array


class TrainingDiverged(RuntimeError):
    """Raised when losses or parameters become NaN/Inf; no checkpoint is written."""


class StopRun(Exception):
    """The run stops early (time or iteration limit) after a checkpoint of ``runner``,
    trained by ``candidate``."""

    def __init__(self, runner: Runner, candidate: int) -> None:
        super().__init__()
        self.runner, self.candidate = runner, candidate


# ---------------------------------------------------------------- compiled programs


# Compared and hashed by identity: _stage_program makes one per distinct stage, and its
# env_params may hold per-environment arrays (StageConfig.authors_envs).
@dataclasses.dataclass(frozen=True, eq=False)
class StageProgram:
    """A curriculum stage's simulator, settings and jitted ``iterate(runner) ->
    (runner, metrics)``."""

    env: NavigationEnv
    env_params: EnvParams
    ppo: PPOConfig
    iterate: Callable[[Runner], tuple[Runner, dict[str, Array]]]


def stage_program(config: TrainConfig, stage_index: int) -> StageProgram:
    """Stage ``stage_index``'s program; one compile per distinct stage in this process,
    shared by the candidates and by later runs of the same settings."""
    stage = config.stages[stage_index]
    return _stage_program(
        stage.scenario(),
        config.kappa,
        stage.env_params(config.env),
        config.network,
        stage.ppo(config.ppo),
        stage.authors_envs,
    )


@functools.lru_cache(maxsize=16)
def _stage_program(
    scenario: Scenario,
    kappa: int,
    env_params: EnvParams,
    network: NetworkConfig,
    ppo: PPOConfig,
    authors_envs: int,
) -> StageProgram:
    env = NavigationEnv(scenario, kappa)
    # Built here, not passed in: per-environment arrays are not hashable cache keys.
    env_params = conditions_batch(env_params, ppo.num_envs, authors_envs)
    return StageProgram(
        env, env_params, ppo, jax.jit(make_iteration(env, env_params, network, ppo))
    )


def entering_learner(config: TrainConfig, stage_index: int, train_state: TrainState) -> TrainState:
    """The learner stage ``stage_index`` starts with, given the one the stage before ended
    with: that one, or with the stage's ``restart_schedule`` a fresh learner at its
    moving-average parameters (new optimiser states, schedule iteration 0), the
    parameters a run keeps and a fine-tune from its result would start from."""
    stage = config.stages[stage_index]
    if not stage.restart_schedule:
        return train_state
    return init_train_state(stage.ppo(config.ppo), train_state.ema_params)


def leg_template(config: TrainConfig, leg: Leg, train_state: TrainState) -> Runner:
    """A Runner shaped like the ones of ``leg`` (values irrelevant: restore target)."""
    program = stage_program(config, leg.stage)
    return init_runner(program.env, program.env_params, program.ppo, train_state, jax.random.key(0))


# ------------------------------------------------------------------------ session


@dataclasses.dataclass
class Session:
    """One session of a run (from its start or a resume to its end or stop) and the
    collaborators the legs share. ``last_checkpoint`` is the iteration of the newest
    checkpoint on disk (None before the first). ``parallel``: the device mesh the
    iterations run on (None: one device, the plain jitted program)."""

    config: TrainConfig
    run: RunDirectory
    progress: RunProgress
    metrics: MetricsLog
    validate: Callable[[Any], Results]
    console: Console
    clock: Clock
    max_iterations: int | None = None
    last_checkpoint: int | None = None
    parallel: DataParallel | None = None

    @property
    def chosen(self) -> int | None:
        return selection.chosen(self.config, self.progress.candidate_scores)

    @property
    def writer(self) -> bool:
        """Whether this process writes policies (process 0 of a multi-process run)."""
        return self.parallel is None or self.parallel.writer

    def out_of_time(self) -> bool:
        """Past the run's wall-time limit, by process 0's clock (so that every process
        of a multi-process run stops at the same iteration)."""
        return self.config.max_minutes is not None and agree(
            self.clock.past(self.config.max_minutes)
        )

    def kept(self) -> str:
        """What a stopped session leaves behind, in one sentence."""
        if self.last_checkpoint is None:
            return (
                f"No checkpoint had been written yet: a new run, or --resume, starts "
                f"{self.run.path} over from iteration 0."
            )
        return (
            f"The last good checkpoint (iteration {self.last_checkpoint}) in "
            f"{self.run.checkpoints} is kept."
        )

    def write_failed(self, error: RunWriteError) -> RunWriteError:
        """``error`` with where the run stopped and what is kept."""
        again = (
            f" Continue with python train.py --resume {self.run.path} once it can be written."
            if self.last_checkpoint is not None
            else ""
        )
        return RunWriteError(
            f"{error}; training stopped at iteration {self.progress.iteration}. "
            f"{self.kept()}{again}"
        )

    def log_iteration(
        self, metrics: dict[str, Any], leg: Leg, learner: int, runner: Runner, seconds: float
    ) -> None:
        stage = self.config.stages[leg.stage]
        ppo = stage.ppo(self.config.ppo)
        entry = iteration_record(metrics, leg.stage, stage.num_robots)
        entry.update(
            candidate=learner,
            iteration=self.progress.iteration,
            wall_s=self.clock.stamp(),
            env_steps=int(runner.env_steps),
            robot_steps_per_s=ppo.num_envs * ppo.rollout_steps * stage.num_robots / seconds,
        )
        with writing(self.run.metrics):
            self.metrics.write(entry)
        self.console.iteration(
            entry, learner if selection.selecting(self.config) else None, self.progress.best
        )

    def validate_policy(self, runner: Runner, learner: int) -> float:
        """Validate the run's policy (the moving average, which is the learner's own
        parameters when ema_decay is 0); keep it as best/ if it beats the best so far
        (unless the run hands over its final policy: ``validation.keep``)."""
        config, progress = self.config, self.progress
        params = runner.train_state.ema_params
        results = self.validate(params)
        # Every process validates (deterministic); process 0's score decides for all.
        score = agree(validation_score(results))
        improved = score > progress.best_score
        if improved:
            progress.best_score = score
        if improved and self.writer and config.validation.keeps_best:
            with writing(self.run.path / "best"):
                save_policy(
                    self.run.path / "best",
                    params,
                    config,
                    extra={
                        "iteration": progress.iteration,
                        "candidate": learner,
                        "seed": config.seed + learner,
                        "validation": results,
                        "score": score,
                    },
                )
        record = {"iteration": progress.iteration, "candidate": learner}
        record.update(wall_s=self.clock.stamp(), validation=results, score=score, best=improved)
        with writing(self.run.metrics):
            self.metrics.write(record)
        summary = ", ".join(f"{k} robots {v['success_rate']:.2f}" for k, v in results.items())
        message = f"[it {progress.iteration}] validation success: {summary}"
        self.console.say(message + (" (best)" if improved else ""))
        return score

    def finish_candidate(self, learner: int, runner: Runner, score: float) -> None:
        """Keep candidate ``learner`` and its score; choose once every one is in."""
        config, scores = self.config, self.progress.candidate_scores
        with writing(self.run.candidates):
            selection.keep_candidate(self.run.candidates, config, learner, runner, score)
        scores.append(score)
        chosen = self.chosen
        if chosen is None:
            return
        with writing(self.run.metrics):
            self.metrics.write(
                {
                    "iteration": self.progress.iteration,
                    "wall_s": self.clock.stamp(),
                    "selection": selection.selection_record(config, scores, chosen),
                }
            )
        self.console.say(
            f"[it {self.progress.iteration}] selected candidate {chosen + 1} (seed "
            f"{config.seed + chosen}) of scores " + ", ".join(f"{s:.3f}" for s in scores)
        )

    def checkpoint(self, runner: Runner) -> None:
        self.progress.wall_s = self.clock.elapsed()
        record = self.progress.to_record(self.config)
        with writing(self.run.checkpoints):
            save_training_checkpoint(self.run.checkpoints, self.progress.iteration, runner, record)
        self.last_checkpoint = self.progress.iteration


# --------------------------------------------------------------------------- legs


def start_runner(
    session: Session, leg_index: int, train_state: TrainState | None, env_steps: Array
) -> Runner:
    """The runner leg ``leg_index`` starts from: fresh environments around the learner
    carried from the leg before (a new one at stage 1; restarted where the stage says so,
    :func:`entering_learner`), or, where the chosen candidate takes over, its learner
    (and, chosen inside a stage, its environments) as kept."""
    config = session.config
    leg = config.legs[leg_index]
    chosen = session.chosen
    key = selection.learner_key(config, selection.learner_of(leg, chosen))
    program = stage_program(config, leg.stage)
    if leg.stage == 0 or train_state is None:
        train_state = selection.fresh_train_state(config, key)
    takes_over = selection.takes_over(config.legs, leg_index)
    if takes_over and not leg.start:
        train_state = selection.restore_chosen(session.run.candidates, train_state, chosen)
    if not leg.start:
        train_state = entering_learner(config, leg.stage, train_state)
    runner = init_runner(
        program.env,
        program.env_params,
        program.ppo,
        train_state,
        jax.random.fold_in(key, leg.stage),
        env_steps,
    )
    if takes_over and leg.start:
        # The candidates stopped inside this stage: the chosen one goes on with its own
        # environments and key, as its seed's run would; the step count stays the run's.
        restored = selection.restore_chosen(session.run.candidates, runner, chosen)
        runner = restored.replace(env_steps=runner.env_steps)
    return runner


def describe_leg(config: TrainConfig, leg: Leg, learner: int) -> str:
    """The line announcing a leg."""
    stage = config.stages[leg.stage]
    end = leg.end(config.stages)
    who = (
        f", candidate {learner + 1}/{config.selection.candidates} (seed {config.seed + learner})"
        if selection.selecting(config)
        else ""
    )
    span = (
        f"{stage.iterations} iterations"
        if (leg.start, end) == (0, stage.iterations)
        else f"iterations {leg.start + 1}-{end} of {stage.iterations}"
    )
    return f"stage {leg.stage + 1}/{len(config.stages)}: {stage.describe()}, {span}{who}"


def run_leg(session: Session, leg_index: int, runner: Runner, first: int) -> Runner:
    """Iterations ``first, ..., end - 1`` of leg ``leg_index`` (stage iterations) from
    ``runner``; returns the runner at the leg's end.

    Raises:
      StopRun: a time or iteration limit was reached (after a checkpoint).
      TrainingDiverged: NaN/Inf in the metrics or parameters.
    """
    config = session.config
    leg = config.legs[leg_index]
    learner = selection.learner_of(leg, session.chosen)
    program = stage_program(config, leg.stage)
    if session.parallel is not None:
        runner = session.parallel.place(runner)
        iterate = session.parallel.iteration(program.iterate, runner)
        program = dataclasses.replace(program, iterate=iterate)
    session.console.log(describe_leg(config, leg, learner))
    for in_leg in range(first, leg.end(config.stages)):
        runner = _iteration(session, program, leg_index, in_leg, runner)
    return runner


def _finite(tree: Any) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


def _iteration(
    session: Session, program: StageProgram, leg_index: int, in_leg: int, runner: Runner
) -> Runner:
    """One PPO iteration (stage iteration ``in_leg``) and what follows it."""
    config, progress = session.config, session.progress
    leg = config.legs[leg_index]
    learner = selection.learner_of(leg, session.chosen)
    t0 = time.perf_counter()
    runner, metrics = program.iterate(runner)
    metrics = jax.device_get(metrics)
    seconds = time.perf_counter() - t0
    last_in_leg = in_leg + 1 == leg.end(config.stages)
    progress.advance(leg_index, in_leg + 1 - leg.start, last_in_leg)
    finite = all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values())
    if not (finite and _finite(runner.train_state.params)):
        raise TrainingDiverged(
            f"NaN/Inf at iteration {progress.iteration} (stage {leg.stage + 1}); "
            f"stopping. {session.kept()}"
        )
    session.log_iteration(metrics, leg, learner, runner, seconds)
    every = config.validation.every
    if last_in_leg or (every and progress.iteration % every == 0):
        score = session.validate_policy(runner, learner)
        if last_in_leg and selection.ends_candidate(config, leg_index):
            # Kept before the checkpoint that records the score, so a resumed run
            # always finds the learners it may choose.
            session.finish_candidate(learner, runner, score)
    out_of_time = session.out_of_time()
    limit = session.max_iterations
    stop_here = limit is not None and progress.iteration >= limit
    if last_in_leg or progress.iteration % config.checkpoint_every == 0 or out_of_time or stop_here:
        session.checkpoint(runner)
    if out_of_time:
        session.console.log(
            f"time limit of {config.max_minutes} min reached at iteration {progress.iteration}"
        )
    if out_of_time or stop_here:
        raise StopRun(runner, learner)
    return runner
