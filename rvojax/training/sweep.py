"""Many learners in one compiled program: :func:`train_sweep` trains every point of a
:class:`~rvojax.training.grid.SweepGrid` (seeds x learning-rate scale x entropy weight x
reward constants) through the whole curriculum of one config, in lockstep.

Each curriculum stage compiles one program: the stage's PPO iteration
(:func:`rvojax.ppo.make_iteration`) ``vmap``-ped over the learners' stacked
:class:`~rvojax.ppo.Runner` s and :class:`~rvojax.ppo.LearnerHypers`, so L learners cost
one compile and one call per iteration. Learner ``l`` is, by construction, the single run
:func:`~rvojax.training.grid.point_config` of its point: the same keys, parameters and
environments, so the sweep equals its learners run one by one within float rounding
(tested). Validation runs every learner's held-out episodes in one program too.

On 2 CPU cores a vmapped program is not faster than its learners one after another (one
learner already keeps both cores busy, and a batched ``lax.cond`` runs both branches:
BENCHMARKS.md "Scaling"); it pays on accelerators, and it is one compile and one
directory for a whole grid anywhere.

A sweep directory holds::

    config.json          the shared TrainConfig
    sweep.json           the grid; after the run, every learner's result
    metrics.jsonl        one record per learner per iteration (field ``learner``), and
                         validation records
    checkpoints/<it>/    orbax: every learner's whole training state (resume is bit-exact)
    learners/<l>/best/   learner l's best policy by validation (policy.npz)
    learners/<l>/final/  learner l's policy at the end of the run
    results.md           the results table
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import rvojax.training.selection as selection
from rvojax.config import TrainConfig
from rvojax.policy import CheckpointError, save_policy
from rvojax.ppo import LearnerHypers, Runner, init_runner
from rvojax.serialization import to_dict
from rvojax.training.checkpoints import restore_newest_good, save_training_checkpoint
from rvojax.training.console import Clock, Console
from rvojax.training.grid import Point, SweepGrid, describe, point_config
from rvojax.training.legs import StageProgram, TrainingDiverged, entering_learner, stage_program
from rvojax.training.metrics_log import MetricsLog, drop_records_after, iteration_record
from rvojax.training.run_dir import RunDirectory, config_from_record, open_fresh, writing
from rvojax.training.validation import Results, make_population_validator, validation_score
from rvojax.validation import ConfigError

Array = jax.Array
SWEEP_FILE = "sweep.json"
RESULTS_FILE = "results.md"


@dataclasses.dataclass
class SweepProgress:
    """Where a sweep stands: ``stage_iteration`` iterations of ``stage`` done (a stage
    boundary: 0 of the next), ``iteration`` in all, each learner's best score so far and
    the iteration it was reached at."""

    stage: int = 0
    stage_iteration: int = 0
    iteration: int = 0
    best_scores: list[float] = dataclasses.field(default_factory=list)
    best_iterations: list[int | None] = dataclasses.field(default_factory=list)
    wall_s: float = 0.0

    def to_record(self, config: TrainConfig, grid: SweepGrid) -> dict[str, Any]:
        record = dataclasses.asdict(self)
        record["best_scores"] = [None if s == -math.inf else s for s in self.best_scores]
        return {**record, "config": to_dict(config), "sweep": grid.to_record()}

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> SweepProgress:
        names = [f.name for f in dataclasses.fields(cls)]
        values = {name: record[name] for name in names}
        values["best_scores"] = [-math.inf if s is None else s for s in values["best_scores"]]
        return cls(**values)


@dataclasses.dataclass
class SweepResult:
    """What :func:`train_sweep` returns: per learner its point, best score and iteration,
    and its policy at the end (stacked parameters, leading axis = learner)."""

    run_dir: Path
    points: list[Point]
    best_scores: list[float]
    best_iterations: list[int | None]
    params: Any
    iterations: int
    completed: bool


# ----------------------------------------------------------------- programs, hypers


def _population_program(config: TrainConfig, stage_index: int) -> Callable:
    """``iterate(runners, hypers) -> (runners, metrics)`` of stage ``stage_index`` for
    stacked learners; one compile per distinct stage in this process."""
    return _vmapped(stage_program(config, stage_index).iterate)


@functools.lru_cache(maxsize=16)
def _vmapped(iterate: Callable) -> Callable:
    return jax.jit(jax.vmap(iterate))


def stage_hypers(config: TrainConfig, points: list[Point], stage_index: int) -> LearnerHypers:
    """Every learner's :class:`LearnerHypers` in stage ``stage_index``, stacked."""

    def hypers(point: Point) -> LearnerHypers:
        own = point_config(config, point)
        stage = own.stages[stage_index]
        return LearnerHypers.of(
            stage.ppo(own.ppo), stage.env_params(own.env), float(point.get("lr_scale", 1.0))
        )

    return _stack([hypers(point) for point in points])


