"""Batched episode runner: many whole episodes of one controller, in one compiled loop.

Used by the evaluation protocol, training validation and the demo. Every episode starts
from its own reset key and runs for at most ``params.max_steps`` steps without auto-reset;
an episode that has ended is frozen, so statistics stop accumulating at its end. The loop
is a ``lax.while_loop`` that stops as soon as every episode has ended: a frozen episode
would only repeat itself, so the outcome equals a full ``max_steps`` scan, for less work.

:func:`run_episodes` = :func:`reset_episodes` + :func:`run_from_states`. The split lets
one compiled rollout serve every scenario with the same array shapes: ``step_env``
depends on the environment's ``kappa`` only, never on its scenario generator.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rvojax.controller import Controller
from rvojax.env import EnvParams, EnvState, NavigationEnv
from rvojax.observation import Observation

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
      team_speed: ``(E,)`` the paper's average speed: per step the mean ``|v|`` over all
        active robots (those that already arrived count 0), averaged over the episode's
        steps (m/s; ``post_train.py`` of the authors' code).
      arrived, collided: ``(E, N)`` per-robot outcome.
      arrival_step: ``(E, N)`` step of arrival (0 if the robot never arrived).
      first_hit: ``(E,)`` int32, what the episode's first collision hit, an index into
        :data:`~rvojax.env.HIT_KINDS` (0 without a collision; the highest code when
        several robots collide in that step).
    """

    success: Array
    collision: Array
    timeout: Array
    length: Array
    travel_steps: Array
    mean_speed: Array
    team_speed: Array
    arrived: Array
    collided: Array
    arrival_step: Array
    first_hit: Array


def trajectory_record(
    first: EnvState, positions: Array, stats: EpisodeStats, episode: int = 0
) -> dict[str, np.ndarray]:
    """Episode ``episode``'s record for the plots (host NumPy arrays): ``positions (T +
    1, N, 2)`` cut at its end, its layout (``goal``, ``radius``, ``active`` and the
    unmasked ``segments`` and ``discs``: :meth:`EnvState.static_obstacles`) and its
    outcome (``arrived``, ``collided``, ``arrival_step``, ``success``, ``length``).

    Args:
      first: that episode's initial state (one environment).
      positions: ``(T + 1, N, 2)`` its recorded positions (m), row 0 the start.
      stats: the batch's :class:`EpisodeStats` (leading episode axis).
      episode: the episode's index in ``stats``.
    """
    length = int(stats.length[episode])
    return dict(
        positions=np.asarray(positions[: length + 1]),
        goal=np.asarray(first.goal),
        radius=np.asarray(first.radius),
        active=np.asarray(first.active),
        **first.static_obstacles(),
        arrived=np.asarray(stats.arrived[episode]),
        collided=np.asarray(stats.collided[episode]),
        arrival_step=np.asarray(stats.arrival_step[episode]),
        success=np.asarray(stats.success[episode]),
        length=np.asarray(length),
    )


@struct.dataclass
class _Carry:
    state: EnvState
    obs: object
    finished: Array
    length: Array
    speed_sum: Array
    moving_steps: Array
    team_speed_sum: Array
    arrival_step: Array
    first_hit: Array


