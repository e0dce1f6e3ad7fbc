"""Running the protocol: one compiled, batched rollout per setting.

For every policy, scenario and robot number ("setting") all episodes run in one compiled
program (:func:`rvojax.rollout.run_from_states`, in vmapped groups that each stop when
their episodes end); :class:`Evaluator` measures one setting, :func:`evaluate` runs
them all (optionally in worker processes, see :mod:`rvojax.evaluation.workers`). The
metrics and seeds are those of :mod:`rvojax.evaluation.protocol`.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.env import EnvParams, EnvState, NavigationEnv
from rvojax.evaluation.policies import EvalPolicy, config_key, resolve_policy
from rvojax.evaluation.protocol import (
    DEFAULT_CONDITIONS,
    DEFAULT_EPISODES,
    DEFAULT_ROBOTS,
    DEFAULT_SCENARIOS,
    EvaluationError,
    PaddedScenario,
    SettingResult,
    build_scenario,
    check_conditions,
    episode_keys,
    summarize,
)
from rvojax.evaluation.workers import (
    COMPILER_OPTIONS,
    compiled,
    run_in_workers,
    split_robots,
)
from rvojax.observation import Observation
from rvojax.rollout import reset_episodes, run_from_states, trajectory_record
from rvojax.scenarios import Scenario

Array = jax.Array
# (conditions, scenario name, robots, scenario) of every setting.
Plan = list[tuple[str, str, int, Scenario]]

# Episode 0's state is kept every this many steps; the action cost is the median over
# controller calls on those states (ORCA's cost depends on how crowded a state is).
SNAPSHOT_EVERY = 10


def _zero_obs(env: NavigationEnv, state: EnvState) -> Observation:
    """An all-zero observation batch shaped like ``env.observe`` of ``state (E, ...)``."""
    e = state.active.shape[0]
    shapes = env.observation_shapes
    return Observation(
        proprio=jnp.zeros((e, *shapes["proprio"])),
        neighbours=jnp.zeros((e, *shapes["neighbours"])),
        neighbour_mask=jnp.zeros((e, *shapes["neighbour_mask"]), bool),
    )


def _index(tree: Any, k: int) -> Any:
    return jax.tree.map(lambda x: x[k], tree)


def _median_call_s(
    fn: Callable[..., Any], calls: Sequence[tuple], min_calls: int = 20, min_time: float = 0.2
) -> float:
    """Median wall time (s) of ``fn(*args)`` (blocking on its result), cycling through
    ``calls``: every argument tuple at least once, and at least ``min_calls`` calls and
    ``min_time`` seconds in all (at most 1000 calls)."""
    jax.block_until_ready(fn(*calls[0]))  # warm-up: first-call allocations
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max(min_calls, len(calls)) or (
        time.perf_counter() - start < min_time and len(times) < 1000
    ):
        args = calls[len(times) % len(calls)]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def draw_episodes(
    name: str, scenario: Scenario, robots: int, episodes: int, seed: int
) -> tuple[EnvState, Array]:
    """Initial states and controller keys of a setting's episodes (see
    :func:`~rvojax.evaluation.protocol.episode_keys`); the same for every policy.
    Returns ``(state, act_keys)``."""
    env = NavigationEnv(scenario)
    keys = episode_keys(seed, name, robots, episodes)
    # The initial observation is left out here (the rollout program computes it), so
    # this program holds only the layout generator.
    draw = jax.jit(lambda k: reset_episodes(env, EnvParams.evaluation(), k)[1:])
    # Scenarios are frozen dataclasses: their repr names every constant they use.
    executable, _ = compiled(
        ("draw", repr(scenario), episodes), lambda: draw.lower(keys).compile(COMPILER_OPTIONS)
    )
    return executable(keys)


class Evaluator:
    """Runs settings for one policy, compiling one rollout program per array shape.

    Args:
      policy: the resolved policy, under its conditions (:meth:`EvalPolicy.under`).
      episodes: episodes per setting.
      seed: base seed (see :func:`~rvojax.evaluation.protocol.episode_keys`).
      record_positions: keep episode 0's trajectory of every setting (for the plots).
    """

    def __init__(
        self, policy: EvalPolicy, episodes: int, seed: int, record_positions: bool = False
    ) -> None:
        self.policy = policy
        self.episodes = int(episodes)
        self.seed = int(seed)
        self.record_positions = bool(record_positions)

    def run(
        self,
        name: str,
        scenario: Scenario,
        robots: int,
        initial: tuple[EnvState, Array] | None = None,
    ) -> SettingResult:
        """Evaluate one setting.

        Args:
          name: scenario label (picks the seed stream, see
            :func:`~rvojax.evaluation.protocol.episode_keys`).
          scenario: the layout generator.
          robots: robot number (the cost per robot divides by it).
          initial: ``(state, act_keys)`` from :func:`draw_episodes`, to share the draw
            between policies; drawn here when None.
        """
        policy = self.policy
        env = NavigationEnv(scenario, policy.kappa)
        if initial is None:
            initial = draw_episodes(name, scenario, robots, self.episodes, self.seed)
        state, act_keys = initial
        shape = (scenario.num_slots, scenario.num_segments, scenario.num_discs)
        base_key = (policy.program_key, config_key(policy.env_params), policy.kappa, shape)

        outputs, rollout_s, compile_s = self._rollout(env, base_key, state, act_keys)
        stats, positions, snaps, snap_obs = outputs
        stats = jax.device_get(stats)
        metrics = summarize(stats)
        per_call, cost_compile_s = self._action_cost(base_key, act_keys, snaps, snap_obs)
        robot_steps = robots * float(np.sum(stats.length))
        return SettingResult(
            policy=policy.name,
            conditions=policy.conditions,
            scenario=name,
            robots=int(robots),
            action_cost_ms=per_call * 1e3 / robots,
            seed=self.seed,
            max_steps=int(policy.env_params.max_steps),
            rollout_s=rollout_s,
            compile_s=compile_s,
            cost_compile_s=cost_compile_s,
            robot_steps_per_s=robot_steps / max(rollout_s, 1e-9),
            trajectory=None
            if positions is None
            else trajectory_record(_index(state, 0), positions, stats),
            **metrics,
        )

    def _observe(self, env: NavigationEnv) -> Callable[[EnvState], Observation]:
        """``states (E, ...) -> observations (E, ...)`` as the policy reads them."""
        policy = self.policy

        def observe(states: EnvState) -> Observation:
            # Baselines read the true state only: a zero observation leaves the
            # simulator's observation unused, so XLA drops its computation.
            if not policy.uses_observation:
                return _zero_obs(env, states)
            return jax.vmap(env.observe, in_axes=(0, None))(states, policy.env_params)

        return observe

    def _rollout(
        self, env: NavigationEnv, base_key: tuple, state: EnvState, act_keys: Array
    ) -> tuple[tuple, float, float]:
        """Every episode of the setting in one compiled program.

        Returns ``((stats, positions, snapshots, snapshot_obs), rollout_s, compile_s)``:
        per-episode statistics, episode 0's ``(T + 1, N, 2)`` positions (None unless
        recording), episode 0's states every :data:`SNAPSHOT_EVERY` steps and their
        observations; the rollout's wall time and the compilation time (s, 0 when
        reused).
        """
        policy, record = self.policy, self.record_positions
        env_params = policy.env_params
        observe = self._observe(env)

        # step_env does not depend on the scenario generator, so this program serves
        # every scenario of this shape.
        def program(params, state, act_keys):
            obs = observe(state)
            controller = policy.make_controller(params)
            stats, positions, snaps = run_from_states(
                env,
                env_params,
                controller,
                obs,
                state,
                act_keys,
                record_positions=record,
                chunk_size=policy.chunk_size,
                snapshot_every=SNAPSHOT_EVERY,
            )
            snap_obs = observe(snaps.state)
            return stats, positions[0] if record else None, snaps, snap_obs

        rollout, compile_s = compiled(
            ("rollout", *base_key, self.episodes, record, policy.chunk_size, SNAPSHOT_EVERY),
            lambda: (
                jax.jit(program).lower(policy.params, state, act_keys).compile(COMPILER_OPTIONS)
            ),
        )
        t0 = time.perf_counter()
        outputs = jax.block_until_ready(rollout(policy.params, state, act_keys))
        return outputs, time.perf_counter() - t0, compile_s

    def _action_cost(
        self, base_key: tuple, act_keys: Array, snaps: Any, snap_obs: Observation
    ) -> tuple[float, float]:
        """``(median seconds of one jitted controller call for one environment,
        seconds compiling that call)`` over the states episode 0 went through."""
        policy = self.policy
        env_params = policy.env_params
        calls = [
            (policy.params, act_keys[0], _index(snap_obs, k), _index(snaps.state, k))
            for k in range(int(snaps.count))
        ]

        def act(params, key, obs, state):
            return policy.make_controller(params)(key, obs, state, env_params)

        single, cost_compile_s = compiled(
            ("single", *base_key),
            lambda: jax.jit(act).lower(*calls[0]).compile(COMPILER_OPTIONS),
        )
        return _median_call_s(single, calls), cost_compile_s


def plan_settings(
    scenarios: Sequence[str],
    robots: Sequence[int],
    share_shapes: bool = False,
    conditions: Sequence[str] = ("physical",),
) -> Plan:
    """Every (conditions, scenario, robots) setting, validated up front, ordered robot
    number first so consecutive settings share a compiled program.

    ``share_shapes`` pads every scenario to the largest obstacle count of the requested
    ones (one program per robot number even with the corridor's walls).
    """
    if not scenarios:
        raise EvaluationError("no scenario given")
    if not robots:
        raise EvaluationError("no robot number given")
    conditions = check_conditions(tuple(conditions))
    keys = [(c, s, n) for n in robots for c in conditions for s in scenarios]
    built = {k: build_scenario(k[1], k[2], k[0]) for k in keys}
    if share_shapes:
        seg = max(sc.num_segments for sc in built.values())
        disc = max(sc.num_discs for sc in built.values())
        built = {k: PaddedScenario(v, seg, disc) for k, v in built.items()}
    return [(c, s, n, built[(c, s, n)]) for c, s, n in keys]


def check_run_arguments(episodes: int, max_steps: int | None) -> None:
    """Raise :class:`EvaluationError` unless ``episodes >= 1`` and ``max_steps`` is None
    or ``>= 1``."""
    if episodes < 1:
        raise EvaluationError(f"--episodes must be >= 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise EvaluationError(f"--max-steps must be >= 1, got {max_steps}")


def evaluate(
    policies: Sequence[str | EvalPolicy],
    scenarios: Sequence[str] = DEFAULT_SCENARIOS,
    robots: Sequence[int] = DEFAULT_ROBOTS,
    episodes: int = DEFAULT_EPISODES,
    seed: int = 0,
    max_steps: int | None = None,
    record_positions: bool = False,
    share_shapes: bool = False,
    progress: bool = False,
    workers: int = 1,
    cache_dir: str | os.PathLike | None = None,
    conditions: Sequence[str] = DEFAULT_CONDITIONS,
) -> list[SettingResult]:
    """Run the protocol for every policy, scenario and robot number.

    Args:
      policies: names/paths (see :func:`~rvojax.evaluation.policies.resolve_policy`) or
        resolved policies.
      scenarios: protocol scenario names (``circle``, ``random``, ``corridor``).
      robots: robot numbers.
      episodes: episodes per setting (all in one compiled program).
      seed: base seed.
      max_steps: step limit (default: the protocol's 300).
      record_positions: keep episode 0's trajectory of every setting.
      share_shapes: pad obstacles so one program per robot number serves all scenarios.
      progress: tqdm bar over settings on stderr.
      workers: processes sharing the robot numbers (each compiles only its own
        programs). XLA runs these programs on one core, so a second process uses a
        second core. Needs policies given by name; 1 runs everything here.
      cache_dir: persistent compilation cache for the worker processes (None: none).
      conditions: ``physical`` and/or ``authors`` (see
        :mod:`rvojax.evaluation.protocol`).

    Returns:
      One :class:`SettingResult` per policy, conditions, scenario and robot number, in
      that order. The numbers do not depend on ``workers``.
    """
    check_run_arguments(episodes, max_steps)
    resolved = [p if isinstance(p, EvalPolicy) else resolve_policy(p) for p in policies]
    if not resolved:
        raise EvaluationError("no policy given")
    resolved = [p.with_max_steps(max_steps) for p in resolved]
    conditions = check_conditions(tuple(dict.fromkeys(conditions)))
    plan = plan_settings(scenarios, robots, share_shapes, conditions)
    from tqdm import tqdm

    robots = list(dict.fromkeys(robots))
    by_name = all(isinstance(p, str) for p in policies)
    workers = max(1, min(int(workers), len(robots))) if by_name else 1
    bar = tqdm(total=len(resolved) * len(plan), file=sys.stderr, disable=not progress)
    try:
        if workers == 1:
            results = _run_plan(resolved, plan, episodes, seed, record_positions, bar)
        else:
            config = (
                list(scenarios),
                episodes,
                seed,
                max_steps,
                record_positions,
                share_shapes,
                list(conditions),
            )
            jobs = [(list(policies), b, config) for b in split_robots(robots, workers)]
            results = run_in_workers(_run_bin, jobs, cache_dir, bar)
    finally:
        bar.close()
    groups = [(p.name, c, s) for p in resolved for c in conditions for s in scenarios]
    order = {g: i for i, g in enumerate(groups)}
    results.sort(
        key=lambda r: (order[(r.policy, r.conditions, r.scenario)], robots.index(r.robots))
    )
    return results


def _run_plan(
    policies: Sequence[EvalPolicy],
    plan: Plan,
    episodes: int,
    seed: int,
    record_positions: bool,
    bar: Any,
) -> list[SettingResult]:
    """Every setting of ``plan`` for every policy, in this process; ``bar.update()``
    after each (anything with that method)."""
    results = []
    initial: dict[tuple[str, int, Scenario], tuple[EnvState, Array]] = {}
    for policy in policies:
        evaluators: dict[str, Evaluator] = {}
        for conditions, name, n, scenario in plan:
            if conditions not in evaluators:
                evaluators[conditions] = Evaluator(
                    policy.under(conditions), episodes, seed, record_positions
                )
            if hasattr(bar, "set_description"):
                bar.set_description(f"{policy.name} {conditions} {name} {n}")
            draw_s = 0.0
            if (name, n, scenario) not in initial:  # drawn once, shared by the policies
                t0 = time.perf_counter()
                initial[(name, n, scenario)] = draw_episodes(name, scenario, n, episodes, seed)
                draw_s = time.perf_counter() - t0
            result = evaluators[conditions].run(name, scenario, n, initial[(name, n, scenario)])
            result.draw_s = draw_s
            results.append(result)
            bar.update()
    return results


def _run_bin(policies: list[str], robots: list[int], config: tuple, bar: Any) -> list:
    """A worker process's share: every setting of ``robots`` for every policy (by name)."""
    scenarios, episodes, seed, max_steps, record_positions, share_shapes, conditions = config
    resolved = [resolve_policy(p).with_max_steps(max_steps) for p in policies]
    plan = plan_settings(scenarios, robots, share_shapes, conditions)
    return _run_plan(resolved, plan, episodes, seed, record_positions, bar)
