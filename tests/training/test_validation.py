"""Validation during training: a validation over several scenarios or under both
simulator rules scores every setting exactly as the one-scenario, one-rules validations
do, under its own keys, and its score is the mean over all of them; the authors' rules
are the evaluation's."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from rvojax import rendering
from rvojax.config import TrainConfig, ValidationConfig
from rvojax.policy import load_policy
from rvojax.serialization import from_dict, replace_path, to_dict
from rvojax.training.validation import (
    make_population_validator,
    make_validator,
    validation_score,
)
from rvojax.validation import ConfigError

# Two trained policies of one network: they move, so the settings' numbers differ.
DEFAULT, SCENES = load_policy("default"), load_policy("scenes")


def config(scenario: str, conditions: str = "physical") -> TrainConfig:
    validation = ValidationConfig(
        episodes=6, robots=(6,), scenario=scenario, conditions=conditions, seed=5
    )
    return TrainConfig(network=DEFAULT.config.network, validation=validation)


def test_scenario_list_is_normalised_and_checked():
    assert ValidationConfig(scenario=" random, circle,random").scenario == "random,circle"
    assert ValidationConfig(scenario="random,circle").scenarios == ("random", "circle")
    assert ValidationConfig().scenarios == ("circle",)
    with pytest.raises(ConfigError, match=r"ValidationConfig\.scenario.*corridor"):
        ValidationConfig(scenario="circle,corridor")
    with pytest.raises(ConfigError, match=r"ValidationConfig\.scenario"):
        ValidationConfig(scenario=("circle", "random"))


def test_several_scenarios_survive_the_stored_config_and_set():
    stored = from_dict(TrainConfig, to_dict(config("circle,random")))
    assert stored.validation.scenarios == ("circle", "random")
    changed = replace_path(config("circle"), "validation.scenario", "random,circle")
    assert changed.validation.scenarios == ("random", "circle")


def test_validation_over_two_scenarios_is_each_scenario_alone():
    """The same policy validated in circle and random together and in each alone."""
    policy = DEFAULT.params
    both = make_validator(config("circle,random"))(policy)
    circle = make_validator(config("circle"))(policy)
    random = make_validator(config("random"))(policy)
    assert list(both) == ["circle 6", "random 6"]
    assert list(circle) == ["6"]
    assert both["circle 6"] != both["random 6"]  # so a swap of the keys would show
    assert both["circle 6"] == circle["6"]
    assert both["random 6"] == random["6"]
    mean = (circle["6"]["success_rate"] + random["6"]["success_rate"]) / 2
    assert validation_score(both) == pytest.approx(mean)


def test_conditions_list_is_normalised_and_checked():
    assert ValidationConfig().condition_names == ("physical",)
    both = ValidationConfig(conditions=" authors, physical,authors")
    assert both.conditions == "authors,physical"
    assert both.condition_names == ("authors", "physical")
    with pytest.raises(ConfigError, match=r"ValidationConfig\.conditions.*paper"):
        ValidationConfig(conditions="physical,paper")
    with pytest.raises(ConfigError, match=r"ValidationConfig\.conditions"):
        ValidationConfig(conditions=("physical",))


def test_authors_validation_runs_the_evaluations_authors_episodes():
    """Under ``conditions="authors"`` a setting is the evaluation's authors' setting
    (its parameters and its 9 m random square) on the validation's own keys."""
    from rvojax.env import EnvParams, NavigationEnv
    from rvojax.evaluation import build_scenario, condition_params
    from rvojax.rollout import run_episodes

    got = make_validator(config("circle,random", "authors"))(DEFAULT.params)
    keys = jax.random.split(jax.random.key(5 + 6), 6)
    params = condition_params("authors", EnvParams.evaluation())
    for scenario in ("circle", "random"):
        env = NavigationEnv(build_scenario(scenario, 6, "authors"), DEFAULT.config.kappa)
        run = jax.jit(lambda k, env=env: run_episodes(env, params, DEFAULT.controller, k)[0])
        stats = jax.device_get(run(keys))
        want = got[f"{scenario} 6"]
        assert want["success_rate"] == pytest.approx(float(np.mean(stats.success)))
        assert want["collision_rate"] == pytest.approx(float(np.mean(stats.collision)))
        assert want["avg_speed_mean"] == pytest.approx(float(np.mean(stats.mean_speed)))


