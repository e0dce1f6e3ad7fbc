"""The training driver: curriculum, validation, checkpoints, resume, logging, CLI.

``python train.py`` (or ``python -m rvojax.train``) runs the ``default`` preset into
``runs/default``. The jitted work is one PPO iteration (:func:`rvojax.ppo.make_iteration`);
this module walks the curriculum stages around it on the host, so it can log, validate,
checkpoint and stop at any iteration. With ``TrainConfig.selection`` it first walks the
leading stages once per candidate learner (seeds ``seed``, ``seed + 1``, ...) and continues
only the one that validates best at their end (:attr:`TrainConfig.legs` is the order).
A run directory holds::

    config.json          the full TrainConfig
    metrics.jsonl        one JSON object per iteration, plus validation records
    checkpoints/<it>/    orbax: the whole training state (resume is bit-exact)
    candidates/<c>/      with candidate selection: each candidate's learner (and, chosen
                         inside a stage, its environments) at the selection, the chosen
                         one continued from here
    best/policy.npz      the policy with the best validation score so far
    final/policy.npz     the policy at the end of the run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.checkpoint import (
    CheckpointError,
    Policy,
    PolicyController,
    latest_checkpoint_step,
    make_act,
    read_checkpoint_record,
    restore_training_checkpoint,
    save_policy,
    save_training_checkpoint,
)
from rvojax.config import PRESETS, Leg, TrainConfig, preset
from rvojax.env import EnvParams, NavigationEnv
from rvojax.networks import ActorCritic, init_params
from rvojax.ppo import Runner, init_runner, init_train_state, make_iteration
from rvojax.rollout import run_episodes
from rvojax.scenarios import CircleScenario, RandomScenario
from rvojax.serialization import from_dict, replace_path, to_dict
from rvojax.validation import ConfigError

Array = jax.Array


class TrainingDiverged(RuntimeError):
    """Raised when losses or parameters become NaN/Inf; no checkpoint is written."""


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns (``params``: the run's policy, i.e. the parameters'
    moving average, which is the learner's own parameters when ``ema_decay`` is 0)."""

    run_dir: Path
    params: Any
    iterations: int
    best_score: float
    completed: bool


def make_validator(config: TrainConfig) -> Callable[[Any], dict[str, dict[str, float]]]:
    """``validate(params) -> {robots: {success_rate, collision_rate, travel_time_mean,
    avg_speed_mean}}`` on the paper's protocol (deterministic action, true-contact
    collisions, 300 steps) over the held-out validation seeds; compiled once."""
    val = config.validation
    network = ActorCritic(config.network)
    env_params = EnvParams.evaluation(action_scale=config.env.action_scale)
    runs = {}
    for robots in val.robots:
        scenario = (
            CircleScenario(num_robots=robots)
            if val.scenario == "circle"
            else RandomScenario(num_robots=robots)
        )
        env = NavigationEnv(scenario, config.kappa)

        def run(params, keys, env=env):
            controller = _ParamsController(network, params)
            return run_episodes(env, env_params, controller, keys)[0]

        runs[robots] = jax.jit(run)

    def validate(params: Any) -> dict[str, dict[str, float]]:
        results = {}
        for robots, run in runs.items():
            keys = jax.random.split(jax.random.key(val.seed + robots), val.episodes)
            stats = jax.device_get(run(params, keys))
            ok = stats.success
            results[str(robots)] = {
                "success_rate": float(np.mean(ok)),
                "collision_rate": float(np.mean(stats.collision)),
                "travel_time_mean": float(np.mean(stats.travel_steps[ok])) if ok.any() else None,
                "avg_speed_mean": float(np.mean(stats.mean_speed)),
            }
        return results

    return validate


@dataclasses.dataclass(frozen=True, eq=False)
class _ParamsController:
    """Deterministic controller over explicit (traced) params, for validation."""

    network: ActorCritic
    params: Any
    name: str = "validation"

    def __call__(self, key, obs, state, env_params):
        return self.network.apply(self.params, obs, method=ActorCritic.action_mean)