def _stack(trees: list[Any]) -> Any:
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def _learner(tree: Any, index: int) -> Any:
    return jax.tree.map(lambda x: x[index], tree)


def stage_runners(
    config: TrainConfig, points: list[Point], stage_index: int, carried: Runner | None
) -> Runner:
    """The stacked runners stage ``stage_index`` starts from: fresh environments around
    each learner carried from the stage before (new learners at stage 1), drawn from the
    learner's root key exactly as its single run draws them."""
    seeds = jnp.asarray([point_config(config, point).seed for point in points])
    keys = jax.vmap(jax.random.key)(seeds)
    if carried is None:
        train_states = _fresh_learners(config)(keys)
        env_steps = jnp.zeros(len(points), jnp.int32)
    else:
        train_states = jax.vmap(lambda state: entering_learner(config, stage_index, state))(
            carried.train_state
        )
        env_steps = carried.env_steps
    return _runner_builder(config, stage_index)(train_states, keys, env_steps)


@functools.lru_cache(maxsize=16)
def _fresh_learners(config: TrainConfig) -> Callable:
    """``keys -> stacked TrainStates`` (jitted: the learners differ only in their key)."""
    return jax.jit(jax.vmap(lambda key: selection.fresh_train_state(config, key)))


def _runner_builder(config: TrainConfig, stage_index: int) -> Callable:
    """``(train_states, keys, env_steps) -> stacked Runners`` of a stage, jitted (the
    resets computed op by op cost more than their compile); stages of the same settings
    share the program (the stage index is an argument)."""
    build = _build_runners(stage_program(config, stage_index))
    return lambda train_states, keys, env_steps: build(train_states, keys, env_steps, stage_index)


@functools.lru_cache(maxsize=16)
def _build_runners(program: StageProgram) -> Callable:
    def build(train_state, key, env_steps, stage_index):
        return init_runner(
            program.env,
            program.env_params,
            program.ppo,
            train_state,
            jax.random.fold_in(key, stage_index),
            env_steps,
        )

    return jax.jit(jax.vmap(build, in_axes=(0, 0, 0, None)))


# ------------------------------------------------------------------------ session


