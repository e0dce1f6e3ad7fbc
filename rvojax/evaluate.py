"""The paper's evaluation protocol (SPEC section 7), batched: ``python eval.py --help``.

For every policy, scenario and robot number ("setting") all episodes run in one compiled
program (:func:`rvojax.rollout.run_from_states`, in vmapped groups that each stop when
their episodes end) under ``EnvParams.evaluation()``: sensing range 4 m, 300 steps,
true-contact collisions, the episode ending at the first collision, deterministic (mean)
action, and the action scale ``mu`` the policy was trained with. Reported per setting:

* ``success_rate``: fraction of episodes in which every robot reached its goal (within
  0.2 m) with no collision before the step limit.
* ``travel_time_mean`` / ``_std`` (steps of 0.1 s): the step at which the last robot
  arrived, over the successful episodes only (population std; ``None`` when no episode
  succeeded).
* ``avg_speed_mean`` / ``_std`` (m/s): over all episodes, of
  :attr:`~rvojax.rollout.EpisodeStats.mean_speed`: each robot's mean forward speed
  ``|v|`` over the steps it was still moving (until it arrived, collided or the episode
  ended), averaged over the robots of the episode.
* ``collisions`` / ``timeouts``: number of episodes that ended with a collision / with
  robots still moving at the step limit.
* ``action_cost_ms``: median wall time of one jitted controller call for ONE environment
  (all its robots), after compilation, divided by the robot count: the cost of one
  control action per robot. The calls cycle through the states episode 0 passed every
  10 steps (ORCA's cost grows with crowding). The batched throughput of the whole
  rollout (controller and simulator, all episodes) is ``robot_steps_per_s``.

Seeds: episode ``i`` of a setting resets from
``fold_in(fold_in(fold_in(key(seed), scenario_id), robots), i)``, so every policy meets
the same layouts, a rerun with the same arguments gives the identical table, and adding
episodes keeps the first ones. Compilation is shared: the rollout program depends only on
the array shapes, so one program per robot number serves every scenario with the same
obstacle count (circle and random have none), and one per network architecture serves
every policy with that architecture.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.baselines import DesiredVelocityController, NHOrcaController, OrcaController
from rvojax.checkpoint import CheckpointError, load_policy, shipped_policies
from rvojax.controller import Controller
from rvojax.env import EnvParams, EnvState, NavigationEnv
from rvojax.networks import ActorCritic
from rvojax.observation import Observation
from rvojax.rollout import EpisodeStats, reset_episodes, run_from_states
from rvojax.scenarios import Layout, Scenario, make_scenario, scenario_names
from rvojax.serialization import to_dict
from rvojax.validation import ConfigError

Array = jax.Array

DEFAULT_SCENARIOS = ("circle", "random")
DEFAULT_ROBOTS = (6, 10, 14, 16, 20)
DEFAULT_EPISODES = 100
BUILTIN_POLICIES = ("desired", "orca", "nh-orca")
# Fixed per-scenario stream ids for the episode seeds (never reorder: results depend on them).
SCENARIO_IDS = {"circle": 0, "random": 1, "corridor": 2}
OTHER_SCENARIO_ID = 99  # user-built scenarios passed to Evaluator.run under another name
# LLVM -O1 instead of XLA's default -O2: compiles about 40 % faster here with the same
# speed and bit-identical results measured on the rollout programs (-O0 changes results
# and runs 3x slower). Compilation is a large share of a 5-minute protocol run.
COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}
# Episodes stepped together. XLA on this CPU runs these programs on one core and gets
# the same time per environment step from 1 to 100 episodes in a batch, so small groups
# win by stopping when their own episodes end instead of the slowest of all (measured
# 2x for ORCA at 20 robots, whose episodes last 70 to 300 steps). The network keeps
# groups of 10 for its matrix products.
BASELINE_CHUNK = 1
NETWORK_CHUNK = 10
# Episode 0's state is kept every this many steps; the action cost is the median over
# controller calls on those states (ORCA's cost depends on how crowded a state is).
SNAPSHOT_EVERY = 10
SUMMARY_KEYS = (
    "policy",
    "scenario",
    "robots",
    "episodes",
    "success_rate",
    "travel_time_mean",
    "travel_time_std",
    "avg_speed_mean",
    "avg_speed_std",
    "collisions",
    "timeouts",
    "action_cost_ms",
)

# Paper Table III (circle: 9 m x 9 m, radius 4 m; random: 10 m x 10 m; sensing range
# 4 m; 100 episodes): (success rate, travel time mean, std (steps), speed mean, std (m/s)).
# Read from the paper's LaTeX source (SPEC section 7 quotes the RL-RVO means and the
# NH-ORCA success rates). The 8-robot entries (and the corridor's only one) are RL-RVO's
# row of Table IV (the ablation), which gives no standard deviations.
PAPER_RESULTS: dict[str, dict[str, dict[int, tuple[float, ...]]]] = {
    "RL-RVO": {
        "circle": {
            6: (1.00, 78.29, 4.48, 1.09, 0.06),
            10: (0.99, 90.23, 4.16, 0.98, 0.04),
            14: (0.97, 103.13, 5.04, 0.88, 0.04),
            16: (0.93, 111.75, 7.88, 0.83, 0.05),
            20: (0.90, 128.62, 9.52, 0.76, 0.07),
            8: (1.00, 83.75, math.nan, 1.04, math.nan),
        },
        "random": {
            6: (1.00, 75.24, 17.59, 0.75, 0.13),
            10: (0.98, 85.88, 13.49, 0.70, 0.11),
            14: (0.97, 95.88, 17.12, 0.63, 0.10),
            16: (0.96, 106.91, 25.10, 0.60, 0.12),
            20: (0.92, 115.25, 21.22, 0.56, 0.13),
            8: (1.00, 79.71, math.nan, 0.73, math.nan),
        },
        "corridor": {8: (0.89, 84.23, math.nan, 0.89, math.nan)},
    },
    "NH-ORCA": {
        "circle": {
            6: (1.00, 79.26, 6.63, 1.15, 0.09),
            10: (1.00, 91.32, 20.30, 0.94, 0.12),
            14: (0.97, 116.25, 16.59, 0.77, 0.10),
            16: (0.89, 130.43, 25.04, 0.72, 0.12),
            20: (0.80, 143.51, 27.89, 0.70, 0.13),
        },
        "random": {
            6: (0.94, 77.41, 15.49, 0.82, 0.12),
            10: (0.92, 92.53, 23.38, 0.68, 0.19),
            14: (0.84, 97.38, 32.55, 0.62, 0.17),
            16: (0.70, 109.41, 35.18, 0.57, 0.21),
            20: (0.65, 122.33, 39.96, 0.52, 0.21),
        },
    },
}


class EvaluationError(ValueError):
    """A user error (bad policy, scenario, robot number, ...): one line, no traceback."""


# ------------------------------------------------------------------------ policies


@dataclasses.dataclass(frozen=True, eq=False)
class NetworkController:
    """The deterministic RL-RVO action ``tanh(actor(encoder(obs)))`` with the network
    parameters as an explicit (traceable) pytree, so one compiled program serves every
    policy of the same architecture."""

    network: ActorCritic
    params: Any
    name: str = "policy"

    def __call__(self, key: Array, obs: Observation, state: EnvState, params: EnvParams) -> Array:
        del key, state, params  # deterministic, observation only
        return self.network.apply(self.params, obs, method=ActorCritic.action_mean)


@dataclasses.dataclass(frozen=True, eq=False)
class EvalPolicy:
    """A policy resolved for evaluation.

    Attributes:
      name: what the user asked for (builtin name, shipped name or path).
      kind: ``desired``, ``orca``, ``nh-orca`` or ``network``.
      env_params: the evaluation :class:`EnvParams` (with the policy's ``mu``).
      kappa: neighbour slots of the observation the policy reads.
      params: network parameters passed to the compiled programs (``None`` for baselines).
      make_controller: ``params -> Controller`` (called inside the traced programs).
      program_key: hashable identity of the compiled programs apart from array shapes.
      description: one line for logs and the JSON metadata.
      chunk_size: episodes stepped together (see
        :func:`rvojax.rollout.run_from_states`).
      uses_observation: the controller reads the observation (False: it gets zeros,
        and the observation is never computed).
    """

    name: str
    kind: str
    env_params: EnvParams
    kappa: int
    params: Any
    make_controller: Callable[[Any], Controller]
    program_key: tuple
    description: str
    chunk_size: int | None = None
    uses_observation: bool = True

    def with_max_steps(self, max_steps: int | None) -> EvalPolicy:
        if max_steps is None:
            return self
        return dataclasses.replace(self, env_params=self.env_params.replace(max_steps=max_steps))


def _builtin(name: str, controller: Controller, description: str) -> EvalPolicy:
    return EvalPolicy(
        name=name,
        kind=name,
        env_params=EnvParams.evaluation(),
        kappa=5,
        params=None,
        make_controller=lambda _: controller,
        program_key=(name, repr(controller)),
        description=description,
        chunk_size=BASELINE_CHUNK,
        uses_observation=False,
    )


def resolve_policy(name: str) -> EvalPolicy:
    """``desired``, ``orca``, ``nh-orca``, or a shipped policy name / policy path
    (anything :func:`rvojax.checkpoint.load_policy` reads).

    Raises:
      EvaluationError: unknown name, or a missing, corrupt or incompatible policy file.
    """
    name = name.strip()
    if not name:
        raise EvaluationError("empty policy name")
    if name == "desired":
        return _builtin(name, DesiredVelocityController(), "naive desired-velocity controller")
    if name == "orca":
        return _builtin(name, OrcaController(), "ORCA (RVO2 2.0.3 algorithm, holonomic)")
    if name == "nh-orca":
        return _builtin(name, NHOrcaController(), "NH-ORCA (ORCA with differential-drive bound)")
    try:
        policy = load_policy(name)
    except CheckpointError as error:
        text = str(error)
        if text.startswith("no policy found") and not _looks_like_path(name):
            shipped = ", ".join(shipped_policies()) or "none yet"
            text = (
                f"unknown policy {name!r}: not one of {', '.join(BUILTIN_POLICIES)}, not a "
                f"shipped policy (shipped: {shipped}) and no policy file or directory of "
                "that name"
            )
        raise EvaluationError(text) from error
    except Exception as error:  # anything else a malformed file can raise on loading
        raise EvaluationError(f"{name}: cannot load policy ({error})") from error
    config = policy.config
    network = ActorCritic(config.network)
    return EvalPolicy(
        name=name,
        kind="network",
        env_params=policy.evaluation_params(),
        kappa=config.kappa,
        params=policy.params,
        make_controller=lambda p: NetworkController(network, p, name),
        program_key=("network", _config_key(config.network)),
        description=f"RL-RVO policy {name} (trained config {config.name!r}, "
        f"mu = {config.env.action_scale})",
        chunk_size=NETWORK_CHUNK,
    )


def _looks_like_path(name: str) -> bool:
    return os.sep in name or name.endswith(".npz") or os.path.exists(name)


def _config_key(config: Any) -> str:
    """A hashable identity of a config dataclass (a network or environment config)."""
    return json.dumps(to_dict(config), sort_keys=True)


# ------------------------------------------------------------------------ settings


@dataclasses.dataclass(frozen=True)
class PaddedScenario:
    """A scenario whose layouts carry extra masked segments and discs, so that it shares
    compiled programs with a scenario of that many obstacles (masked obstacles are
    ignored exactly by the observation, collision and ORCA code)."""

    base: Scenario
    segments: int
    discs: int = 0

    @property
    def num_slots(self) -> int:
        return self.base.num_slots

    @property
    def num_segments(self) -> int:
        return max(self.segments, self.base.num_segments)

    @property
    def num_discs(self) -> int:
        return max(self.discs, self.base.num_discs)

    def __call__(self, key: Array) -> Layout:
        return self.base(key).padded(self.num_slots, self.num_segments, self.num_discs)


def parse_robots(text: str) -> tuple[int, ...]:
    """``"6,10,14"`` -> ``(6, 10, 14)`` (duplicates dropped, order kept)."""
    values = []
    for part in text.split(","):
        part = part.strip()
        try:
            value = int(part)
        except ValueError:
            raise EvaluationError(
                f"bad robot number {part!r} in --robots {text!r}: expected positive integers "
                "separated by commas, e.g. 6,10,14,16,20"
            ) from None
        if value < 1:
            raise EvaluationError(f"bad robot number {value} in --robots {text!r}: must be >= 1")
        if value not in values:
            values.append(value)
    return tuple(values)


def parse_list(text: str) -> tuple[str, ...]:
    """``"a, b,,a"`` -> ``("a", "b")``."""
    items: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if part and part not in items:
            items.append(part)
    return tuple(items)


def build_scenario(name: str, robots: int) -> Scenario:
    """The named protocol scenario (SPEC section 7 defaults) with ``robots`` robots."""
    if name not in SCENARIO_IDS:
        raise EvaluationError(
            f"unknown scenario {name!r}; choose from {', '.join(scenario_names())}"
        )
    try:
        return make_scenario(name, robots)
    except ConfigError as error:
        raise EvaluationError(f"infeasible setting ({name}, {robots} robots): {error}") from error


def episode_keys(seed: int, scenario: str, robots: int, episodes: int) -> Array:
    """``(episodes,)`` reset keys of a setting (see the module docstring)."""
    stream = SCENARIO_IDS.get(scenario, OTHER_SCENARIO_ID)
    base = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), stream), robots)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(episodes))


# ------------------------------------------------------------------------ results


@dataclasses.dataclass
class SettingResult:
    """Everything measured for one (policy, scenario, robots) setting.

    The protocol's metrics are described in the module docstring. Also:

    Attributes:
      seed, max_steps: the base seed and the step limit.
      mean_length, max_length: episode length (steps), mean and maximum.
      arrived_fraction: robots that reached their goal, over all robots and episodes.
      avg_speed_success_mean: ``avg_speed_mean`` over the successful episodes only.
      team_speed_mean, team_speed_std: :func:`team_speed` (SPEC section 7's wording:
        robots that already arrived count as standing still until the episode ends),
        mean/std over all episodes (m/s).
      rollout_s: wall time of the compiled rollout of all episodes (s).
      robot_steps_per_s: simulated robot-steps (robots x steps of every episode until
        it ended) per second of ``rollout_s``: the batched throughput, controller and
        simulator together.
      compile_s: compilation of the rollout program (0 when an earlier setting's was
        reused) (s).
      cost_compile_s: compilation of the one-environment controller call (s).
      draw_s: drawing the episodes' layouts, compilation included (s).
      trajectory: (not serialised) episode 0's positions and layout, for the plots.
    """

    policy: str
    scenario: str
    robots: int
    episodes: int
    success_rate: float
    travel_time_mean: float | None
    travel_time_std: float | None
    avg_speed_mean: float
    avg_speed_std: float
    collisions: int
    timeouts: int
    action_cost_ms: float
    seed: int
    max_steps: int
    mean_length: float
    max_length: int
    rollout_s: float
    compile_s: float
    cost_compile_s: float
    robot_steps_per_s: float
    arrived_fraction: float
    avg_speed_success_mean: float | None
    team_speed_mean: float | None = None
    team_speed_std: float | None = None
    draw_s: float = 0.0
    trajectory: dict[str, np.ndarray] | None = dataclasses.field(default=None, repr=False)

    def summary(self) -> dict[str, Any]:
        """The entry of ``eval.py --json`` (exactly :data:`SUMMARY_KEYS`)."""
        return {k: getattr(self, k) for k in SUMMARY_KEYS}

    def to_json(self) -> dict[str, Any]:
        """Every figure (JSON-safe; ``None`` for undefined values)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out.pop("trajectory")
        return out


def team_speed(positions: Array, active: Array, length: Array, dt: float) -> Array:
    """``(E,)`` SPEC section 7's wording of the average speed: per step, the mean speed
    over ALL robots (those already arrived count as 0), averaged over the episode's
    steps (m/s). From the recorded ``(E, T + 1, N, 2)`` positions: the path of each
    robot (chords of its arcs, at most 0.1 % short at 1.5 rad/s) over
    ``robots x length x dt``."""
    step = jnp.sqrt(jnp.sum(jnp.diff(positions, axis=1) ** 2, axis=-1))  # (E, T, N)
    path = jnp.sum(jnp.where(active[:, None, :], step, 0.0), axis=(1, 2))
    robots = jnp.maximum(jnp.sum(active, axis=1), 1)
    return path / (robots * jnp.maximum(length, 1) * dt)


def summarize(stats: EpisodeStats, team: np.ndarray | None = None) -> dict[str, Any]:
    """The protocol's metrics of one setting from per-episode statistics (NumPy);
    ``team`` is :func:`team_speed` per episode (optional)."""
    success = np.asarray(stats.success, bool)
    travel = np.asarray(stats.travel_steps, np.float64)[success]
    speed = np.asarray(stats.mean_speed, np.float64)
    arrived = np.asarray(stats.arrived, bool)
    return dict(
        episodes=int(success.size),
        success_rate=float(success.mean()),
        travel_time_mean=float(travel.mean()) if travel.size else None,
        travel_time_std=float(travel.std()) if travel.size else None,
        avg_speed_mean=float(speed.mean()),
        avg_speed_std=float(speed.std()),
        avg_speed_success_mean=float(speed[success].mean()) if success.any() else None,
        collisions=int(np.sum(stats.collision)),
        timeouts=int(np.sum(stats.timeout)),
        mean_length=float(np.mean(stats.length)),
        max_length=int(np.max(stats.length)),
        arrived_fraction=float(arrived.sum() / max(arrived.shape[1] * arrived.shape[0], 1)),
        team_speed_mean=None if team is None else float(np.mean(team)),
        team_speed_std=None if team is None else float(np.std(team)),
    )


# ------------------------------------------------------------------------ running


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


# Compiled programs of this process, by everything they depend on (policy kind and
# architecture, environment parameters, array shapes, options): evaluating another
# policy of the same architecture, or the same setting again, compiles nothing.
_COMPILED: dict[tuple, Any] = {}


def _compiled(key: tuple, build: Callable[[], Any]) -> tuple[Any, float]:
    """``(executable, seconds spent compiling it now)`` from the process cache."""
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    executable = build()
    _COMPILED[key] = executable
    return executable, time.perf_counter() - t0


def draw_episodes(
    name: str, scenario: Scenario, robots: int, episodes: int, seed: int
) -> tuple[EnvState, Array]:
    """Initial states and controller keys of a setting's episodes (see
    :func:`episode_keys`); the same for every policy. Returns ``(state, act_keys)``."""
    env = NavigationEnv(scenario)
    keys = episode_keys(seed, name, robots, episodes)
    # The initial observation is left out here (the rollout program computes it), so
    # this program holds only the layout generator.
    draw = jax.jit(lambda k: reset_episodes(env, EnvParams.evaluation(), k)[1:])
    # Scenarios are frozen dataclasses: their repr names every constant they use.
    executable, _ = _compiled(
        ("draw", repr(scenario), episodes), lambda: draw.lower(keys).compile(COMPILER_OPTIONS)
    )
    return executable(keys)


class Evaluator:
    """Runs settings for one policy, compiling one rollout program per array shape.

    Args:
      policy: the resolved policy.
      episodes: episodes per setting.
      seed: base seed (see :func:`episode_keys`).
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
          name: scenario label (picks the seed stream, see :func:`episode_keys`).
          scenario: the layout generator.
          robots: robot number (the cost per robot divides by it).
          initial: ``(state, act_keys)`` from :func:`draw_episodes`, to share the draw
            between policies; drawn here when None.
        """
        policy = self.policy
        env_params = policy.env_params
        env = NavigationEnv(scenario, policy.kappa)
        if initial is None:
            initial = draw_episodes(name, scenario, robots, self.episodes, self.seed)
        state, act_keys = initial
        shape = (scenario.num_slots, scenario.num_segments, scenario.num_discs)

        record = self.record_positions
        base_key = (policy.program_key, _config_key(env_params), policy.kappa, shape)

        # step_env does not depend on the scenario generator, so this program serves
        # every scenario of this shape.
        def observe(states: EnvState) -> Observation:
            # Baselines read the true state only: a zero observation leaves the
            # simulator's observation unused, so XLA drops its computation.
            if not policy.uses_observation:
                return _zero_obs(env, states)
            return jax.vmap(env.observe, in_axes=(0, None))(states, env_params)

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
                record_positions=True,  # for the team speed; only episode 0's leave
                chunk_size=policy.chunk_size,
                snapshot_every=SNAPSHOT_EVERY,
            )
            snap_obs = observe(snaps.state)
            team = team_speed(positions, state.active, stats.length, env_params.dt)
            return stats, positions[0] if record else None, snaps, snap_obs, team

        rollout, compile_s = _compiled(
            ("rollout", *base_key, self.episodes, record, policy.chunk_size, SNAPSHOT_EVERY),
            lambda: (
                jax.jit(program).lower(policy.params, state, act_keys).compile(COMPILER_OPTIONS)
            ),
        )
        t0 = time.perf_counter()
        stats, positions, snaps, snap_obs, team = jax.block_until_ready(
            rollout(policy.params, state, act_keys)
        )
        rollout_s = time.perf_counter() - t0
        stats = jax.device_get(stats)
        metrics = summarize(stats, np.asarray(team))

        # The states episode 0 went through, every SNAPSHOT_EVERY steps.
        count = int(snaps.count)
        calls = [
            (policy.params, act_keys[0], _index(snap_obs, k), _index(snaps.state, k))
            for k in range(count)
        ]

        def act(params, key, obs, state):
            return policy.make_controller(params)(key, obs, state, env_params)

        single, cost_compile_s = _compiled(
            ("single", *base_key),
            lambda: jax.jit(act).lower(*calls[0]).compile(COMPILER_OPTIONS),
        )
        per_call = _median_call_s(single, calls)

        trajectory = None
        if positions is not None:
            first = _index(state, 0)
            length = int(stats.length[0])
            trajectory = dict(
                positions=np.asarray(positions[: length + 1]),
                goal=np.asarray(first.goal),
                radius=np.asarray(first.radius),
                active=np.asarray(first.active),
                segments=np.asarray(first.segment)[np.asarray(first.segment_mask)],
                arrived=np.asarray(stats.arrived[0]),
                collided=np.asarray(stats.collided[0]),
                arrival_step=np.asarray(stats.arrival_step[0]),
                success=np.asarray(stats.success[0]),
                length=np.asarray(length),
            )
        robot_steps = robots * float(np.sum(stats.length))
        return SettingResult(
            policy=policy.name,
            scenario=name,
            robots=int(robots),
            action_cost_ms=per_call * 1e3 / robots,
            seed=self.seed,
            max_steps=int(env_params.max_steps),
            rollout_s=rollout_s,
            compile_s=compile_s,
            cost_compile_s=cost_compile_s,
            robot_steps_per_s=robot_steps / max(rollout_s, 1e-9),
            trajectory=trajectory,
            **metrics,
        )