def validation_score(results: dict[str, dict[str, float]]) -> float:
    """Mean success rate over the validation settings (the best-checkpoint criterion)."""
    return float(np.mean([r["success_rate"] for r in results.values()]))


def _finite(tree: Any) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


class _MetricsLog:
    def __init__(self, path: Path, tensorboard: bool) -> None:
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
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.writer is not None:
            step = record.get("iteration", 0)
            for key, value in _scalars(record):
                self.writer.add_scalar(key, value, step)

    def close(self) -> None:
        self.file.close()
        if self.writer is not None:
            self.writer.close()


def _scalars(record: dict[str, Any], prefix: str = ""):
    for key, value in record.items():
        if isinstance(value, dict):
            yield from _scalars(value, f"{prefix}{key}/")
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and value is not None:
            yield prefix + key, value


def _iteration_record(metrics: dict[str, Any], stage: int, robots: int) -> dict[str, Any]:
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
    for key in (
        "policy_loss",
        "value_loss",
        "entropy",
        "approx_kl",
        "clip_fraction",
        "update_epochs",
        "samples",
    ):
        record[key] = float(metrics[key])
    return record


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
      run_dir: output directory; a fresh run refuses a directory that already holds a
        run, so nothing is overwritten.
      resume: continue from the latest checkpoint in ``run_dir``.
      progress: show a progress bar.
      tensorboard: also write TensorBoard scalars (needs tensorboardX).
      max_iterations: stop (with a checkpoint) after this many iterations of the whole
        run in total, e.g. to split a run across sessions.
      log: where to print messages.

    Raises:
      TrainingDiverged: on NaN/Inf (the last good checkpoint is kept).
      CheckpointError: on a missing/corrupt/incompatible checkpoint when resuming.
    """
    run_dir = Path(run_dir)
    checkpoints = run_dir / "checkpoints"
    legs = config.legs
    selecting = config.selection.candidates > 1
    start_leg, start_in_leg, done_iterations = 0, 0, 0
    best_score, elapsed_before, record = -math.inf, 0.0, None
    # Validation scores of the candidates that have finished the selection stages.
    scores: list[float] = []
    if resume:
        _, record = read_checkpoint_record(checkpoints)
        stored = from_dict(TrainConfig, record["config"])
        if stored != config:
            raise CheckpointError(
                f"{run_dir}: the checkpoint was written by a different config; resume with "
                "the stored config (python train.py --resume DIR, without other options)"
            )
        # Records written before candidate selection existed count stages, which were
        # then the legs.
        start_leg = record.get("leg", record.get("stage"))
        start_in_leg = record.get("leg_iteration", record.get("stage_iteration"))
        scores = list(record.get("candidate_scores", []))
        done_iterations, elapsed_before = record["iteration"], record["wall_s"]
        best_score = record["best_score"] if record["best_score"] is not None else -math.inf
    else:
        if (run_dir / "config.json").exists() or latest_checkpoint_step(checkpoints) is not None:
            raise ConfigError(
                f"{run_dir} already holds a run; use --resume {run_dir} to continue it or "
                "--out to choose another directory"
            )
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(to_dict(config), indent=2))

    _lock_run(run_dir)
    if resume:
        _drop_records_after(run_dir / "metrics.jsonl", done_iterations)
    metrics_log = _MetricsLog(run_dir / "metrics.jsonl", tensorboard)
    validate = make_validator(config)
    total = config.total_iterations
    wall_start = time.perf_counter() - elapsed_before
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=done_iterations, unit="it", dynamic_ncols=True)

    if not selecting:
        chosen = 0
    else:
        chosen = _chosen_candidate(scores) if len(scores) == config.selection.candidates else None
    train_state, env_steps = None, jnp.zeros((), jnp.int32)
    if record is not None and start_in_leg == 0:
        # The checkpoint closed a leg: carry its learner (and the run's step count) on.
        learner_state = _fresh_train_state(config, _learner_key(config, 0))
        template = _leg_template(config, legs[start_leg - 1], learner_state)
        restored, _ = restore_training_checkpoint(checkpoints, template)
        train_state, env_steps, record = restored.train_state, restored.env_steps, None
    iteration_count = done_iterations
    completed = False
    runner = None
    learner = chosen  # the learner of the last leg, also when all legs are done already
    # One compiled iteration per stage, shared by the candidates.
    stage_programs: dict[int, tuple[NavigationEnv, Callable]] = {}
    try:
        for leg_index in range(start_leg, len(legs)):
            leg = legs[leg_index]
            learner = chosen if leg.candidate is None else leg.candidate
            learner_key = _learner_key(config, learner)
            stage = config.stages[leg.stage]
            stage_ppo = stage.ppo(config.ppo)
            stage_env = stage.env_params(config.env)
            if leg.stage not in stage_programs:
                env = NavigationEnv(stage.scenario(), config.kappa)
                program = jax.jit(make_iteration(env, stage_env, config.network, stage_ppo))
                stage_programs[leg.stage] = env, program
            env, iteration_fn = stage_programs[leg.stage]
            if leg.stage == 0 or train_state is None:
                train_state = _fresh_train_state(config, learner_key)
            takes_over = (
                record is None
                and leg.candidate is None
                and legs[leg_index - 1].candidate is not None
            )
            if takes_over and not leg.start:
                train_state, _ = restore_training_checkpoint(
                    run_dir / "candidates", train_state, step=chosen
                )
            runner = init_runner(
                env,
                stage_env,
                stage_ppo,
                train_state,
                jax.random.fold_in(learner_key, leg.stage),
                env_steps,
            )
            if takes_over and leg.start:
                # The candidates stopped inside this stage: the chosen one goes on with its
                # own environments and key, as its seed's run would; the step count stays
                # the run's.
                restored, _ = restore_training_checkpoint(
                    run_dir / "candidates", runner, step=chosen
                )
                runner = restored.replace(env_steps=runner.env_steps)
            first = leg.start + (start_in_leg if leg_index == start_leg else 0)
            end = leg.end(config.stages)
            if record is not None:
                runner, _ = restore_training_checkpoint(checkpoints, runner)
                record = None
            who = (
                f", candidate {learner + 1}/{config.selection.candidates} "
                f"(seed {config.seed + learner})"
                if selecting
                else ""
            )
            span = (
                f"{stage.iterations} iterations"
                if (leg.start, end) == (0, stage.iterations)
                else f"iterations {leg.start + 1}-{end} of {stage.iterations}"
            )
            log(
                f"stage {leg.stage + 1}/{len(config.stages)}: circle x{stage.num_robots} "
                f"(random fraction {stage.random_fraction}), {span}{who}"
            )
            for in_leg in range(first, end):
                t0 = time.perf_counter()
                runner, metrics = iteration_fn(runner)
                metrics = jax.device_get(metrics)
                dt = time.perf_counter() - t0
                iteration_count += 1
                if not all(np.all(np.isfinite(np.asarray(v))) for v in metrics.values()) or not (
                    _finite(runner.train_state.params)
                ):
                    raise TrainingDiverged(
                        f"NaN/Inf at iteration {iteration_count} (stage {leg.stage + 1}); "
                        f"stopping. The last good checkpoint in {checkpoints} is kept."
                    )
                entry = _iteration_record(metrics, leg.stage, stage.num_robots)
                robot_steps = stage_ppo.num_envs * stage_ppo.rollout_steps * stage.num_robots
                entry.update(
                    candidate=learner,
                    iteration=iteration_count,
                    wall_s=round(time.perf_counter() - wall_start, 3),
                    env_steps=int(runner.env_steps),
                    robot_steps_per_s=robot_steps / dt,
                )
                metrics_log.write(entry)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        stage=leg.stage + 1,
                        **({"cand": learner + 1} if selecting else {}),
                        succ=_fmt(entry["success_rate"]),
                        coll=_fmt(entry["collision_rate"]),
                        rew=f"{entry['mean_reward']:.3f}",
                        sps=f"{entry['robot_steps_per_s']:.0f}",
                        best=_fmt(best_score if best_score > -math.inf else None),
                    )
                last_in_leg = in_leg + 1 == end
                every = config.validation.every
                if last_in_leg or (every and iteration_count % every == 0):
                    # The moving average is the run's policy (the learner's own parameters
                    # when ema_decay is 0).
                    results = validate(runner.train_state.ema_params)
                    score = validation_score(results)
                    improved = score > best_score
                    if improved:
                        best_score = score
                        save_policy(
                            run_dir / "best",
                            runner.train_state.ema_params,
                            config,
                            extra={
                                "iteration": iteration_count,
                                "candidate": learner,
                                "seed": config.seed + learner,
                                "validation": results,
                                "score": score,
                            },
                        )
                    metrics_log.write(
                        {
                            "iteration": iteration_count,
                            "candidate": learner,
                            "wall_s": round(time.perf_counter() - wall_start, 3),
                            "validation": results,
                            "score": score,
                            "best": improved,
                        }
                    )
                    summary = ", ".join(
                        f"{k} robots {v['success_rate']:.2f}" for k, v in results.items()
                    )
                    message = f"[it {iteration_count}] validation success: {summary}"
                    (bar.write if bar is not None else log)(
                        message + (" (best)" if improved else "")
                    )
                if (
                    last_in_leg
                    and selecting
                    and leg.candidate is not None
                    and legs[leg_index + 1].candidate != leg.candidate
                ):
                    # Kept before the checkpoint that records the score, so a resumed run
                    # always finds the learners it may choose. Chosen inside a stage, the
                    # learner goes on with its environments: keep the whole runner.
                    save_training_checkpoint(
                        run_dir / "candidates",
                        learner,
                        runner if config.selection.extra_iterations else runner.train_state,
                        {"seed": config.seed + learner, "score": score},
                        keep=None,
                    )
                    scores.append(score)
                    if len(scores) == config.selection.candidates:
                        chosen = _chosen_candidate(scores)
                        metrics_log.write(
                            {
                                "iteration": iteration_count,
                                "wall_s": round(time.perf_counter() - wall_start, 3),
                                "selection": {
                                    "scores": scores,
                                    "seeds": [config.seed + c for c in range(len(scores))],
                                    "chosen": chosen,
                                },
                            }
                        )
                        (bar.write if bar is not None else log)(
                            f"[it {iteration_count}] selected candidate {chosen + 1} (seed "
                            f"{config.seed + chosen}) of scores "
                            + ", ".join(f"{s:.3f}" for s in scores)
                        )
                out_of_time = config.max_minutes is not None and (
                    time.perf_counter() - wall_start > 60.0 * config.max_minutes
                )
                stop_here = max_iterations is not None and iteration_count >= max_iterations
                if (
                    last_in_leg
                    or iteration_count % config.checkpoint_every == 0
                    or (out_of_time or stop_here)
                ):
                    save_training_checkpoint(
                        checkpoints,
                        iteration_count,
                        runner,
                        {
                            "config": to_dict(config),
                            "leg": leg_index + 1 if last_in_leg else leg_index,
                            "leg_iteration": 0 if last_in_leg else in_leg + 1 - leg.start,
                            "candidate_scores": scores,
                            "iteration": iteration_count,
                            "wall_s": time.perf_counter() - wall_start,
                            "best_score": best_score if best_score > -math.inf else None,
                        },
                    )
                if out_of_time:
                    log(
                        f"time limit of {config.max_minutes} min reached at iteration "
                        f"{iteration_count}"
                    )
                    raise _StopRun
                if stop_here:
                    raise _StopRun
            train_state, env_steps = runner.train_state, runner.env_steps
        completed = True
        save_policy(
            run_dir / "final",
            train_state.ema_params,
            config,
            extra={"iteration": iteration_count, "candidate": learner},
        )
    except _StopRun:
        train_state = runner.train_state
        save_policy(
            run_dir / "final",
            train_state.ema_params,
            config,
            extra={"iteration": iteration_count, "candidate": learner, "stopped_early": True},
        )
    finally:
        if bar is not None:
            bar.close()
        metrics_log.close()
        _unlock_run(run_dir)
    return TrainResult(run_dir, train_state.ema_params, iteration_count, best_score, completed)


class _StopRun(Exception):
    pass


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


LOCK_FILE = ".lock"


def _lock_run(run_dir: Path) -> None:
    """Claim ``run_dir`` for this process (its PID in ``run_dir/.lock``): a second
    process training the same directory would interleave its log with this one's and
    race it for checkpoint steps. A lock whose process is gone (killed) is taken over."""
    path = run_dir / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = int(path.read_text().strip() or 0)
            except (OSError, ValueError):
                owner = 0
            if owner and owner != os.getpid() and _process_alive(owner):
                raise ConfigError(
                    f"{run_dir} is being trained by process {owner}; wait for it or stop it "
                    f"(if no such run is going on, delete {path})"
                ) from None
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return


def _unlock_run(run_dir: Path) -> None:
    path = run_dir / LOCK_FILE
    try:
        if int(path.read_text().strip()) == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        pass
    return True


def _drop_records_after(path: Path, iteration: int) -> None:
    """Drop the log records of iterations after the checkpoint a run resumes from: a run
    killed between checkpoints logged iterations that the resumed run repeats. Rewritten
    through a temporary file, so an interruption leaves the old log whole."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = [line for line in lines if _logged_iteration(line) <= iteration]
    if len(kept) == len(lines):
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept))
    tmp.replace(path)