@dataclasses.dataclass
class _Sweep:
    """One session of a sweep and what its iterations share."""

    config: TrainConfig
    grid: SweepGrid
    run: RunDirectory
    progress: SweepProgress
    metrics: MetricsLog
    validate: Callable[[Any], list[Results]]
    console: Console
    clock: Clock
    max_iterations: int | None

    @property
    def points(self) -> list[Point]:
        return self.grid.points()

    def learner_dir(self, index: int) -> Path:
        return self.run.path / "learners" / str(index)

    def log_iteration(self, metrics: dict[str, Any], stage: int, seconds: float) -> None:
        spec = self.config.stages[stage]
        ppo = spec.ppo(self.config.ppo)
        robot_steps = ppo.num_envs * ppo.rollout_steps * spec.num_robots * len(self.points)
        entries = []
        for index in range(len(self.points)):
            entry = iteration_record(_learner(metrics, index), stage, spec.num_robots)
            entry.update(learner=index, iteration=self.progress.iteration)
            entry.update(wall_s=self.clock.stamp(), robot_steps_per_s=robot_steps / seconds)
            entries.append(entry)
        with writing(self.run.metrics):
            for entry in entries:
                self.metrics.write(entry)
        self.console.iteration(_mean_entry(entries), None, _best(self.progress.best_scores))

    def validate_learners(self, runners: Runner) -> None:
        """Validate every learner's moving-average policy; keep each one's best (unless
        the run hands over its final policies: ``validation.keep``)."""
        progress, points = self.progress, self.points
        params = runners.train_state.ema_params
        for index, results in enumerate(self.validate(params)):
            score = validation_score(results)
            improved = score > progress.best_scores[index]
            if improved:
                progress.best_scores[index] = score
                progress.best_iterations[index] = progress.iteration
            if improved and self.config.validation.keeps_best:
                with writing(self.learner_dir(index) / "best"):
                    save_policy(
                        self.learner_dir(index) / "best",
                        _learner(params, index),
                        point_config(self.config, points[index]),
                        extra={
                            "iteration": progress.iteration,
                            "learner": index,
                            "point": points[index],
                            "validation": results,
                            "score": score,
                        },
                    )
            record = {"iteration": progress.iteration, "learner": index, "validation": results}
            record.update(score=score, best=improved, wall_s=self.clock.stamp())
            with writing(self.run.metrics):
                self.metrics.write(record)
        scores = ", ".join(f"{s:.2f}" for s in progress.best_scores)
        self.console.say(f"[it {progress.iteration}] best validation scores: {scores}")

    def checkpoint(self, runners: Runner) -> None:
        self.progress.wall_s = self.clock.elapsed()
        record = self.progress.to_record(self.config, self.grid)
        with writing(self.run.checkpoints):
            save_training_checkpoint(self.run.checkpoints, self.progress.iteration, runners, record)


