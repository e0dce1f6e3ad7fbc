"""The naive controller: drive straight at the goal, ignoring everyone else."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from rvojax.controller import command_to_action
from rvojax.env import EnvParams, EnvState
from rvojax.observation import Observation, desired_velocity

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class DesiredVelocityController:
    """Commands the desired velocity ``v_des`` (full speed toward the goal).

    Attributes:
      max_increment: bound on ``|a|`` per axis, the range of the RL policy's mean
        (``tanh``); ``None`` commands ``v_des`` in one step.
    """

    max_increment: float | None = 1.0
    name: str = "desired"

    def __call__(self, key: Array, obs: Observation, state: EnvState, params: EnvParams) -> Array:
        del key, obs
        v_des = desired_velocity(
            state.position,
            state.goal,
            ~state.moving,
            params.desired_speed,
            params.goal_tolerance,
        )
        action = command_to_action(v_des, state, params)
        if self.max_increment is not None:
            action = jnp.clip(action, -self.max_increment, self.max_increment)
        return action