def _logged_iteration(line: str) -> float:
    """A log line's iteration; a line cut short by a kill mid-write counts as after any."""
    try:
        return json.loads(line).get("iteration", 0)
    except json.JSONDecodeError:
        return math.inf


def _chosen_candidate(scores: list[float]) -> int:
    """The candidate with the highest selection score (the first of equals)."""
    return int(np.argmax(scores))


def _learner_key(config: TrainConfig, candidate: int) -> Array:
    """Candidate ``candidate``'s root key: that of a run of seed ``seed + candidate``."""
    return jax.random.key(config.seed + candidate)


def _fresh_train_state(config: TrainConfig, learner_key: Array):
    """A learner's initial state, drawn from its root key as a single run draws its own."""
    key = jax.random.fold_in(learner_key, 10**6)
    return init_train_state(config.ppo, init_params(config.network, key, config.kappa))


def _leg_template(config: TrainConfig, leg: Leg, train_state) -> Runner:
    """A Runner shaped like the one saved at the end of ``leg``."""
    stage = config.stages[leg.stage]
    env = NavigationEnv(stage.scenario(), config.kappa)
    return init_runner(
        env, stage.env_params(config.env), stage.ppo(config.ppo), train_state, jax.random.key(0)
    )


def policy_from_params(config: TrainConfig, params: Any, name: str = "trained") -> Policy:
    """Wrap in-memory parameters as a :class:`~rvojax.checkpoint.Policy`."""
    return Policy(name, config, params, make_act(config, params), {})


