"""RVO/VO observation of every robot (docs/method.md section 3), as pure functions of a scene.

For each ego robot ``i`` and each candidate neighbour (other robots, static discs, line
segments) this module computes the 8-vector ``[apex_x, apex_y, l_x, l_y, r_x, r_y, d, r_e]``
and the expected collision time of the ego's commanded velocity, then keeps the
``kappa`` most dangerous candidates in the paper's order. Shapes use ``N`` robot slots,
``S`` segments, ``M`` static discs, ``C = N + M + S`` candidates and ``K = kappa`` slots;
no function here has a batch axis over environments (``jax.vmap`` adds it).

The kernels take a :class:`Scene` (the arrays of one environment, a pytree) and the
constants as :class:`ObservationParams`, which :class:`~rvojax.env.EnvParams` satisfies;
the environment builds the scene from its state and passes its own parameters.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from rvojax import geometry as geo
from rvojax import rules

Array = jax.Array

PROPRIO_DIM = 6
NEIGHBOUR_DIM = 8


@struct.dataclass
class Observation:
    """Per-robot observation.

    Attributes:
      proprio: ``(..., N, 6)`` world-frame ``[v_x, v_y, v_des_x, v_des_y, theta, R_c]``.
      neighbours: ``(..., N, K, 8)`` per-neighbour ``[apex, left ray, right ray, d, r_e]``,
        ordered by ascending danger so the most dangerous neighbour is last; unused
        slots are zero and come first.
      neighbour_mask: ``(..., N, K)`` bool, which neighbour slots hold a real neighbour.
    """

    proprio: Array
    neighbours: Array
    neighbour_mask: Array


@struct.dataclass
class NeighbourTerms:
    """Everything the observation and the reward need about each (ego, candidate) pair.

    Attributes:
      features: ``(N, C, 8)`` the per-neighbour vector (zeros where invalid).
      collision_time: ``(N, C)`` expected collision time of the ego's command (s); ``inf``
        when the command is outside the cone, beyond the horizon, or the pair is invalid.
      distance: ``(N, C)`` the ``d`` entry (m).
      valid: ``(N, C)`` bool, candidate in sensing range (and real).
    """

    features: Array
    collision_time: Array
    distance: Array
    valid: Array


def desired_velocity(
    position: Array,
    goal: Array,
    stopped: Array,
    desired_speed: float | Array,
    goal_tolerance: float | Array,
) -> Array:
    """``v_des = speed * unit(goal - p)``, zero within ``goal_tolerance`` or when stopped.

    Shapes: ``(N, 2), (N, 2), (N,) -> (N, 2)``.
    """
    to_goal = goal - position
    far = (geo.norm(to_goal) > goal_tolerance) & ~stopped
    return jnp.where(far[:, None], desired_speed * geo.safe_unit(to_goal), 0.0)


@struct.dataclass
class Scene:
    """What the observation reads of one environment: ``N`` robot slots, ``S`` segments,
    ``M`` static discs. The environment builds it from its state
    (:meth:`rvojax.env.EnvState.scene`).

    Attributes:
      position: ``(N, 2)`` robot positions (m).
      heading: ``(N,)`` headings (rad).
      velocity: ``(N, 2)`` actual world-frame velocities (m/s).
      command: ``(N, 2)`` the commanded velocities the cones judge (m/s): the one of the
        step that led here for the observation (zero after a reset), the new one for the
        reward.
      goal: ``(N, 2)`` goals (m).
      radius: ``(N,)`` body radii (m); the ego uses ``R_c = radius + safety_margin``,
        neighbours are sensed with their body radius.
      present: ``(N,)`` bool robots that exist in the world (active slots, less the
        robots removed after a collision); the others observe nothing and are not seen.
      stopped: ``(N,)`` bool robots that no longer move (arrived or collided): they are
        seen as static obstacles (VO apex).
      segment, segment_mask: ``(S, 2, 2)`` line obstacles ``[[x0, y0], [x1, y1]]`` (m)
        and their ``(S,)`` mask.
      disc_position, disc_radius, disc_mask: ``(M, 2)`` centres (m), ``(M,)`` radii (m)
        and ``(M,)`` mask of the static discs.
    """

    position: Array
    heading: Array
    velocity: Array
    command: Array
    goal: Array
    radius: Array
    present: Array
    stopped: Array
    segment: Array
    segment_mask: Array
    disc_position: Array
    disc_radius: Array
    disc_mask: Array


class ObservationParams(Protocol):
    """The constants the observation reads; :class:`rvojax.env.EnvParams` has them all.

    Attributes:
      safety_margin: added to the ego's body radius: ``R_c = radius + safety_margin`` (m).
      sensing_range: robots and discs count when their centre is within this range;
        segments are clipped to the sensing disc (m).
      desired_speed: speed of the desired velocity toward the goal (m/s).
      goal_tolerance: no desired velocity within this distance of the goal (m).
      disc_horizon, segment_horizon: collision times at or beyond these count as none,
        for robots and discs, and for segments (s).
      inverse_time_offset: the 0.2 in ``r_e = 1 / (t_e + 0.2)`` (s).
      zero_velocity_static: a robot with exactly zero velocity is seen as static (VO
        apex) even while it navigates (an authors'-simulator rule).
      empty_neighbour_token: a robot with no neighbour in range gets one all-zero
        8-vector in its last slot, marked present (an authors'-simulator rule).
      round_observation: every observation entry rounded to 0.01 (an authors'-simulator
        rule).
    """

    safety_margin: float | Array
    sensing_range: float | Array
    desired_speed: float | Array
    goal_tolerance: float | Array
    disc_horizon: float | Array
    segment_horizon: float | Array
    inverse_time_offset: float | Array
    zero_velocity_static: bool | Array
    empty_neighbour_token: bool | Array
    round_observation: bool | Array


class _Discs(NamedTuple):
    """Disc-shaped candidates: ``(M, 2)`` centres (m) and velocities (m/s), ``(M,)``
    radii (m) and ``(M,)`` bool static flags (VO apex instead of RVO apex)."""

    position: Array
    velocity: Array
    radius: Array
    static: Array


def _disc_terms(
    scene: Scene, ego_radius: Array, other: _Discs, valid: Array, horizon: float | Array
) -> tuple[Array, Array, Array, Array, Array]:
    """Cone, distance and collision time for every (ego, disc) pair: ``(N, M, ...)``.

    ``ego_radius (N,)`` is ``R_c``; ``valid (N, M)`` marks the pairs that count."""
    relative = other.position[None, :, :] - scene.position[:, None, :]
    combined = ego_radius[:, None] + other.radius[None, :]
    left, right = geo.disc_cone(relative, combined)
    static = other.static[None, :, None]
    ego_v = scene.velocity[:, None, :]
    other_v = other.velocity[None, :, :]
    command = scene.command[:, None, :]
    # RVO apex (v_i + v_j)/2 for moving neighbours, VO apex v_j for static ones.
    apex = jnp.where(static, other_v, 0.5 * (ego_v + other_v))
    relative_velocity = jnp.where(static, command - other_v, 2.0 * command - ego_v - other_v)
    inside = geo.in_cone(command, apex, left, right)
    time = geo.disc_collision_time(-relative, relative_velocity, combined)
    time = jnp.where(valid & inside & (time < horizon), time, jnp.inf)
    distance = geo.norm(relative) - other.radius[None, :]
    return apex, left, right, distance, time


def _segment_terms(
    scene: Scene, ego_radius: Array, params: ObservationParams
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """VO of every (ego, segment) pair after clipping to the sensing disc: ``(N, S, ...)``."""
    p = scene.position[:, None, :]
    start, end, nonempty = geo.clip_segment_to_disc(
        scene.segment[None, :, 0, :], scene.segment[None, :, 1, :], p, params.sensing_range
    )
    valid = nonempty & scene.segment_mask[None, :]
    radius = ego_radius[:, None]
    left, right = geo.segment_cone(p, start, end, radius)
    command = jnp.broadcast_to(scene.command[:, None, :], left.shape)
    apex = jnp.zeros_like(left)
    inside = geo.in_cone(command, apex, left, right)
    time = geo.segment_collision_time(p, command, start, end, radius)
    time = jnp.where(valid & inside & (time < params.segment_horizon), time, jnp.inf)
    distance = geo.point_segment_distance(p, start, end)
    return apex, left, right, distance, time, valid


def neighbour_terms(scene: Scene, params: ObservationParams) -> NeighbourTerms:
    """RVO/VO terms of every robot against every candidate (robots, discs, segments),
    judging ``scene.command``.

    Args:
      scene: :class:`Scene` with ``N`` robot slots, ``M`` discs and ``S`` segments.
      params: :class:`ObservationParams` (``safety_margin``, ``sensing_range``,
        ``disc_horizon``, ``segment_horizon`` and ``inverse_time_offset`` are read).

    Returns:
      :class:`NeighbourTerms` over ``C = N + M + S`` candidates.
    """
    position, present = scene.position, scene.present
    n = position.shape[0]
    ego_radius = scene.radius + params.safety_margin
    gap = geo.norm(position[None, :, :] - position[:, None, :])
    robot_valid = (
        present[:, None]
        & present[None, :]
        & ~jnp.eye(n, dtype=bool)
        & (gap <= params.sensing_range)
    )
    standing = lambda stopped: stopped | jnp.all(scene.velocity == 0.0, axis=-1)
    static = rules.when(params.zero_velocity_static, standing, scene.stopped)
    robots = _disc_terms(
        scene,
        ego_radius,
        _Discs(position, scene.velocity, scene.radius, static),
        robot_valid,
        params.disc_horizon,
    )
    disc_gap = geo.norm(scene.disc_position[None, :, :] - position[:, None, :])
    disc_valid = present[:, None] & scene.disc_mask[None, :] & (disc_gap <= params.sensing_range)
    discs = _disc_terms(
        scene,
        ego_radius,
        _Discs(
            scene.disc_position,
            jnp.zeros_like(scene.disc_position),
            scene.disc_radius,
            jnp.ones_like(scene.disc_mask),
        ),
        disc_valid,
        params.disc_horizon,
    )
    *segments, segment_valid = _segment_terms(scene, ego_radius, params)
    segment_valid = segment_valid & present[:, None]

    def cat(index: int) -> Array:
        return jnp.concatenate([robots[index], discs[index], segments[index]], axis=1)

    apex, left, right, distance, time = (cat(i) for i in range(5))
    valid = jnp.concatenate([robot_valid, disc_valid, segment_valid], axis=1)
    time = jnp.where(valid, time, jnp.inf)
    inverse_time = geo.inverse_collision_time(time, params.inverse_time_offset)
    features = jnp.concatenate(
        [apex, left, right, distance[..., None], inverse_time[..., None]], axis=-1
    )
    features = jnp.where(valid[..., None], features, 0.0)
    return NeighbourTerms(features=features, collision_time=time, distance=distance, valid=valid)


def danger_rank(terms: NeighbourTerms) -> Array:
    """``(N, C)`` int: each candidate's place in the paper's order, 0 = most dangerous.

    Candidates rank by descending ``r_e``, ties by ascending ``d`` (then by index, for
    determinism); invalid candidates rank after every valid one. Computed with all-pairs
    comparisons: no sort, which is slow on CPU for tiny arrays.
    """
    danger = jnp.where(terms.valid, terms.features[..., 7], -1.0)
    nearness = jnp.where(terms.valid, -terms.distance, -jnp.inf)
    c = danger.shape[-1]
    index = jnp.arange(c)
    # more_dangerous[n, j, k]: candidate k ranks strictly above candidate j.
    d_j, d_k = danger[:, :, None], danger[:, None, :]
    n_j, n_k = nearness[:, :, None], nearness[:, None, :]
    more_dangerous = (d_k > d_j) | (
        (d_k == d_j) & ((n_k > n_j) | ((n_k == n_j) & (index[None, :] < index[:, None])))
    )
    return jnp.sum(more_dangerous, axis=-1)


def select_neighbours(terms: NeighbourTerms, kappa: int) -> tuple[Array, Array]:
    """Keep the ``kappa`` most dangerous valid candidates in the paper's order.

    Candidates are sorted by ascending ``r_e``, ties by descending ``d`` (see
    :func:`danger_rank`), and the last ``kappa`` are kept, so the most dangerous neighbour
    is in the last slot. Selection scatters by rank with a one-hot contraction.

    Returns:
      ``neighbours (N, K, 8)`` and ``mask (N, K)``; unused slots are zero and come first.
    """
    rank = danger_rank(terms)
    slot = kappa - 1 - rank
    # Ranks are a permutation, so each slot has at most one source; slots beyond the
    # candidate count (C < kappa) have none.
    one_hot = slot[:, :, None] == jnp.arange(kappa)  # (N, C, K)
    source = jnp.argmax(one_hot, axis=1)  # (N, K)
    mask = jnp.any(one_hot, axis=1) & jnp.take_along_axis(terms.valid, source, axis=1)
    neighbours = jnp.take_along_axis(terms.features, source[:, :, None], axis=1)
    return jnp.where(mask[..., None], neighbours, 0.0), mask


def build_observation(scene: Scene, params: ObservationParams, *, kappa: int) -> Observation:
    """The full observation of every robot slot.

    Args:
      scene: :class:`Scene`; ``scene.command`` is the velocity commanded at the step that
        led here (zero after a reset).
      params: :class:`ObservationParams` (every field is read).
      kappa: neighbour slots ``K`` (static).

    Returns:
      :class:`Observation` with ``(N, 6)``, ``(N, K, 8)`` and ``(N, K)`` arrays; robots
      that are not present get zero observations.
    """
    terms = neighbour_terms(scene, params)
    neighbours, mask = select_neighbours(terms, kappa)
    v_des = desired_velocity(
        scene.position, scene.goal, scene.stopped, params.desired_speed, params.goal_tolerance
    )
    proprio = jnp.concatenate(
        [
            scene.velocity,
            v_des,
            scene.heading[:, None],
            (scene.radius + params.safety_margin)[:, None],
        ],
        axis=-1,
    )
    proprio = jnp.where(scene.present[:, None], proprio, 0.0)

    def token(m: Array) -> Array:
        empty = ~jnp.any(m, axis=-1, keepdims=True) & scene.present[:, None]
        return m | (empty & (jnp.arange(kappa) == kappa - 1))

    mask = rules.when(params.empty_neighbour_token, token, mask)
    proprio = rules.when(params.round_observation, rules.round_hundredths, proprio)
    neighbours = rules.when(params.round_observation, rules.round_hundredths, neighbours)
    return Observation(proprio=proprio, neighbours=neighbours, neighbour_mask=mask)