def plan_settings(
    scenarios: Sequence[str], robots: Sequence[int], share_shapes: bool = False
) -> list[tuple[str, int, Scenario]]:
    """Every (scenario, robots) setting, validated up front, ordered robot number first
    so consecutive settings share a compiled program.

    ``share_shapes`` pads every scenario to the largest obstacle count of the requested
    ones (one program per robot number even with the corridor's walls).
    """
    if not scenarios:
        raise EvaluationError("no scenario given")
    if not robots:
        raise EvaluationError("no robot number given")
    built = {(s, n): build_scenario(s, n) for n in robots for s in scenarios}
    if share_shapes:
        seg = max(sc.num_segments for sc in built.values())
        disc = max(sc.num_discs for sc in built.values())
        built = {k: PaddedScenario(v, seg, disc) for k, v in built.items()}
    return [(s, n, built[(s, n)]) for n in robots for s in scenarios]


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
) -> list[SettingResult]:
    """Run the protocol for every policy, scenario and robot number.

    Args:
      policies: names/paths (see :func:`resolve_policy`) or resolved policies.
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

    Returns:
      One :class:`SettingResult` per policy, scenario and robot number, in the order
      policy, scenario, robots. The numbers do not depend on ``workers``.
    """
    if episodes < 1:
        raise EvaluationError(f"--episodes must be >= 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise EvaluationError(f"--max-steps must be >= 1, got {max_steps}")
    resolved = [p if isinstance(p, EvalPolicy) else resolve_policy(p) for p in policies]
    if not resolved:
        raise EvaluationError("no policy given")
    plan = plan_settings(scenarios, robots, share_shapes)
    from tqdm import tqdm

    robots = list(dict.fromkeys(robots))
    by_name = all(isinstance(p, str) for p in policies)
    workers = max(1, min(int(workers), len(robots))) if by_name else 1
    bar = tqdm(total=len(resolved) * len(plan), file=sys.stderr, disable=not progress)
    try:
        if workers == 1:
            results = _run_plan(resolved, plan, episodes, seed, max_steps, record_positions, bar)
        else:
            config = (list(scenarios), episodes, seed, max_steps, record_positions, share_shapes)
            results = _run_in_workers(list(policies), robots, config, workers, cache_dir, bar)
    finally:
        bar.close()
    order = {(p.name, s): i for i, (p, s) in enumerate((p, s) for p in resolved for s in scenarios)}
    results.sort(key=lambda r: (order[(r.policy, r.scenario)], robots.index(r.robots)))
    return results


def _run_plan(
    policies: Sequence[EvalPolicy],
    plan: Sequence[tuple[str, int, Scenario]],
    episodes: int,
    seed: int,
    max_steps: int | None,
    record_positions: bool,
    bar: Any,
) -> list[SettingResult]:
    """Every setting of ``plan`` for every policy, in this process; ``bar.update()``
    after each (anything with that method)."""
    results = []
    initial: dict[tuple[str, int], tuple[EnvState, Array]] = {}
    for policy in policies:
        evaluator = Evaluator(policy.with_max_steps(max_steps), episodes, seed, record_positions)
        for name, n, scenario in plan:
            if hasattr(bar, "set_description"):
                bar.set_description(f"{policy.name} {name} {n}")
            draw_s = 0.0
            if (name, n) not in initial:  # drawn once, shared by the policies
                t0 = time.perf_counter()
                initial[(name, n)] = draw_episodes(name, scenario, n, episodes, seed)
                draw_s = time.perf_counter() - t0
            result = evaluator.run(name, scenario, n, initial[(name, n)])
            result.draw_s = draw_s
            results.append(result)
            bar.update()
    return results


def split_robots(robots: Sequence[int], workers: int) -> list[list[int]]:
    """Robot numbers dealt to ``workers`` bins, largest first to the least loaded bin
    (cost ~ robots^1.5 per setting plus a compilation ~ that of a 10-robot setting)."""
    bins: list[list[int]] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for n in sorted(robots, reverse=True):
        k = load.index(min(load))
        bins[k].append(n)
        load[k] += n**1.5 + 10**1.5
    return [b for b in bins if b]


class _QueueBar:
    """Progress from a worker process: one message per finished setting."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue

    def update(self) -> None:
        self.queue.put(1)


_WORKER_QUEUE: Any = None


def _worker_init(queue: Any, cache_dir: str | None) -> None:
    global _WORKER_QUEUE
    _WORKER_QUEUE = queue
    if cache_dir is not None:
        enable_compilation_cache(Path(cache_dir))


def _worker_run(policies: list[str], robots: list[int], config: tuple) -> list[SettingResult]:
    scenarios, episodes, seed, max_steps, record_positions, share_shapes = config
    resolved = [resolve_policy(p) for p in policies]
    plan = plan_settings(scenarios, robots, share_shapes)
    bar = _QueueBar(_WORKER_QUEUE)
    return _run_plan(resolved, plan, episodes, seed, max_steps, record_positions, bar)


def _run_in_workers(
    policies: list[str],
    robots: list[int],
    config: tuple,
    workers: int,
    cache_dir: str | os.PathLike | None,
    bar: Any,
) -> list[SettingResult]:
    """The settings dealt by robot number to ``workers`` spawned processes."""
    import multiprocessing
    import queue as queue_module
    from concurrent.futures import ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    # spawn, not fork: a forked JAX runtime is unsafe.
    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    bins = split_robots(robots, workers)
    cache = None if cache_dir is None else str(cache_dir)
    with ProcessPoolExecutor(
        len(bins), mp_context=context, initializer=_worker_init, initargs=(messages, cache)
    ) as pool:
        futures = [pool.submit(_worker_run, policies, b, config) for b in bins]
        pending = set(futures)
        while True:
            _, pending = wait(pending, timeout=0.2)
            try:
                while True:
                    messages.get_nowait()
                    bar.update()
            except queue_module.Empty:
                pass
            if not pending:
                break
        try:
            results = [r for f in futures for r in f.result()]
        except BrokenProcessPool as error:
            raise EvaluationError(
                f"a worker process died ({error}); rerun with --workers 1 (a script calling "
                "evaluate(workers=...) needs an `if __name__ == '__main__':` guard)"
            ) from error
    return results


# ------------------------------------------------------------------------ reports


def _num(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


def _pair(mean: float | None, std: float | None) -> str:
    if mean is None or math.isnan(mean):
        return "-"
    return f"{mean:.2f}/{_num(std)}"


def _paper_success(x: float) -> str:
    return "1" if x == 1.0 else f"{x:.2f}"


def markdown_table(results: Sequence[SettingResult | dict[str, Any]], paper: bool = True) -> str:
    """Paper Table III layout: per scenario, rows = robot numbers, column groups success /
    travel time (mean/std) / average speed (mean/std), ours beside the paper's RL-RVO and
    NH-ORCA; then collisions, timeouts and action cost per setting."""
    rows = [r.to_json() if isinstance(r, SettingResult) else dict(r) for r in results]
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    by = {(r["policy"], r["scenario"], r["robots"]): r for r in rows}
    out = []
    for scenario in scenarios:
        robots = sorted({r["robots"] for r in rows if r["scenario"] == scenario})
        refs = [m for m in PAPER_RESULTS if paper and scenario in PAPER_RESULTS[m]]
        names = [f"`{p}`" for p in policies] + [f"{m} (paper)" for m in refs]
        episodes = sorted({r["episodes"] for r in rows if r["scenario"] == scenario})
        out.append(
            f"### {scenario} scenario (sensing range 4 m, "
            f"{'/'.join(map(str, episodes))} episodes per setting)"
        )
        out.append("")
        header = ["Robots"]
        for group in ("Success", "Travel time (steps) / std", "Avg speed (m/s) / std"):
            header += [f"{group}: {n}" for n in names]
        out.append("| " + " | ".join(header) + " |")
        out.append("|" + "|".join(["---:"] * len(header)) + "|")
        for n in robots:
            cells: dict[str, list[str]] = {"s": [], "t": [], "v": []}
            for p in policies:
                r = by.get((p, scenario, n))
                if r is None:
                    cells["s"].append("")
                    cells["t"].append("")
                    cells["v"].append("")
                    continue
                cells["s"].append(_num(r["success_rate"]))
                cells["t"].append(_pair(r["travel_time_mean"], r["travel_time_std"]))
                cells["v"].append(_pair(r["avg_speed_mean"], r["avg_speed_std"]))
            for m in refs:
                ref = PAPER_RESULTS[m][scenario].get(n)
                cells["s"].append(_paper_success(ref[0]) if ref else "")
                cells["t"].append(_pair(ref[1], ref[2]) if ref else "")
                cells["v"].append(_pair(ref[3], ref[4]) if ref else "")
            out.append("| " + " | ".join([str(n), *cells["s"], *cells["t"], *cells["v"]]) + " |")
        out.append("")
    out.append("### Failures and cost (ours)")
    out.append("")
    header = ["Scenario", "Robots"]
    for group in ("Collisions", "Timeouts", "Team speed (m/s) / std", "Action cost (ms/robot)"):
        header += [f"{group}: `{p}`" for p in policies]
    out.append("| " + " | ".join(header) + " |")
    out.append("|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|")
    for scenario in scenarios:
        for n in sorted({r["robots"] for r in rows if r["scenario"] == scenario}):
            got = [by.get((p, scenario, n)) for p in policies]
            cells = [scenario, str(n)]
            cells += [str(r["collisions"]) if r else "" for r in got]
            cells += [str(r["timeouts"]) if r else "" for r in got]
            cells += [
                _pair(r.get("team_speed_mean"), r.get("team_speed_std")) if r else "" for r in got
            ]
            cells += [f"{r['action_cost_ms']:.4f}" if r else "" for r in got]
            out.append("| " + " | ".join(cells) + " |")
    out.append("")
    out.append(
        "Success: every robot reaches its goal (0.2 m) without a collision (true body "
        "contact) within the step limit. Travel time: step at which the last robot arrives, "
        "over successful episodes (population std). Avg speed: per episode, each robot's "
        "mean |v| over the steps it was moving, averaged over the robots; mean/std over "
        "all episodes. Team speed (SPEC section 7's wording): per step the mean |v| over all "
        "robots, those already arrived counting 0, averaged over the episode. Action cost: "
        "median time of one jitted controller call for one "
        "environment divided by its robot count. Paper numbers: RL-RVO and NH-ORCA from "
        "Table III of Han et al. (RA-L 2022); 8-robot rows from its Table IV (no std)."
    )
    return "\n".join(out) + "\n"


def _label(name: str) -> str:
    """A directory-safe short label of a policy name or path."""
    path = Path(name)
    base = path.parent.name if path.name == "policy.npz" else path.name
    if base in ("best", "final") and path.parent.name:
        base = f"{path.parent.name}-{base}"
    return re.sub(r"[^A-Za-z0-9._-]+", "_", base or "policy")


def default_out_dir(policies: Sequence[str]) -> Path:
    return Path("eval_out") / "+".join(_label(p) for p in policies)


def write_outputs(
    results: Sequence[SettingResult],
    out: Path,
    meta: dict[str, Any],
    figures: bool,
    plot_robots: int | None,
) -> list[Path]:
    """Write ``results.json``, ``table.md`` and (optionally) the PNG figures to ``out``."""
    written = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        table = out / "table.md"
        table.write_text(markdown_table(results))
        data = out / "results.json"
        payload = {
            "meta": meta,
            "results": [r.to_json() for r in results],
            "paper": {
                m: {s: {str(n): list(v) for n, v in rows.items()} for s, rows in sc.items()}
                for m, sc in PAPER_RESULTS.items()
            },
        }
        data.write_text(json.dumps(_json_safe(payload), indent=2) + "\n")
        written += [table, data]
        if figures:
            from rvojax import rendering

            records = [r.to_json() for r in results]
            written.append(rendering.plot_metrics(records, out / "metrics.png"))
            for policy in dict.fromkeys(r.policy for r in results):
                panels = [
                    (r.scenario, r.trajectory)
                    for r in results
                    if r.policy == policy and r.trajectory is not None and r.robots == plot_robots
                ]
                if panels:
                    path = out / f"trajectories_{_label(policy)}.png"
                    written.append(rendering.plot_trajectory_panels(panels, path, policy=policy))
    except OSError as error:
        raise EvaluationError(f"cannot write results to {out}: {error}") from error
    return written


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.generic):
        return _json_safe(x.item())
    return x


# ------------------------------------------------------------------------------- CLI


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``error: ...``, exit status 2), like every other
    bad input of this CLI."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="python eval.py",
        description=(
            "Evaluate navigation policies on the RL-RVO paper's protocol (SPEC section 7): "
            "all episodes of a setting in parallel, deterministic action, sensing range "
            "4 m, step limit 300, true-contact collisions. Writes a Table III-style "
            "markdown table (ours beside the paper's RL-RVO and NH-ORCA), results.json "
            "with every figure, and PNG figures to --out."
        ),
        epilog=(
            "Metrics: success = every robot within 0.2 m of its goal, no collision, within "
            "the step limit; travel time = step at which the last robot arrives, over "
            "successful episodes; average speed = per episode, each robot's mean |v| over "
            "the steps it was moving, averaged over robots (mean/std over all episodes); "
            "action cost = median time of one jitted controller call for one environment "
            "divided by its robots. Exit status 2 with one 'error: ...' line on bad input. "
            "Examples: python eval.py --policy orca,nh-orca; python eval.py --policy "
            "runs/default --robots 10,20 --episodes 50 --json"
        ),
    )
    parser.add_argument(
        "--policy",
        default="default",
        help="comma-separated policies: desired (naive straight-to-goal), orca, nh-orca, "
        "a shipped policy name (e.g. default), a policy directory or policy.npz file, or "
        "a training run directory (its best/ policy); default: default",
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
        "--max-steps",
        type=int,
        default=None,
        help="episode step limit; default: the protocol's 300",
    )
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
    return parser


def default_cache_dir() -> Path:
    env = os.environ.get("RVOJAX_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rvojax" / "xla"


def enable_compilation_cache(directory: Path) -> None:
    """Use JAX's persistent compilation cache in ``directory`` for this process."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise EvaluationError(f"cannot use --cache-dir {directory}: {error}") from error
    jax.config.update("jax_compilation_cache_dir", str(directory))
    # Only programs worth caching: the rollouts take seconds to compile, tiny
    # helper programs milliseconds.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)


def _error(message: str) -> int:
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    start = time.perf_counter()
    log = sys.stderr if args.json else sys.stdout
    try:
        names = parse_list(args.policy)
        if not names:
            raise EvaluationError("--policy is empty")
        scenarios = parse_list(args.scenarios)
        robots = parse_robots(args.robots)
        figures = not args.no_figures
        plot_robots = args.plot_robots
        if plot_robots is None:
            plot_robots = min(robots, key=lambda n: (abs(n - 10), n))
        elif plot_robots not in robots:
            raise EvaluationError(f"--plot-robots {plot_robots} is not one of --robots {robots}")
        if figures:
            try:
                import matplotlib  # noqa: F401
            except ImportError:
                raise EvaluationError(
                    "figures need matplotlib (pip install 'rvojax[plot]'); or pass --no-figures"
                ) from None
        if args.seed < 0 or args.seed >= 2**31:
            raise EvaluationError(f"--seed must be in [0, 2**31), got {args.seed}")
        # Checked here too (evaluate() checks them for library callers), so that every
        # bad argument is rejected before any policy is loaded or anything printed.
        if args.episodes < 1:
            raise EvaluationError(f"--episodes must be >= 1, got {args.episodes}")
        if args.max_steps is not None and args.max_steps < 1:
            raise EvaluationError(f"--max-steps must be >= 1, got {args.max_steps}")
        workers = min(2, os.cpu_count() or 1) if args.workers is None else args.workers
        if workers < 1:
            raise EvaluationError(f"--workers must be >= 1, got {workers}")
        cache_dir = None
        if not args.no_cache:
            cache_dir = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
            enable_compilation_cache(cache_dir)
        policies = [resolve_policy(n) for n in names]
        plan_settings(scenarios, robots)  # validates every setting before any compile
        out = Path(args.out) if args.out else default_out_dir(names)
        if out.exists() and not out.is_dir():
            raise EvaluationError(f"--out {out} exists and is not a directory")
        for p in policies:
            print(f"policy {p.name}: {p.description}", file=sys.stderr)
        results = evaluate(
            names,  # names, so that worker processes can resolve them too
            scenarios,
            robots,
            episodes=args.episodes,
            seed=args.seed,
            max_steps=args.max_steps,
            record_positions=figures,
            share_shapes=args.share_shapes,
            progress=not args.no_progress,
            workers=workers,
            cache_dir=cache_dir,
        )
        wall = time.perf_counter() - start
        meta = {
            "policies": {p.name: p.description for p in policies},
            "scenarios": list(scenarios),
            "robots": list(robots),
            "episodes": args.episodes,
            "seed": args.seed,
            "max_steps": args.max_steps or int(EnvParams.evaluation().max_steps),
            "env_params": {
                p.name: to_dict(p.with_max_steps(args.max_steps).env_params) for p in policies
            },
            "wall_s": wall,
            "compile_s": sum(r.compile_s + r.cost_compile_s for r in results),
            "draw_s": sum(r.draw_s for r in results),
            "rollout_s": sum(r.rollout_s for r in results),
            "devices": [str(d) for d in jax.devices()],
            "jax": jax.__version__,
            "cpu_count": os.cpu_count(),
            "workers": workers,
            "argv": sys.argv[1:] if argv is None else list(argv),
        }
        written = write_outputs(results, out, meta, figures, plot_robots)
    except EvaluationError as error:
        return _error(str(error))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps({"results": [_json_safe(r.summary()) for r in results]}))
    else:
        print(markdown_table(results), file=log)
    print(
        f"evaluated {len(results)} settings in {wall:.1f} s (compilation "
        f"{meta['compile_s']:.1f} s, drawing layouts {meta['draw_s']:.1f} s, rollouts "
        f"{meta['rollout_s']:.1f} s; outputs {time.perf_counter() - start - wall:.1f} s); "
        f"wrote {', '.join(map(str, written))}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
