"""Batched episode runner: many whole episodes of one controller, in one compiled scan.

Used by the evaluation protocol and the demo. Every episode starts from its own reset
key and runs for ``params.max_steps`` steps without auto-reset; an episode that has
ended is frozen, so statistics stop accumulating at its end.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rvojax.controller import Controller
from rvojax.env import EnvParams, EnvState, NavigationEnv

Array = jax.Array


@struct.dataclass
class EpisodeStats:
    """Per-episode outcome, every array with a leading episode axis ``E``.

    Attributes:
      success: ``(E,)`` every active robot arrived and none collided.
      collision: ``(E,)`` some robot collided.
      timeout: ``(E,)`` the step limit ended the episode with robots still moving.
      length: ``(E,)`` steps until the episode ended.
      travel_steps: ``(E,)`` step at which the last robot arrived (meaningful on success).
      mean_speed: ``(E,)`` each robot's mean ``|v|`` over the steps it was moving,
        averaged over the active robots (m/s).
      arrived, collided: ``(E, N)`` per-robot outcome.
      arrival_step: ``(E, N)`` step of arrival (0 if the robot never arrived).
    """

    success: Array
    collision: Array
    timeout: Array
    length: Array
    travel_steps: Array
    mean_speed: Array
    arrived: Array
    collided: Array
    arrival_step: Array


@struct.dataclass
class _Carry:
    state: EnvState
    obs: object
    finished: Array
    length: Array
    speed_sum: Array
    moving_steps: Array
    arrival_step: Array


def run_episodes(
    env: NavigationEnv,
    params: EnvParams,
    controller: Controller,
    keys: Array,
    record_positions: bool = False,
) -> tuple[EpisodeStats, Array | None]:
    """Run one episode per key, all in parallel.

    Args:
      env: the environment (its scenario draws each episode's layout).
      params: environment parameters (``max_steps`` sets the scan length).
      controller: ``controller(key, obs, state, params) -> (N, 2)`` action.
      keys: ``(E,)`` PRNG keys, one per episode (reset and controller noise).
      record_positions: also return the ``(E, T + 1, N, 2)`` positions.

    Returns:
      ``(stats, positions or None)``. Not jitted itself: wrap in ``jax.jit`` with
      ``env``, ``controller`` and ``record_positions`` closed over.
    """
    num_steps = int(params.max_steps)
    reset_keys, act_keys = jax.vmap(lambda k: jax.random.split(k), out_axes=1)(keys)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(reset_keys, params)
    e, n = state.active.shape

    carry = _Carry(
        state=state,
        obs=obs,
        finished=jnp.zeros(e, bool),
        length=jnp.zeros(e, jnp.int32),
        speed_sum=jnp.zeros((e, n)),
        moving_steps=jnp.zeros((e, n), jnp.int32),
        arrival_step=jnp.zeros((e, n), jnp.int32),
    )

    def one_step(carry: _Carry, t: Array):
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(act_keys)
        action = jax.vmap(controller, in_axes=(0, 0, 0, None))(
            step_keys, carry.obs, carry.state, params
        )
        obs, new_state, _, _, _, info = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))(
            step_keys, carry.state, action, params
        )
        live = ~carry.finished

        def keep(new, old):
            mask = live.reshape(live.shape + (1,) * (new.ndim - 1))
            return jnp.where(mask, new, old)

        acting = info["acting"] & live[:, None]
        # The speed driven during the step (a robot arriving now ends it at rest).
        speed = info["speed"]
        arrived_now = info["arrived_now"] & live[:, None]
        carry = _Carry(
            state=jax.tree.map(keep, new_state, carry.state),
            obs=jax.tree.map(keep, obs, carry.obs),
            finished=carry.finished | info["episode_done"],
            length=jnp.where(live, info["episode_length"], carry.length),
            speed_sum=carry.speed_sum + jnp.where(acting, speed, 0.0),
            moving_steps=carry.moving_steps + acting.astype(jnp.int32),
            arrival_step=jnp.where(arrived_now, t + 1, carry.arrival_step),
        )
        positions = carry.state.position if record_positions else None
        return carry, positions

    carry, positions = jax.lax.scan(one_step, carry, jnp.arange(num_steps))
    final = carry.state
    active = final.active
    collided = final.collided & active
    arrived = final.arrived & active
    success = jnp.all(arrived | ~active, axis=1) & ~jnp.any(collided, axis=1)
    per_robot_speed = carry.speed_sum / jnp.maximum(carry.moving_steps, 1)
    mean_speed = jnp.sum(jnp.where(active, per_robot_speed, 0.0), 1) / jnp.maximum(
        jnp.sum(active, 1), 1
    )
    stats = EpisodeStats(
        success=success,
        collision=jnp.any(collided, axis=1),
        timeout=~success & ~jnp.any(collided, axis=1),
        length=carry.length,
        travel_steps=jnp.max(carry.arrival_step, axis=1),
        mean_speed=mean_speed,
        arrived=arrived,
        collided=collided,
        arrival_step=carry.arrival_step,
    )
    if record_positions:
        positions = jnp.concatenate([state.position[None], positions], axis=0)
        positions = jnp.swapaxes(positions, 0, 1)
    return stats, positions