def reset_episodes(
    env: NavigationEnv, params: EnvParams, keys: Array
) -> tuple[Observation, EnvState, Array]:
    """Reset one environment per key.

    Args:
      env: the environment (its scenario draws each episode's layout).
      params: environment parameters.
      keys: ``(E,)`` PRNG keys, one per episode.

    Returns:
      ``(obs, state, act_keys)``: batched initial observation and state, and the
      ``(E,)`` keys the controller's per-step keys are folded from.
    """
    reset_keys, act_keys = jax.vmap(lambda k: jax.random.split(k), out_axes=1)(keys)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(reset_keys, params)
    return obs, state, act_keys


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
      params: environment parameters (``max_steps`` bounds the loop).
      controller: ``controller(key, obs, state, params) -> (N, 2)`` action.
      keys: ``(E,)`` PRNG keys, one per episode (reset and controller noise).
      record_positions: also return the ``(E, T + 1, N, 2)`` positions.

    Returns:
      ``(stats, positions or None)``. Not jitted itself: wrap in ``jax.jit`` with
      ``env``, ``controller`` and ``record_positions`` closed over.
    """
    obs, state, act_keys = reset_episodes(env, params, keys)
    return run_from_states(env, params, controller, obs, state, act_keys, record_positions)


def run_from_states(
    env: NavigationEnv,
    params: EnvParams,
    controller: Controller,
    obs: Observation,
    state: EnvState,
    act_keys: Array,
    record_positions: bool = False,
    chunk_size: int | None = None,
    snapshot_every: int = 0,
) -> tuple[EpisodeStats, Array | None] | tuple[EpisodeStats, Array | None, Snapshots]:
    """Run episodes from given initial states (see :func:`reset_episodes`).

    Only ``env.step_env`` is used, so any environment with the same ``kappa`` gives the
    same result; the states fix the number of robots and obstacles.

    Args:
      env: the environment stepping the episodes.
      params: environment parameters (``max_steps`` bounds the loop).
      controller: ``controller(key, obs, state, params) -> (N, 2)`` action.
      obs, state: batched initial observation and state, leading axis ``E``.
      act_keys: ``(E,)`` keys; step ``t`` of episode ``e`` acts with
        ``fold_in(act_keys[e], t)``.
      record_positions: also return the ``(E, T + 1, N, 2)`` positions (``T`` =
        ``max_steps``; rows after an episode ended repeat its final positions).
      chunk_size: run the episodes as consecutive groups of this many (``lax.map``),
        each group in its own early-exit loop; None: all at once. On a CPU a group of
        about ten episodes steps as fast per episode as a hundred (or faster: its
        working set stays in cache) and stops when its own episodes end, not the
        slowest of all. The outcome is the same.
      snapshot_every: if > 0, also return :class:`Snapshots` of episode 0's state
        every this many steps (for timing a controller on real states; its observation
        is ``env.observe`` of the state).

    Returns:
      ``(stats, positions or None)``, plus the snapshots if ``snapshot_every > 0``.
    """
    e = state.active.shape[0]
    run = lambda batch: _run_batch(
        env, params, controller, *batch, record_positions, snapshot_every
    )
    if chunk_size is None or chunk_size >= e:
        stats, positions, snaps = run((obs, state, act_keys))
    else:
        groups = -(-e // chunk_size)
        pad = groups * chunk_size - e

        def split(x):
            # Pad with copies of episode 0 (their results are dropped) to whole groups.
            x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)]) if pad else x
            return x.reshape(groups, chunk_size, *x.shape[1:])

        stats, positions, snaps = jax.lax.map(run, jax.tree.map(split, (obs, state, act_keys)))
        merge = lambda x: x.reshape(groups * chunk_size, *x.shape[2:])[:e]
        stats = jax.tree.map(merge, stats)
        positions = None if positions is None else merge(positions)
        snaps = None if snaps is None else jax.tree.map(lambda x: x[0], snaps)
    return (stats, positions, snaps) if snapshot_every > 0 else (stats, positions)


@struct.dataclass
class Snapshots:
    """Episode 0 every ``snapshot_every`` steps: ``state`` with a leading axis
    ``K = max_steps // snapshot_every + 1`` (slot ``k`` is step ``k * every``);
    ``count`` slots are within the episode (the rest repeat its final state)."""

    state: EnvState
    count: Array


def _episode_stats(carry: _Carry) -> EpisodeStats:
    """The :class:`EpisodeStats` of a finished loop's carry."""
    final = carry.state
    active = final.active
    collided = final.collided & active
    arrived = final.arrived & active
    success = jnp.all(arrived | ~active, axis=1) & ~jnp.any(collided, axis=1)
    per_robot_speed = carry.speed_sum / jnp.maximum(carry.moving_steps, 1)
    mean_speed = jnp.sum(jnp.where(active, per_robot_speed, 0.0), 1) / jnp.maximum(
        jnp.sum(active, 1), 1
    )
    return EpisodeStats(
        success=success,
        collision=jnp.any(collided, axis=1),
        timeout=~success & ~jnp.any(collided, axis=1),
        length=carry.length,
        travel_steps=jnp.max(carry.arrival_step, axis=1),
        mean_speed=mean_speed,
        team_speed=carry.team_speed_sum / jnp.maximum(carry.length, 1),
        arrived=arrived,
        collided=collided,
        arrival_step=carry.arrival_step,
        first_hit=carry.first_hit,
    )


def _initial_carry(state: EnvState, obs: Observation) -> _Carry:
    e, n = state.active.shape
    return _Carry(
        state=state,
        obs=obs,
        finished=jnp.zeros(e, bool),
        length=jnp.zeros(e, jnp.int32),
        speed_sum=jnp.zeros((e, n)),
        moving_steps=jnp.zeros((e, n), jnp.int32),
        team_speed_sum=jnp.zeros(e),
        arrival_step=jnp.zeros((e, n), jnp.int32),
        first_hit=jnp.zeros(e, jnp.int32),
    )


