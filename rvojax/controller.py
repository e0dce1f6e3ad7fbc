"""The interface every navigation policy shares: trained RL-RVO, ORCA, NH-ORCA, naive.

A controller maps one environment's observation and state to the ``(N, 2)`` action the
environment expects (velocity increments, ``v_cmd = v + mu * a``). Learned policies read
only the observation; model-based baselines (ORCA) read the true state, as the paper's
baselines do. Controllers are pure and jittable; ``jax.vmap`` batches environments.
"""

from __future__ import annotations

from typing import Protocol

import jax

from rvojax.env import EnvParams, EnvState
from rvojax.observation import Observation

Array = jax.Array


class Controller(Protocol):
    """``controller(key, obs, state, params) -> action (N, 2)`` for one environment."""

    name: str

    def __call__(
        self, key: Array, obs: Observation, state: EnvState, params: EnvParams
    ) -> Array: ...


def command_to_action(command: Array, state: EnvState, params: EnvParams) -> Array:
    """The action that makes the environment command exactly ``command`` (m/s), ``(N, 2)``.

    The environment does not clip actions, so ``a = (v_cmd - v) / mu`` reproduces any
    command inside the velocity box.
    """
    return (command - state.velocity) / params.action_scale
