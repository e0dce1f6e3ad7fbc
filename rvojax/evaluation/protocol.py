"""The paper's evaluation protocol (docs/method.md section 7): settings, episode seeds
and metrics.

A setting is one (policy, scenario, robot number). All its episodes run under
``EnvParams.evaluation()``: sensing range 4 m, 300 steps, true-contact collisions, the
episode ending at the first collision, deterministic (mean) action, and the action scale
``mu`` the policy was trained with. Reported per setting:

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
episodes keeps the first ones.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.rollout import EpisodeStats
from rvojax.scenarios import Layout, Scenario, make_scenario, scenario_names
from rvojax.validation import ConfigError

Array = jax.Array

DEFAULT_SCENARIOS = ("circle", "random")
DEFAULT_ROBOTS = (6, 10, 14, 16, 20)
DEFAULT_EPISODES = 100
# Fixed per-scenario stream ids for the episode seeds (never reorder: results depend on them).
SCENARIO_IDS = {"circle": 0, "random": 1, "corridor": 2}
OTHER_SCENARIO_ID = 99  # user-built scenarios passed to Evaluator.run under another name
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


def build_scenario(name: str, robots: int) -> Scenario:
    """The named protocol scenario (docs/method.md section 7 defaults) with ``robots``
    robots."""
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
      team_speed_mean, team_speed_std: :func:`team_speed` (docs/method.md section 7's
        wording: robots that already arrived count as standing still until the episode
        ends), mean/std over all episodes (m/s).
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
    """``(E,)`` docs/method.md section 7's wording of the average speed: per step, the
    mean speed over ALL robots (those already arrived count as 0), averaged over the
    episode's steps (m/s). From the recorded ``(E, T + 1, N, 2)`` positions: the path of
    each robot (chords of its arcs, at most 0.1 % short at 1.5 rad/s) over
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
