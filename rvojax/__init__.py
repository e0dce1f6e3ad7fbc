"""rvojax: the RL-RVO multi-robot navigation method as a vectorized JAX simulator and trainer."""

from rvojax.env import EnvParams, EnvState, NavigationEnv
from rvojax.observation import Observation
from rvojax.reward import RewardParams
from rvojax.scenarios import (
    CircleScenario,
    CorridorScenario,
    LayoutScenario,
    MixtureScenario,
    PooledScenario,
    RandomScenario,
    make_scenario,
)
from rvojax.validation import ConfigError

__version__ = "0.1.0"


def __getattr__(name: str):
    # The learning stack (flax, optax) loads only when a policy is asked for.
    if name == "load_policy":
        from rvojax.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'rvojax' has no attribute {name!r}")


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
    "PooledScenario",
    "RandomScenario",
    "RewardParams",
    "load_policy",
    "make_scenario",
]
