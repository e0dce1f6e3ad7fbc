"""The paper's evaluation protocol (docs/method.md section 7): settings, conditions,
episode seeds and metrics.

A setting is one (policy, conditions, scenario, robot number). Its episodes run under
one of two conditions (:data:`CONDITIONS`):

* ``physical``: ``EnvParams.evaluation()``: sensing range 4 m, 300 steps, true-contact
  collisions, the episode ending at the first collision, deterministic (mean) action, the
  action scale ``mu`` the policy was trained with, turn rate bounded on both sides;
* ``authors``: ``EnvParams.authors()``: the same plus every rule of the simulator the
  paper's Table III was measured in (one-sided turn clip, 0.01 rounding of the action,
  of ``(v, omega)`` and of the observation, cones judging the unclipped command,
  zero-velocity neighbours static, one zero token for an empty neighbourhood, the test
  scripts' ``mu = 1.0``) and the authors' 9 m square for the random scenario.

Reported per setting (the paper's definitions, ``post_train.py`` of the authors' code):

* ``success_rate``: fraction of episodes in which every robot reached its goal (within
  0.2 m) with no collision before the step limit.
* ``travel_time_mean`` / ``_std`` (steps of 0.1 s): the episode length of the
  successful episodes (the step at which the last robot arrived; population std;
  ``None`` when no episode succeeded).
* ``team_speed_mean`` / ``_std`` (m/s): the paper's average speed, over all episodes, of
  :attr:`~rvojax.rollout.EpisodeStats.team_speed`: per step the mean ``|v|`` over all
  robots (those already arrived count 0), averaged over the episode's steps.
* ``avg_speed_mean`` / ``_std`` (m/s): rvojax's per-robot speed, over all episodes, of
  :attr:`~rvojax.rollout.EpisodeStats.mean_speed`: each robot's mean forward speed over
  the steps it was still moving, averaged over the robots of the episode.
* ``collisions`` / ``timeouts``: number of episodes that ended with a collision / with
  robots still moving at the step limit; ``collisions_stopped_robot``,
  ``collisions_moving_robot`` and ``collisions_obstacle`` split the collisions by what
  the first one hit (:data:`~rvojax.env.HIT_KINDS`): a robot that had stopped
  (arrived), a moving robot, a wall or disc.
* ``action_cost_ms``: median wall time of one jitted controller call for ONE environment
  (all its robots), after compilation, divided by the robot count: the cost of one
  control action per robot. The calls cycle through the states episode 0 passed every
  10 steps (ORCA's cost grows with crowding). The batched throughput of the whole
  rollout (controller and simulator, all episodes) is ``robot_steps_per_s``.

Seeds: episode ``i`` of a setting resets from
``fold_in(fold_in(fold_in(key(seed), scenario_id), robots), i)``, so every policy meets
the same layouts (in both conditions, up to the random square's size), a rerun with the
same arguments gives the identical table, and adding episodes keeps the first ones.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.env import CONDITIONS, HIT_KINDS, EnvParams
from rvojax.env import condition_params as _condition_params
from rvojax.rollout import EpisodeStats
from rvojax.scenarios import Layout, Scenario, protocol_scenario, scenario_names
from rvojax.validation import ConfigError

Array = jax.Array

DEFAULT_SCENARIOS = ("circle", "random")
DEFAULT_ROBOTS = (6, 10, 14, 16, 20)
DEFAULT_EPISODES = 100
DEFAULT_CONDITIONS = CONDITIONS
# Fixed per-scenario stream ids for the episode seeds (never reorder: results depend on them).
SCENARIO_IDS = {"circle": 0, "random": 1, "corridor": 2, "obstacles": 3}
OTHER_SCENARIO_ID = 99  # user-built scenarios passed to Evaluator.run under another name
SUMMARY_KEYS = (
    "policy",
    "conditions",
    "scenario",
    "robots",
    "episodes",
    "success_rate",
    "travel_time_mean",
    "travel_time_std",
    "team_speed_mean",
    "team_speed_std",
    "avg_speed_mean",
    "avg_speed_std",
    "collisions",
    "timeouts",
    "action_cost_ms",
)


class EvaluationError(ValueError):
    """A user error (bad policy, scenario, robot number, ...): one line, no traceback."""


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


def check_conditions(conditions: tuple[str, ...]) -> tuple[str, ...]:
    """``conditions`` if every name is one of :data:`CONDITIONS` (at least one)."""
    if not conditions:
        raise EvaluationError(f"no conditions given; choose from {', '.join(CONDITIONS)}")
    for name in conditions:
        if name not in CONDITIONS:
            raise EvaluationError(
                f"unknown conditions {name!r}; choose from {', '.join(CONDITIONS)}"
            )
    return tuple(conditions)


def condition_params(conditions: str, params: EnvParams) -> EnvParams:
    """The environment parameters of ``conditions`` for a policy evaluated physically
    with ``params`` (:func:`rvojax.env.condition_params`, the evaluation's error)."""
    check_conditions((conditions,))
    return _condition_params(conditions, params)


def build_scenario(name: str, robots: int, conditions: str = "physical") -> Scenario:
    """The named protocol scenario (docs/method.md section 7 defaults) with ``robots``
    robots; under the ``authors`` conditions the random square is 9 m."""
    if name not in SCENARIO_IDS:
        raise EvaluationError(
            f"unknown scenario {name!r}; choose from {', '.join(scenario_names())}"
        )
    try:
        return protocol_scenario(name, robots, conditions)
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
      conditions: ``physical`` or ``authors`` (see the module docstring).
      seed, max_steps: the base seed and the step limit.
      mean_length, max_length: episode length (steps), mean and maximum.
      arrived_fraction: robots that reached their goal, over all robots and episodes.
      avg_speed_success_mean: ``avg_speed_mean`` over the successful episodes only.
      rollout_s: wall time of the compiled rollout of all episodes (s).
      robot_steps_per_s: simulated robot-steps (robots x steps of every episode until
        it ended) per second of ``rollout_s``: the batched throughput, controller and
        simulator together.
      compile_s: compilation of the rollout program (0 when an earlier setting's was
        reused) (s).
      cost_compile_s: compilation of the one-environment controller call (s).
      draw_s: drawing the episodes' layouts, compilation included (s).
      collisions_stopped_robot, collisions_moving_robot, collisions_obstacle: the
        ``collisions`` split by what the first one hit (the module docstring).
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
    team_speed_mean: float
    team_speed_std: float
    conditions: str = "physical"
    draw_s: float = 0.0
    collisions_stopped_robot: int = 0
    collisions_moving_robot: int = 0
    collisions_obstacle: int = 0
    trajectory: dict[str, np.ndarray] | None = dataclasses.field(default=None, repr=False)

    def summary(self) -> dict[str, Any]:
        """The entry of ``eval.py --json`` (exactly :data:`SUMMARY_KEYS`)."""
        return {k: getattr(self, k) for k in SUMMARY_KEYS}

    def to_json(self) -> dict[str, Any]:
        """Every figure (JSON-safe; ``None`` for undefined values)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out.pop("trajectory")
        return out


def summarize(stats: EpisodeStats) -> dict[str, Any]:
    """The protocol's metrics of one setting from per-episode statistics (NumPy)."""
    success = np.asarray(stats.success, bool)
    travel = np.asarray(stats.travel_steps, np.float64)[success]
    speed = np.asarray(stats.mean_speed, np.float64)
    arrived = np.asarray(stats.arrived, bool)
    hits = np.bincount(np.asarray(stats.first_hit), minlength=len(HIT_KINDS))
    by_hit = {
        f"collisions_{kind.replace(' ', '_')}": int(hits[code])
        for code, kind in enumerate(HIT_KINDS)
        if code  # "none": the episodes without a collision
    }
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
        team_speed_mean=float(np.mean(stats.team_speed)),
        team_speed_std=float(np.std(stats.team_speed)),
        **by_hit,
    )