def _advance(
    env: NavigationEnv,
    params: EnvParams,
    controller: Controller,
    act_keys: Array,
    robots: Array,
    carry: _Carry,
    t: Array,
) -> _Carry:
    """Advance every unfinished episode by step ``t`` and add it to the statistics;
    finished episodes keep their state. ``act_keys``: (E,) keys, one per episode;
    ``robots``: (E,) the episodes' robot counts at the start, at least 1."""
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
    speed = jnp.where(acting, info["speed"], 0.0)
    arrived_now = info["arrived_now"] & live[:, None]
    hit = jnp.max(jnp.where(live[:, None], info["hit_now"], 0), axis=1)
    return _Carry(
        state=jax.tree.map(keep, new_state, carry.state),
        obs=jax.tree.map(keep, obs, carry.obs),
        finished=carry.finished | info["episode_done"],
        length=jnp.where(live, info["episode_length"], carry.length),
        speed_sum=carry.speed_sum + speed,
        moving_steps=carry.moving_steps + acting.astype(jnp.int32),
        team_speed_sum=carry.team_speed_sum + jnp.sum(speed, axis=1) / robots,
        arrival_step=jnp.where(arrived_now, t + 1, carry.arrival_step),
        first_hit=jnp.where(carry.first_hit == 0, hit, carry.first_hit),
    )


def _run_batch(
    env: NavigationEnv,
    params: EnvParams,
    controller: Controller,
    obs: Observation,
    state: EnvState,
    act_keys: Array,
    record_positions: bool,
    snapshot_every: int,
) -> tuple[EpisodeStats, Array | None, Snapshots | None]:
    """:func:`run_from_states` for one group of episodes, in one early-exit loop."""
    num_steps = int(params.max_steps)
    e, n = state.active.shape
    carry = _initial_carry(state, obs)
    robots = jnp.maximum(jnp.sum(state.active, axis=1), 1)

    # Positions (and snapshots) are written into preallocated buffers (empty ones when
    # not recorded), so the early-exit loop can record them too.
    frames = num_steps + 1 if record_positions else 0
    buffer = jnp.zeros((frames, e, n, 2), state.position.dtype)
    if record_positions:
        buffer = buffer.at[0].set(state.position)
    slots = num_steps // snapshot_every + 1 if snapshot_every > 0 else 0
    # Only states are kept: a controller that ignores the observation then leaves the
    # loop's observations unused, and XLA drops their computation.
    first = jax.tree.map(lambda x: x[0], carry.state)
    snaps = jax.tree.map(lambda x: jnp.repeat(x[None], slots, axis=0), first)

    def cond(loop):
        t, carry, _, _ = loop
        return (t < num_steps) & ~jnp.all(carry.finished)

    def body(loop):
        t, carry, buffer, snaps = loop
        carry = _advance(env, params, controller, act_keys, robots, carry, t)
        if record_positions:
            buffer = jax.lax.dynamic_update_index_in_dim(buffer, carry.state.position, t + 1, 0)
        if snapshot_every > 0:
            # Every slot from (t + 1) // every on holds the latest state, so slots past
            # the end of the loop end up with the final state.
            now = jax.tree.map(lambda x: x[0], carry.state)
            later = jnp.arange(slots) * snapshot_every >= t + 1
            snaps = jax.tree.map(
                lambda buf, x: jnp.where(later.reshape((-1,) + (1,) * x.ndim), x[None], buf),
                snaps,
                now,
            )
        return t + 1, carry, buffer, snaps

    steps, carry, buffer, snaps = jax.lax.while_loop(
        cond, body, (jnp.zeros((), jnp.int32), carry, buffer, snaps)
    )
    stats = _episode_stats(carry)
    positions = None
    if record_positions:
        # Frames after the loop stopped were never written: every episode was frozen
        # there, so they hold the final positions.
        written = jnp.arange(frames) <= steps
        positions = jnp.where(written[:, None, None, None], buffer, carry.state.position[None])
        positions = jnp.swapaxes(positions, 0, 1)
    snapshots = None
    if snapshot_every > 0:
        count = carry.length[0] // snapshot_every + 1
        snapshots = Snapshots(state=snaps, count=count)
    return stats, positions, snapshots