def test_validation_observes_as_the_policy_was_trained():
    """A policy trained with ``env.observation_judges_velocity`` is validated with it:
    the setting is the evaluation's episodes with that observation, not the default's."""
    from rvojax.env import EnvParams, NavigationEnv
    from rvojax.evaluation import build_scenario
    from rvojax.rollout import run_episodes

    base = config("random", "physical,authors")
    judging = from_dict(TrainConfig, to_dict(base) | {"env": {"observation_judges_velocity": True}})
    got = make_validator(judging)(SCENES.params)
    keys = jax.random.split(jax.random.key(5 + 6), 6)
    for conditions, make in (("physical", EnvParams.evaluation), ("authors", EnvParams.authors)):
        env = NavigationEnv(build_scenario("random", 6, conditions), SCENES.config.kappa)
        speeds = {}
        for flag in (False, True):
            params = make(observation_judges_velocity=flag)
            stats = jax.device_get(run_episodes(env, params, SCENES.controller, keys)[0])
            speeds[flag] = float(np.mean(stats.mean_speed))
        assert speeds[True] != speeds[False], conditions  # the flag changes these episodes
        assert got[f"{conditions} 6"]["avg_speed_mean"] == pytest.approx(speeds[True])


def test_validation_under_two_conditions_is_each_alone():
    """Both rules together label every setting by its rules and score it as the
    validation under those rules alone; the score is the mean over all settings."""
    both = make_validator(config("circle,random", "physical,authors"))(DEFAULT.params)
    physical = make_validator(config("circle,random"))(DEFAULT.params)
    authors = make_validator(config("circle,random", "authors"))(DEFAULT.params)
    assert list(both) == [
        "physical circle 6",
        "physical random 6",
        "authors circle 6",
        "authors random 6",
    ]
    for scenario in ("circle", "random"):
        assert both[f"physical {scenario} 6"] == physical[f"{scenario} 6"]
        assert both[f"authors {scenario} 6"] == authors[f"{scenario} 6"]
    # The rules differ on these episodes (the random square alone moves every layout).
    assert both["physical random 6"] != both["authors random 6"]
    alone = [r["success_rate"] for r in (*physical.values(), *authors.values())]
    assert validation_score(both) == pytest.approx(np.mean(alone))
    one_scenario = make_validator(config("circle", "authors,physical"))(DEFAULT.params)
    assert list(one_scenario) == ["authors 6", "physical 6"]


def test_score_weighs_every_setting_of_every_scenario_alike():
    results = {
        "circle 10": {"success_rate": 1.0},
        "circle 20": {"success_rate": 0.8},
        "random 10": {"success_rate": 0.6},
        "random 20": {"success_rate": 0.2},
    }
    assert validation_score(results) == pytest.approx(0.65)


def test_population_validation_over_two_scenarios_is_each_learner_alone():
    cfg = config("circle,random")
    learners = [DEFAULT.params, SCENES.params]
    stacked = jax.tree.map(lambda *x: np.stack(x), *learners)
    together = make_population_validator(cfg)(stacked)
    alone = [make_validator(cfg)(p) for p in learners]
    assert len(together) == 2
    for got, want in zip(together, alone, strict=True):
        assert list(got) == list(want)
        for key in want:
            assert got[key] == pytest.approx(want[key], rel=1e-5)
    assert together[0] != together[1]  # two different learners, told apart


def test_training_curve_of_a_two_scenario_validation():
    records = [
        {
            "iteration": it,
            "wall_s": 60.0 * it,
            "validation": {
                "random 20": {"success_rate": 0.1 * it},
                "circle 20": {"success_rate": 0.2 * it},
                "circle 10": {"success_rate": 0.3 * it},
            },
        }
        for it in (1, 2)
    ]
    curve = rendering.validation_curve(records)
    assert curve[1]["robots"]["random 20"] == pytest.approx(0.2)
    assert rendering.validation_settings(curve) == ["circle 10", "circle 20", "random 20"]
    fig = rendering.plot_training_curve(records)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels == ["circle 10 robots", "circle 20 robots", "random 20 robots"]
