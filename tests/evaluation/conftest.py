"""Shared fixtures of the evaluation tests: a tiny trained-format policy on disk."""

from __future__ import annotations

import jax
import pytest

from rvojax.config import smoke_config
from rvojax.env import EnvParams
from rvojax.networks import init_params
from rvojax.policy import save_policy


@pytest.fixture(scope="session")
def smoke_policy(tmp_path_factory):
    """``(directory, params, config)`` of a randomly initialised tiny policy trained-with
    ``mu = 0.7``."""
    config = smoke_config(env=EnvParams.train(action_scale=0.7))
    params = init_params(config.network, jax.random.key(0), config.kappa)
    path = save_policy(tmp_path_factory.mktemp("smoke"), params, config).parent
    return path, params, config
