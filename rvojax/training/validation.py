"""Validation during training: the paper's evaluation protocol on held-out seeds.

:func:`make_validator` scores the run's policy (the parameters' moving average) every
``validation.every`` iterations and at the end of every leg; :func:`validation_score` is
the number the best policy and candidate selection go by.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from rvojax.config import TrainConfig
from rvojax.env import EnvParams, NavigationEnv, condition_params
from rvojax.networks import NetworkConfig
from rvojax.policy import PolicyController, make_inference_fn
from rvojax.rollout import run_episodes
from rvojax.scenarios import protocol_scenario

Results = dict[str, dict[str, float | None]]


@functools.lru_cache(maxsize=16)
def _episodes_program(
    scenario: str,
    robots: int,
    kappa: int,
    network: NetworkConfig,
    policy_fields: tuple[tuple[str, Any], ...],
    conditions: str,
) -> Callable:
    """``run(params, keys) -> EpisodeStats`` of one validation setting, jitted; shared by
    every validator of the same setting in this process (one compile per setting).

    Under the ``authors`` conditions the episodes follow :meth:`EnvParams.authors` (its
    own action scale, mu = 1.0, whatever the policy's) with the evaluation's step limit,
    and the random square is the authors' 9 m, as ``eval.py --conditions authors``.
    ``policy_fields`` are the policy's :meth:`EnvParams.policy_fields` as items."""
    act = make_inference_fn(network)
    env_params = condition_params(conditions, EnvParams.evaluation(**dict(policy_fields)))
    env = NavigationEnv(protocol_scenario(scenario, robots, conditions), kappa)

    def run(params, keys):
        controller = PolicyController(act, params, "validation")
        return run_episodes(env, env_params, controller, keys)[0]

    return jax.jit(run)


def make_validator(config: TrainConfig) -> Callable[[Any], Results]:
    """``validate(params) -> {robots: {success_rate, collision_rate, travel_time_mean,
    avg_speed_mean}}`` on the paper's protocol (deterministic action, true-contact
    collisions, 300 steps) over the held-out validation seeds; compiled once per setting.

    Keys are the robot numbers as strings (``"circle 10"``, ``"random 10"``, ... when
    ``validation.scenario`` names several scenarios, ``"authors 10"``, ... when
    ``validation.conditions`` names several rules; see :func:`setting_label`);
    ``travel_time_mean`` (steps, over successful episodes) is None when no episode
    succeeded; ``avg_speed_mean`` is in m/s."""
    runs = _programs(config)

    def validate(params: Any) -> Results:
        return {
            label: _summary(jax.device_get(run(params, _keys(config, robots))))
            for (label, robots), run in runs.items()
        }

    return validate


def make_population_validator(config: TrainConfig) -> Callable[[Any], list[Results]]:
    """``validate(stacked_params) -> [results of learner 0, ...]``: :func:`make_validator`
    for learners whose parameters are stacked on a leading axis, every learner's
    episodes in one program per setting (the same episodes for each learner)."""
    runs = {
        setting: jax.jit(jax.vmap(run, in_axes=(0, None)))
        for setting, run in _programs(config).items()
    }

    def validate(stacked_params: Any) -> list[Results]:
        per_setting = {
            label: jax.device_get(run(stacked_params, _keys(config, robots)))
            for (label, robots), run in runs.items()
        }
        learners = jax.tree.leaves(stacked_params)[0].shape[0]
        return [
            {
                label: _summary(jax.tree.map(lambda x, i=i: x[i], stats))
                for label, stats in per_setting.items()
            }
            for i in range(learners)
        ]

    return validate


def setting_label(
    scenarios: tuple[str, ...],
    scenario: str,
    robots: int,
    conditions: tuple[str, ...],
    condition: str,
) -> str:
    """The results key of one validation setting: ``"10"`` when one scenario is
    validated under one set of rules, ``"random 10"`` when several scenarios are,
    ``"authors 10"`` or ``"authors random 10"`` when several rules are."""
    parts = [condition] if len(conditions) > 1 else []
    parts += [scenario] if len(scenarios) > 1 else []
    return " ".join([*parts, str(robots)])


def _programs(config: TrainConfig) -> dict[tuple[str, int], Callable]:
    """``{(label, robots): run(params, keys)}`` of every validation setting of
    ``config``, rules by rules and scenario by scenario."""
    val = config.validation
    return {
        (
            setting_label(val.scenarios, scenario, robots, val.condition_names, condition),
            robots,
        ): _episodes_program(
            scenario,
            robots,
            config.kappa,
            config.network,
            tuple(config.env.policy_fields().items()),
            condition,
        )
        for condition in val.condition_names
        for scenario in val.scenarios
        for robots in val.robots
    }


def _keys(config: TrainConfig, robots: int) -> jax.Array:
    """The held-out episode keys of the ``robots``-robot validation settings (the same
    in every scenario and under both rules: each scenario draws its own layouts from
    them)."""
    val = config.validation
    return jax.random.split(jax.random.key(val.seed + robots), val.episodes)


def _summary(stats: Any) -> dict[str, float | None]:
    """One setting's numbers from its (host) episode statistics."""
    ok = stats.success
    return {
        "success_rate": float(np.mean(ok)),
        "collision_rate": float(np.mean(stats.collision)),
        "travel_time_mean": float(np.mean(stats.travel_steps[ok])) if ok.any() else None,
        "avg_speed_mean": float(np.mean(stats.mean_speed)),
    }


def validation_score(results: Results) -> float:
    """Mean success rate over the validation settings, every scenario and robot number
    alike (the best-checkpoint and candidate-selection criterion)."""
    return float(np.mean([r["success_rate"] for r in results.values()]))
