"""The command line: ``python eval.py`` / ``python -m rvojax.evaluation``.

Every bad input (flags, robot lists, policies, scenarios, numbers out of range, an
unusable output directory) ends as exactly one ``error: ...`` line on stderr with exit
status 2, found before any evaluation work.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import jax

from rvojax.env import EnvParams
from rvojax.evaluation.policies import EvalPolicy, resolve_policy
from rvojax.evaluation.protocol import (
    DEFAULT_CONDITIONS,
    DEFAULT_EPISODES,
    DEFAULT_ROBOTS,
    DEFAULT_SCENARIOS,
    SCENARIO_IDS,
    EvaluationError,
    SettingResult,
    check_conditions,
    parse_list,
    parse_robots,
)
from rvojax.evaluation.report import (
    default_out_dir,
    discard_out_dir,
    json_safe,
    markdown_table,
    prepare_out_dir,
    write_outputs,
)
from rvojax.evaluation.runner import check_run_arguments, evaluate, plan_settings
from rvojax.evaluation.workers import default_cache_dir, enable_compilation_cache
from rvojax.policy import CheckpointError
from rvojax.serialization import to_dict
from rvojax.validation import ConfigError

# Errors of the user's input, whichever layer finds them: one line, no traceback.
USER_ERRORS = (EvaluationError, ConfigError, CheckpointError)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: ...``, exit status 2), like every other
    bad input of this CLI."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {message} (see --help)\n")


DESCRIPTION = (
    "Evaluate navigation policies on the RL-RVO paper's protocol (docs/method.md section 7): "
    "all episodes of a setting in parallel, deterministic action, sensing range "
    "4 m, step limit 300, true-contact collisions, under physical conditions and/or the "
    "conditions of the authors' simulator (docs/method.md section 9). Writes a Table "
    "III-style markdown table (ours beside the paper's RL-RVO and NH-ORCA), results.json "
    "with every figure, and PNG figures to --out."
)
EPILOG = (
    "Metrics (the paper's definitions): success = every robot within 0.2 m of its goal, "
    "no collision, within the step limit; travel time = episode length of the "
    "successful episodes (the step the last robot arrives); team speed = per step the "
    "mean |v| over all robots (arrived ones count 0), averaged over the episode, then "
    "over all episodes; per-robot speed (rvojax's) = each robot's mean |v| while moving; "
    "action cost = median time of one jitted controller call for one environment "
    "divided by its robots. Exit status 2 with one 'error: ...' line on bad input. "
    "Examples: python eval.py --policy orca,nh-orca; python eval.py --policy "
    "runs/default --robots 10,20 --episodes 50 --conditions physical --json"
)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python eval.py", description=DESCRIPTION, epilog=EPILOG)
    _add_setting_arguments(parser)
    _add_output_arguments(parser)
    _add_runtime_arguments(parser)
    return parser


def _add_setting_arguments(parser: argparse.ArgumentParser) -> None:
    """What is evaluated: policies, scenarios, robot numbers, episodes, seed, limit."""
    parser.add_argument(
        "--policy",
        default="default",
        help="comma-separated policies: desired (naive straight-to-goal), orca, nh-orca, "
        "a shipped policy name (e.g. default), a policy directory or policy.npz file, or "
        "a training run directory (the policy it hands over: best/, or final/ where the "
        "run keeps its final one); a network policy followed by :sampled (e.g. "
        "scenes:sampled) acts with draws of its Gaussian, from the episode seeds, instead "
        "of the deterministic mean (not the paper's protocol: a probe of the mean's own "
        "failure modes); default: default",
    )
    parser.add_argument(
        "--scenarios",
        default=",".join(DEFAULT_SCENARIOS),
        help=f"comma-separated scenarios from {', '.join(SCENARIO_IDS)}; default: "
        f"{','.join(DEFAULT_SCENARIOS)} (the paper's Table III)",
    )
    parser.add_argument(
        "--robots",
        default=",".join(map(str, DEFAULT_ROBOTS)),
        help="comma-separated robot numbers (positive integers); default: "
        + ",".join(map(str, DEFAULT_ROBOTS)),
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=DEFAULT_EPISODES,
        help=f"episodes per setting; default: {DEFAULT_EPISODES}",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="base seed of the episode layouts (the same for every policy); the same "
        "arguments give the identical table; default: 0",
    )
    parser.add_argument(
        "--conditions",
        default=",".join(DEFAULT_CONDITIONS),
        help="comma-separated simulator conditions: physical (rvojax's simulator, the "
        "policy's own action scale) and/or authors (the rules of the simulator the "
        "paper's numbers were measured in: one-sided turn clip, 0.01 rounding, cones on "
        "the unclipped command, zero-velocity neighbours static, zero token for an empty "
        "neighbourhood, mu = 1.0, 9 m random square); default: " + ",".join(DEFAULT_CONDITIONS),
    )
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="episode step limit; default: the protocol's 300",
    )


def _add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """Where and how results are reported."""
    parser.add_argument(
        "--out",
        default=None,
        help="output directory for table.md, results.json and the figures (metrics.png, "
        "trajectories_<policy>.png); default: eval_out/<policy>[+<policy>...]",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help='print exactly one JSON object {"results": [...]} on stdout (one entry per '
        "policy, scenario and robot number); logs go to stderr",
    )
    parser.add_argument(
        "--no-figures", action="store_true", help="do not record trajectories or draw figures"
    )
    parser.add_argument(
        "--plot-robots",
        type=int,
        default=None,
        help="robot number of the trajectory plots (episode 0 of each scenario); default: "
        "the --robots value closest to 10",
    )


def _add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    """How the work is compiled and spread over processes."""
    parser.add_argument(
        "--share-shapes",
        action="store_true",
        help="pad circle/random to the corridor's 2 walls so one compiled program per robot "
        "number serves every scenario (fewer compilations, a little more work per step)",
    )
    parser.add_argument(
        "--cache-dir",
        default=None,
        help="persistent XLA compilation cache: a rerun (or another policy of the same "
        "architecture) skips compilation; default: $RVOJAX_CACHE or ~/.cache/rvojax/xla",
    )
    parser.add_argument("--no-cache", action="store_true", help="do not use the compilation cache")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes sharing the robot numbers: XLA runs each program on one core, so "
        "two processes use two cores (results are the same); default: min(2, CPUs)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


@dataclasses.dataclass(frozen=True)
class Request:
    """A validated command line: everything :func:`main` runs, checked before any work."""

    names: tuple[str, ...]
    scenarios: tuple[str, ...]
    robots: tuple[int, ...]
    conditions: tuple[str, ...]
    policies: list[EvalPolicy]
    plot_robots: int
    workers: int
    cache_dir: Path | None
    out: Path


def _plot_robots(args: argparse.Namespace, robots: tuple[int, ...]) -> int:
    if args.plot_robots is None:
        return min(robots, key=lambda n: (abs(n - 10), n))
    if args.plot_robots not in robots:
        raise EvaluationError(f"--plot-robots {args.plot_robots} is not one of --robots {robots}")
    return args.plot_robots


def _workers(args: argparse.Namespace) -> int:
    workers = min(2, os.cpu_count() or 1) if args.workers is None else args.workers
    if workers < 1:
        raise EvaluationError(f"--workers must be >= 1, got {workers}")
    return workers


def _request(args: argparse.Namespace) -> Request:
    """Every argument checked (policies loaded, settings built) before any work.

    Raises:
      EvaluationError: the first bad argument.
    """
    names = parse_list(args.policy)
    if not names:
        raise EvaluationError("--policy is empty")
    scenarios = parse_list(args.scenarios)
    robots = parse_robots(args.robots)
    conditions = check_conditions(parse_list(args.conditions))
    plot_robots = _plot_robots(args, robots)
    if args.seed < 0 or args.seed >= 2**31:
        raise EvaluationError(f"--seed must be in [0, 2**31), got {args.seed}")
    # evaluate() checks these too (for library callers); here they are rejected before
    # any policy is loaded or anything printed.
    check_run_arguments(args.episodes, args.max_steps)
    workers = _workers(args)
    cache_dir = None
    if not args.no_cache:
        cache_dir = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
        enable_compilation_cache(cache_dir)
    policies = [resolve_policy(n).with_max_steps(args.max_steps) for n in names]
    plan_settings(scenarios, robots, conditions=conditions)  # validated before any compile
    out = Path(args.out) if args.out else default_out_dir(names)
    return Request(
        names, scenarios, robots, conditions, policies, plot_robots, workers, cache_dir, out
    )


def _figures(args: argparse.Namespace) -> bool:
    """Figures unless ``--no-figures``; without matplotlib (a core dependency, so only
    on a broken install) they are skipped with one line saying how to get them."""
    if args.no_figures:
        return False
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(
            "note: figures skipped: matplotlib is not installed (pip install matplotlib; "
            "or pass --no-figures to silence this)",
            file=sys.stderr,
        )
        return False
    return True


def _meta(
    args: argparse.Namespace,
    request: Request,
    results: list[SettingResult],
    wall: float,
    argv: list[str] | None,
) -> dict[str, Any]:
    """The ``meta`` entry of ``results.json``."""
    return {
        "policies": {p.name: p.description for p in request.policies},
        "scenarios": list(request.scenarios),
        "robots": list(request.robots),
        "conditions": list(request.conditions),
        "episodes": args.episodes,
        "seed": args.seed,
        "max_steps": args.max_steps or int(EnvParams.evaluation().max_steps),
        "env_params": {
            f"{p.name} ({c})": to_dict(p.under(c).env_params)
            for p in request.policies
            for c in request.conditions
        },
        "wall_s": wall,
        "compile_s": sum(r.compile_s + r.cost_compile_s for r in results),
        "draw_s": sum(r.draw_s for r in results),
        "rollout_s": sum(r.rollout_s for r in results),
        "devices": [str(d) for d in jax.devices()],
        "jax": jax.__version__,
        "cpu_count": os.cpu_count(),
        "workers": request.workers,
        "argv": sys.argv[1:] if argv is None else list(argv),
    }


def _evaluate(args: argparse.Namespace, request: Request, figures: bool) -> list[SettingResult]:
    for p in request.policies:
        print(f"policy {p.name}: {p.description}", file=sys.stderr)
    return evaluate(
        request.names,  # names, so that worker processes can resolve them too
        request.scenarios,
        request.robots,
        episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        record_positions=figures,
        share_shapes=args.share_shapes,
        progress=not args.no_progress,
        workers=request.workers,
        cache_dir=request.cache_dir,
        conditions=request.conditions,
    )


def _error(message: str) -> int:
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0, 2 on bad input, 130 when
    interrupted)."""
    args = build_parser().parse_args(argv)
    start = time.perf_counter()
    created: list[Path] = []
    try:
        request = _request(args)
        created = prepare_out_dir(request.out)
        figures = _figures(args)
        results = _evaluate(args, request, figures)
    except USER_ERRORS as error:
        discard_out_dir(created)
        return _error(str(error))
    except KeyboardInterrupt:
        discard_out_dir(created)
        print("interrupted", file=sys.stderr)
        return 130
    wall = time.perf_counter() - start
    meta = _meta(args, request, results, wall, argv)
    # The results first: an output directory that fails now loses nothing printed.
    if args.json:
        print(json.dumps({"results": [json_safe(r.summary()) for r in results]}), flush=True)
    else:
        print(markdown_table(results), flush=True)
    try:
        written = write_outputs(results, request.out, meta, figures, request.plot_robots)
    except USER_ERRORS as error:
        return _error(str(error))
    print(
        f"evaluated {len(results)} settings in {wall:.1f} s (compilation "
        f"{meta['compile_s']:.1f} s, drawing layouts {meta['draw_s']:.1f} s, rollouts "
        f"{meta['rollout_s']:.1f} s; outputs {time.perf_counter() - start - wall:.1f} s); "
        f"wrote {', '.join(map(str, written))}",
        file=sys.stderr,
    )
    return 0
