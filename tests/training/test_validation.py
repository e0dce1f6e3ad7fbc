"""Validation during training: a validation over several scenarios scores every setting
exactly as the one-scenario validations do, under its own keys, and its score is the
mean over all of them."""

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


def config(scenario: str) -> TrainConfig:
    validation = ValidationConfig(episodes=6, robots=(6,), scenario=scenario, seed=5)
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