def _mean_entry(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """The progress bar's numbers: every learner's mean (rates over learners whose
    iteration ended an episode)."""

    def mean(key: str) -> float | None:
        values = [e[key] for e in entries if e[key] is not None]
        return float(np.mean(values)) if values else None

    return {
        "stage": entries[0]["stage"],
        "success_rate": mean("success_rate"),
        "collision_rate": mean("collision_rate"),
        "mean_reward": mean("mean_reward"),
        "robot_steps_per_s": entries[0]["robot_steps_per_s"],
    }


def _best(scores: list[float]) -> float | None:
    finite = [s for s in scores if s > -math.inf]
    return float(np.mean(finite)) if finite else None


def _finite(tree: Any) -> np.ndarray:
    """``(L,)`` bool: every leaf of each learner is finite."""
    leaves = [np.asarray(x).reshape(x.shape[0], -1) for x in jax.tree.leaves(tree)]
    return np.all([np.isfinite(x).all(axis=1) for x in leaves], axis=0)


class _Stop(Exception):
    def __init__(self, runners: Runner) -> None:
        super().__init__()
        self.runners = runners


def _iteration(sweep: _Sweep, program: Callable, hypers: LearnerHypers, runners: Runner):
    """One PPO iteration of every learner, then log, validation, checkpoint, stop."""
    config, progress = sweep.config, sweep.progress
    stage = progress.stage
    t0 = time.perf_counter()
    runners, metrics = program(runners, hypers)
    metrics = jax.device_get(metrics)
    seconds = time.perf_counter() - t0
    progress.iteration += 1
    progress.stage_iteration += 1
    finite = _finite(metrics) & _finite(runners.train_state.params)
    if not finite.all():
        bad = ", ".join(str(i) for i in np.flatnonzero(~finite))
        raise TrainingDiverged(
            f"NaN/Inf at iteration {progress.iteration} (stage {stage + 1}) in learner(s) "
            f"{bad}; stopping. The last checkpoint in {sweep.run.checkpoints} is kept."
        )
    sweep.log_iteration(metrics, stage, seconds)
    last_in_stage = progress.stage_iteration == config.stages[stage].iterations
    every = config.validation.every
    if last_in_stage or (every and progress.iteration % every == 0):
        sweep.validate_learners(runners)
    out_of_time = sweep.clock.past(config.max_minutes)
    limit = sweep.max_iterations
    stop_here = limit is not None and progress.iteration >= limit
    if (
        last_in_stage
        or progress.iteration % config.checkpoint_every == 0
        or out_of_time
        or stop_here
    ):
        sweep.checkpoint(runners)
    if out_of_time or stop_here:
        raise _Stop(runners)
    return runners


def _walk_stages(sweep: _Sweep, runners: Runner | None, carried: Runner | None) -> Runner:
    """The stages from the sweep's progress on; returns the last stage's runners."""
    config, progress, points = sweep.config, sweep.progress, sweep.points
    for stage in range(progress.stage, len(config.stages)):
        progress.stage = stage
        if runners is None:
            progress.stage_iteration = 0
            runners = stage_runners(config, points, stage, carried)
        program = _population_program(config, stage)
        hypers = stage_hypers(config, points, stage)
        spec = config.stages[stage]
        sweep.console.log(
            f"stage {stage + 1}/{len(config.stages)}: {len(points)} learners, "
            f"{spec.describe()}, "
            f"iterations {progress.stage_iteration + 1}-{spec.iterations}"
        )
        while progress.stage_iteration < spec.iterations:
            runners = _iteration(sweep, program, hypers, runners)
        carried, runners = runners, None
    progress.stage, progress.stage_iteration = len(config.stages), 0
    return carried


# ---------------------------------------------------------------------- the driver


def train_sweep(
    config: TrainConfig,
    grid: SweepGrid,
    run_dir: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    max_iterations: int | None = None,
    log: Callable[[str], None] = print,
) -> SweepResult:
    """Train every point of ``grid`` through ``config``'s curriculum in one program per
    stage, into ``run_dir`` (layout: module docstring); or resume it (``config`` and
    ``grid`` must equal the stored ones: :func:`stored_sweep`).

    ``config.selection`` is not used: every learner trains every stage. ``max_iterations``
    stops (with a checkpoint) after that many iterations in all, e.g. to split a sweep
    across sessions.

    Raises:
      TrainingDiverged: NaN/Inf in a learner (the last checkpoint is kept).
      RunWriteError: the directory refused a write.
      CheckpointError: resuming a damaged or different sweep; a missing or mismatched
        ``init_policy``.
      ConfigError: a fresh sweep into a directory that holds a run.
    """
    if max_iterations is not None and max_iterations < 1:
        raise ConfigError(f"max_iterations must be >= 1, got {max_iterations}")
    if config.init_policy is not None:
        selection.initial_policy_params(config)  # a missing or mismatched policy: before any work
    run = RunDirectory(Path(run_dir))
    if not resume:
        run.create()
    elif not run.path.is_dir():
        raise CheckpointError(f"{run.path}: no sweep to resume (no such directory)")
    with run.locked():
        start, runners = _open(run, config, grid, resume, log)
        with writing(run.metrics):
            metrics = MetricsLog(run.metrics)
        total = sum(stage.iterations for stage in config.stages)
        console = Console(log, total, start.iteration, progress)
        sweep = _Sweep(
            config,
            grid,
            run,
            start,
            metrics,
            make_population_validator(config),
            console,
            Clock(start.wall_s),
            max_iterations,
        )
        try:
            return _run(sweep, runners)
        finally:
            console.close()
            metrics.close()


def _open(
    run: RunDirectory, config: TrainConfig, grid: SweepGrid, resume: bool, log
) -> tuple[SweepProgress, Runner | None]:
    """The progress (and, inside a stage or at its end, the runners) to start from."""
    fresh = SweepProgress(best_scores=[-math.inf] * grid.size, best_iterations=[None] * grid.size)
    if not resume or not run.checkpoint_steps():
        if resume:
            log(f"{run.path} has no checkpoint yet: starting the sweep over")
            run.clear_attempt()
            with writing(run.path / "learners"):
                shutil.rmtree(run.path / "learners", ignore_errors=True)
        open_fresh(run, config, log)
        _write_sweep_file(run, grid, None)
        return fresh, None
    _, runners, record = restore_newest_good(
        run.checkpoints, functools.partial(_template_for, config, grid, run), log
    )
    progress = SweepProgress.from_record(record)
    with writing(run.metrics):
        drop_records_after(run.metrics, progress.iteration)
    return progress, runners


def _template_for(
    config: TrainConfig, grid: SweepGrid, run: RunDirectory, record: dict[str, Any]
) -> Runner:
    """Stacked runners shaped like those a checkpoint ``record`` holds."""
    where = str(run.checkpoints)
    if "sweep" not in record:
        raise CheckpointError(f"{where}: a single run's checkpoint, not a sweep's")
    if (
        config_from_record(record, where) != config
        or SweepGrid.from_record(record["sweep"]) != grid
    ):
        raise CheckpointError(
            f"{where}: written by another config or grid; resume with the stored ones "
            "(python train.py --resume DIR)"
        )
    return stage_runners(config, grid.points(), int(record["stage"]), None)


def _run(sweep: _Sweep, runners: Runner | None) -> SweepResult:
    progress = sweep.progress
    carried = None
    if (
        runners is not None
        and progress.stage_iteration == sweep.config.stages[progress.stage].iterations
    ):
        carried, runners = runners, None  # stopped at a stage's end
        progress.stage, progress.stage_iteration = progress.stage + 1, 0
    try:
        final, completed = _walk_stages(sweep, runners, carried), True
    except _Stop as stop:
        final, completed = stop.runners, False
    return _finish(sweep, final, completed)


def _finish(sweep: _Sweep, runners: Runner, completed: bool) -> SweepResult:
    """Every learner's final policy, the results table and ``sweep.json``."""
    progress, points = sweep.progress, sweep.points
    params = runners.train_state.ema_params
    for index, point in enumerate(points):
        with writing(sweep.learner_dir(index) / "final"):
            save_policy(
                sweep.learner_dir(index) / "final",
                _learner(params, index),
                point_config(sweep.config, point),
                extra={"iteration": progress.iteration, "learner": index, "point": point},
            )
    result = SweepResult(
        sweep.run.path,
        points,
        list(progress.best_scores),
        list(progress.best_iterations),
        params,
        progress.iteration,
        completed,
    )
    _write_sweep_file(sweep.run, sweep.grid, result)
    table = results_table(result)
    with writing(sweep.run.path / RESULTS_FILE):
        (sweep.run.path / RESULTS_FILE).write_text(table + "\n")
    sweep.console.say(table)
    return result


def results_table(result: SweepResult) -> str:
    """Markdown: one row per learner (point, best validation score, its iteration), and
    the spread (median, min, max) of the best scores."""
    rows = ["| learner | point | best score | at iteration |", "|---|---|---|---|"]
    for index, point in enumerate(result.points):
        score, at = result.best_scores[index], result.best_iterations[index]
        shown = "-" if score == -math.inf else f"{score:.3f}"
        rows.append(f"| {index} | {describe(point)} | {shown} | {'-' if at is None else at} |")
    finite = [s for s in result.best_scores if s > -math.inf]
    if finite:
        rows.append(
            f"\nbest scores over {len(finite)} learners: median {np.median(finite):.3f}, "
            f"min {min(finite):.3f}, max {max(finite):.3f}"
        )
    return "\n".join(rows)


def _write_sweep_file(run: RunDirectory, grid: SweepGrid, result: SweepResult | None) -> None:
    data: dict[str, Any] = {"grid": grid.to_record(), "points": grid.points()}
    if result is not None:
        data["completed"] = result.completed
        data["iterations"] = result.iterations
        data["results"] = [
            {
                "learner": i,
                "point": p,
                "best_score": s if s > -math.inf else None,
                "best_iteration": b,
            }
            for i, (p, s, b) in enumerate(
                zip(result.points, result.best_scores, result.best_iterations, strict=True)
            )
        ]
    path = run.path / SWEEP_FILE
    with writing(path):
        tmp = path.with_name(SWEEP_FILE + ".tmp")
        tmp.write_text(json.dumps(data, indent=2))
        tmp.replace(path)


def is_sweep(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a sweep (rather than a single run)."""
    return (Path(run_dir) / SWEEP_FILE).is_file()


def stored_sweep(run_dir: str | Path) -> tuple[TrainConfig, SweepGrid]:
    """The config and grid of the sweep in ``run_dir``, for ``--resume``."""
    run = RunDirectory(Path(run_dir))
    try:
        grid = SweepGrid.from_record(json.loads((run.path / SWEEP_FILE).read_text())["grid"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise CheckpointError(f"{run.path / SWEEP_FILE}: unreadable ({error})") from error
    return run.read_config(), grid