__all__ = [
    "PolicyController",
    "TrainResult",
    "TrainingDiverged",
    "make_validator",
    "policy_from_params",
    "train",
]


# ------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python train.py",
        description=(
            "Train the RL-RVO BiGRU actor-critic with PPO on the circle curriculum. "
            "Prints a progress bar, writes metrics.jsonl, orbax checkpoints and the best "
            "policy (by validation success) to the run directory."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--preset",
        default="default",
        choices=sorted(PRESETS),
        help="configuration preset: default (fast, tuned for a CPU), paper "
        "(the authors' hyperparameters), smoke (seconds, for testing)",
    )
    parser.add_argument(
        "--out", default=None, help="run directory (default: runs/<preset>); must not hold a run"
    )
    parser.add_argument(
        "--resume",
        metavar="DIR",
        default=None,
        help="continue the run in DIR from its latest checkpoint, with its "
        "stored config (bit-exact on CPU)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="PRNG seed of the run; with candidate selection (config field selection, on "
        "in the default preset) the candidates run seeds SEED, SEED+1, ... (preset value: "
        + ", ".join(f"{name} {factory().seed}" for name, factory in sorted(PRESETS.items()))
        + ")",
    )
    parser.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="stop after this wall time, saving a checkpoint (preset value)",
    )
    parser.add_argument(
        "--num-envs", type=int, default=None, help="environments stepped in parallel (preset value)"
    )
    parser.add_argument(
        "--rollout-steps",
        type=int,
        default=None,
        help="steps per environment per PPO iteration (preset value)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any config field by dotted path, e.g. "
        "--set ppo.actor_lr=1e-4 --set network.gru_hidden=128; tuples and "
        'stages take JSON, e.g. --set \'stages=[{"num_robots": 10, '
        '"iterations": 100}]\' (repeatable)',
    )
    parser.add_argument(
        "--max-iterations",
        type=int,
        default=None,
        help="stop after this many iterations of the run in total (with a "
        "checkpoint), to continue later with --resume",
    )
    parser.add_argument(
        "--print-config", action="store_true", help="print the resolved config as JSON and exit"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--tensorboard",
        action="store_true",
        help="also write TensorBoard scalars (needs tensorboardX)",
    )
    return parser


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    config = preset(args.preset)
    for flag, field in (
        ("seed", "seed"),
        ("max_minutes", "max_minutes"),
        ("num_envs", "ppo.num_envs"),
        ("rollout_steps", "ppo.rollout_steps"),
    ):
        value = getattr(args, flag)
        if value is not None:
            config = replace_path(config, field, value)
    for item in args.overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects FIELD=VALUE, got {item!r}")
        field, value = item.split("=", 1)
        config = replace_path(config, field.strip(), value.strip())
    return config


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.resume:
            changed = [
                f"--{k.replace('_', '-')}"
                for k in ("seed", "max_minutes", "num_envs", "rollout_steps", "out")
                if getattr(args, k) is not None
            ] + (["--set"] if args.overrides else [])
            if changed:
                raise ConfigError(f"--resume uses the stored config; drop {', '.join(changed)}")
            _, record = read_checkpoint_record(Path(args.resume) / "checkpoints")
            try:
                config = from_dict(TrainConfig, record["config"])
            except ConfigError as error:
                raise CheckpointError(
                    f"{args.resume}: incompatible stored config ({error})"
                ) from error
            run_dir = Path(args.resume)
        else:
            config = config_from_args(args)
            run_dir = Path(args.out or f"runs/{config.name}")
        if args.print_config:
            print(json.dumps(to_dict(config), indent=2))
            return 0
        print(
            f"run directory: {run_dir}  (preset {config.name}, seed {config.seed}, "
            f"{config.total_iterations} iterations, devices {jax.devices()})"
        )
        result = train(
            config,
            run_dir,
            resume=bool(args.resume),
            progress=not args.no_progress,
            tensorboard=args.tensorboard,
            max_iterations=args.max_iterations,
        )
    except (ConfigError, CheckpointError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except TrainingDiverged as error:
        print(f"error: {error}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted; the last checkpoint is kept (continue with --resume)", file=sys.stderr)
        return 130
    status = "finished" if result.completed else "stopped"
    best = f"{result.best_score:.3f}" if result.best_score > -math.inf else "n/a"
    print(
        f"{status} after {result.iterations} iterations; best validation score {best}; "
        f"policy: {run_dir / 'best' / 'policy.npz'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
