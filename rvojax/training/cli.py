"""The ``train.py`` command line: ``python train.py --help`` (or ``python -m
rvojax.training``).

Every error of the user's input (flags, config values, run directories, checkpoints) ends
the command with one ``error: ...`` line on stderr and exit code 2; divergence exits with
3, a run directory that refuses writes with 4, Ctrl-C with 130, each with one line saying
what is kept.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from rvojax.config import PRESET_SUMMARIES, PRESETS, TrainConfig, preset
from rvojax.env import POLICY_FIELDS
from rvojax.policy import CheckpointError
from rvojax.serialization import replace_paths, to_dict
from rvojax.training.driver import TrainResult, train
from rvojax.training.grid import SweepGrid
from rvojax.training.legs import TrainingDiverged
from rvojax.training.run_dir import RunWriteError, continue_hint, stored_config
from rvojax.training.sweep import SweepResult, is_sweep, stored_sweep, train_sweep
from rvojax.validation import ConfigError

# Flags that set config fields: (flag attribute, dotted config field).
CONFIG_FLAGS = (
    ("seed", "seed"),
    ("max_minutes", "max_minutes"),
    ("num_envs", "ppo.num_envs"),
    ("rollout_steps", "ppo.rollout_steps"),
    ("init_policy", "init_policy"),
)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors raise :class:`ConfigError`, so they take the
    same one-line path as every other input error."""

    def error(self, message: str):
        raise ConfigError(f"{message} (python train.py --help lists the options)")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return value


def _devices(text: str) -> int | str:
    if text == "all":
        return text
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'all', got {text!r}")
    return value


def _add_parallel_flags(parser: argparse.ArgumentParser) -> None:
    """The flags of where a run trains: not part of the config, free with --resume."""
    parser.add_argument(
        "--devices",
        type=_devices,
        default=None,
        metavar="N|all",
        help="train data-parallel on N devices (all: every device of every process), "
        "each stepping an equal share of the environments: every stage's num_envs must "
        "be divisible by N. An execution choice, not part of the config: a run may be "
        "resumed on another count. Unset: 1 device, or all of them in a multi-process run",
    )
    parser.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="multi-host training: address and a free port of process 0, the same in "
        "every process (e.g. 10.0.0.1:1234), with --num-processes and --process-id; "
        "the run directory must be on a filesystem every process sees",
    )
    parser.add_argument(
        "--num-processes",
        type=_positive_int,
        default=None,
        metavar="N",
        help="multi-host training: how many processes take part (e.g. one per host, or "
        "one per GPU), the same in every process. Under SLURM (srun) or Open MPI "
        "(mpirun) give it alone: JAX reads the coordinator and process ids from there",
    )
    parser.add_argument(
        "--process-id",
        type=int,
        default=None,
        metavar="I",
        help="multi-host training: this process's index, 0..N-1; process 0 writes the "
        "logs, policies and config, and every process its part of the checkpoints",
    )


