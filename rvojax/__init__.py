"""rvojax: the RL-RVO multi-robot navigation method as a vectorized JAX simulator and trainer."""

from rvojax.env import EnvParams, EnvState, NavigationEnv
from rvojax.observation import Observation
from rvojax.reward import RewardParams
from rvojax.scenarios import (
    CircleScenario,
    CorridorScenario,
    LayoutScenario,
    MixtureScenario,
    RandomScenario,
    make_scenario,
)
from rvojax.validation import ConfigError

__version__ = "0.1.0"

__all__ = [
    "CircleScenario",
    "ConfigError",
    "CorridorScenario",
    "EnvParams",
    "EnvState",
    "LayoutScenario",
    "MixtureScenario",
    "NavigationEnv",
    "Observation",
    "RandomScenario",
    "RewardParams",
    "make_scenario",
]