def _start_processes(args: argparse.Namespace) -> None:
    """Join the multi-process run the flags ask for (before any JAX computation)."""
    given = (args.coordinator, args.num_processes, args.process_id)
    if given != (None, None, None):
        from rvojax.parallel import initialize_distributed

        initialize_distributed(*given)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python train.py",
        description=(
            "Train the RL-RVO BiGRU actor-critic with PPO on the circle curriculum. "
            "Prints a progress bar, writes metrics.jsonl, orbax checkpoints, the final "
            "policy and the best one by validation success (unless the preset hands over "
            "its final policy: validation.keep) to the run directory."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--preset",
        default=None,
        choices=sorted(PRESETS),
        help="configuration preset: "
        + ", ".join(f"{name} ({PRESET_SUMMARIES[name]})" for name in sorted(PRESETS)),
    )
    parser.add_argument(
        "--out",
        default=None,
        help="run directory (default: runs/<preset>); must not hold a training checkpoint",
    )
    parser.add_argument(
        "--resume",
        metavar="DIR",
        default=None,
        help="continue the run in DIR from its latest good checkpoint, with its "
        "stored config (bit-exact on CPU); a run stopped before its first checkpoint "
        "starts over from iteration 0",
    )
    _add_config_flags(parser)
    _add_parallel_flags(parser)
    parser.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="AXIS=VALUES",
        help="train a grid of learners together, in one compiled program per stage: "
        "seeds=0:8 (or seeds=1,5,9), lr_scale=0.5,1,2 (multiplies every learning rate), "
        "entropy_coef=0,0.01, or any reward constant, e.g. reward.collision_penalty=0,-10 "
        "(repeatable; the grid is the product). Every learner trains the whole "
        "curriculum (no candidate selection); the run directory gets one best policy per "
        "learner (learners/<l>/best) and a results table (results.md). Resume with "
        "--resume DIR alone",
    )
    parser.add_argument(
        "--extend-iterations",
        type=_positive_int,
        default=None,
        metavar="N",
        help="with --resume: train the run's last stage N iterations longer (also a "
        "finished run; the learning-rate schedule keeps its length, so the iterations "
        "already run are unchanged)",
    )
    parser.add_argument(
        "--max-iterations",
        type=_positive_int,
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


def _add_config_flags(parser: argparse.ArgumentParser) -> None:
    """The flags that change the config (refused with --resume)."""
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
        help="stop after this wall time over all sessions of the run, saving a checkpoint "
        "(preset value: none; the default preset runs a fixed number of iterations); with "
        "--resume: the run's new limit, e.g. to continue a run its old limit stopped",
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
        "--init-policy",
        default=None,
        metavar="POLICY",
        help="fine-tune: start from this policy's parameters (a shipped name such as "
        "default, a policy file or directory, or a run directory) instead of a random "
        "initialisation; its network must be the config's (preset value: none)",
    )
    add_overrides_argument(
        parser,
        "override any config field by dotted path, e.g. "
        "--set ppo.actor_lr=1e-4 --set network.gru_hidden=128; one stage's "
        "field by its index from 0, e.g. --set stages.2.iterations=1200; tuples and "
        'stages take JSON, e.g. --set \'stages=[{"num_robots": 10, '
        "\"iterations\": 100}]'; a policy field of the run's env "
        "(env.observation_judges_velocity, env.action_scale) is set in every "
        "stage's env too (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The preset with the config flags and ``--set`` overrides applied, in order."""
    items = [(field, getattr(args, flag)) for flag, field in CONFIG_FLAGS]
    items = [(field, value) for field, value in items if value is not None]
    items += parse_overrides(args.overrides)
    return apply_overrides(preset(args.preset or "default"), items)


def add_overrides_argument(parser: argparse.ArgumentParser, help_text: str) -> None:
    """The repeatable ``--set FIELD=VALUE`` flag (into ``args.overrides``; read it with
    :func:`parse_overrides`)."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help=help_text,
    )


def parse_overrides(texts: list[str]) -> list[tuple[str, str]]:
    """``--set`` values (``FIELD=VALUE``) as ``(dotted field, value text)`` pairs."""
    items = []
    for item in texts:
        if "=" not in item:
            raise ConfigError(f"--set expects FIELD=VALUE, got {item!r}")
        field, value = item.split("=", 1)
        items.append((field.strip(), value.strip()))
    return items


def apply_overrides(config: TrainConfig, items: list[tuple[str, object]]) -> TrainConfig:
    """``config`` with the ``(dotted field, value)`` overrides set, later ones winning.

    All at once, so a check between two fields sees both, in either order. A policy
    field of the run's environment (``env.observation_judges_velocity``, ``env.
    action_scale``: :data:`~rvojax.env.POLICY_FIELDS`) is set on every stage's own
    environment too (:meth:`TrainConfig.with_policy_fields`): a policy has one value.
    """
    policy = {f"env.{name}" for name in POLICY_FIELDS}
    wholes = [i for i, (path, _) in enumerate(items) if path == "env"]
    after = wholes[-1] if wholes else -1  # a whole env set later replaces earlier fields
    fields = [
        (p.partition(".")[2], v) for i, (p, v) in enumerate(items) if p in policy and i > after
    ]
    config = replace_paths(config, [item for item in items if item[0] not in policy])
    if not fields:
        return config
    env = replace_paths(config.env, fields)
    return config.with_policy_fields(**{name: getattr(env, name) for name, _ in fields})


def resolve(args: argparse.Namespace) -> tuple[TrainConfig, Path]:
    """The config and run directory the flags ask for (a resumed run's stored config)."""
    if not args.resume:
        if args.extend_iterations is not None:
            raise ConfigError("--extend-iterations continues a run: use it with --resume DIR")
        config = config_from_args(args)
        return config, Path(args.out or f"runs/{config.name}")
    fixed = [flag for flag, _ in CONFIG_FLAGS if flag != "max_minutes"]
    changed = [
        f"--{k.replace('_', '-')}"
        for k in ("preset", *fixed, "out")
        if getattr(args, k) is not None
    ] + (["--set"] if args.overrides else [])
    if changed:
        raise ConfigError(
            f"--resume uses the stored config (only --extend-iterations and --max-minutes "
            f"may change it); drop {', '.join(changed)}"
        )
    run_dir = Path(args.resume)
    config = stored_config(run_dir)
    return config.extended(args.extend_iterations or 0, args.max_minutes), run_dir


def _sweep_of(args: argparse.Namespace, run_dir: Path) -> SweepGrid | None:
    """The grid the flags ask for (a resumed sweep's stored one); None: a single run."""
    if args.resume:
        if args.sweep:
            raise ConfigError("--resume continues a sweep with its stored grid: drop --sweep")
        if not is_sweep(run_dir):
            return None
        if args.extend_iterations is not None or args.max_minutes is not None:
            raise ConfigError(
                "a sweep resumes with its stored config: drop --extend-iterations and --max-minutes"
            )
        return stored_sweep(run_dir)[1]
    if not args.sweep:
        return None
    if args.devices not in (None, 1) or args.coordinator is not None:
        raise ConfigError("--sweep trains on one device: drop --devices and the multi-host flags")
    return SweepGrid.parse(args.sweep)


def _run_sweep(args: argparse.Namespace, config, grid: SweepGrid, run_dir: Path) -> SweepResult:
    print(
        f"sweep directory: {run_dir}  (preset {config.name}, {grid.size} learners, "
        f"{sum(stage.iterations for stage in config.stages)} iterations each)"
    )
    return train_sweep(
        config,
        grid,
        run_dir,
        resume=bool(args.resume),
        progress=not args.no_progress,
        max_iterations=args.max_iterations,
    )


def _run(args: argparse.Namespace, config: TrainConfig, run_dir: Path) -> TrainResult:
    import jax

    from rvojax.parallel import check_devices

    _start_processes(args)
    count = check_devices(args.devices, config)  # a bad count fails before any work
    if jax.process_index() == 0:
        print(
            f"run directory: {run_dir}  (preset {config.name}, seed {config.seed}, "
            f"{config.total_iterations} iterations, devices {jax.devices()[:count]})"
        )
    return train(
        config,
        run_dir,
        resume=bool(args.resume),
        progress=not args.no_progress,
        tensorboard=args.tensorboard,
        max_iterations=args.max_iterations,
        devices=args.devices,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default: ``sys.argv[1:]``); returns the exit code
    (``--help`` exits through SystemExit(0), as argparse does)."""
    run_dir = None
    try:
        args = build_parser().parse_args(argv)
        config, run_dir = resolve(args)
        grid = _sweep_of(args, run_dir)
        if args.print_config:
            print(json.dumps(to_dict(config), indent=2))
            return 0
        if grid is not None:
            return _sweep_summary(_run_sweep(args, config, grid, run_dir))
        result = _run(args, config, run_dir)
    except (ConfigError, CheckpointError) as error:
        return _fail(error, 2)
    except TrainingDiverged as error:
        return _fail(error, 3)
    except RunWriteError as error:
        return _fail(error, 4)
    except KeyboardInterrupt:
        hint = continue_hint(run_dir) if run_dir is not None else "nothing was started"
        print(f"interrupted; {hint}", file=sys.stderr)
        return 130
    import jax

    if jax.process_index() == 0:
        print(_summary(result, run_dir, config.validation.keeps_best))
    return 0


def _sweep_summary(result: SweepResult) -> int:
    state = "finished" if result.completed else "stopped"
    line = f"{state} after {result.iterations} iterations; table: {result.run_dir / 'results.md'}"
    if not result.completed:
        line += f"; continue with python train.py --resume {result.run_dir}"
    print(line)
    return 0


def _summary(result: TrainResult, run_dir: Path, keeps_best: bool) -> str:
    """The last line of a run that ended or stopped without an error (``keeps_best``:
    the config's ``validation.keeps_best``)."""
    validated = result.best_score > -math.inf
    best = f"{result.best_score:.3f}" if validated else "n/a"
    policy = run_dir / "best" / "policy.npz"
    # A fork's best score may come from before its selection, a best/ it never held.
    if not (validated and keeps_best and policy.is_file()):
        policy = run_dir / "final" / "policy.npz"
    line = (
        f"{'finished' if result.completed else 'stopped'} after {result.iterations} "
        f"iterations; best validation score {best}; policy: {policy}"
    )
    if not result.completed:
        line += f"; continue with python train.py --resume {run_dir}"
    return line


def _fail(error: Exception, code: int) -> int:
    """Print ``error`` as one ``error:`` line (its text's lines joined) and return code."""
    text = " ".join(line.strip() for line in str(error).splitlines() if line.strip())
    print(f"error: {text}", file=sys.stderr)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
