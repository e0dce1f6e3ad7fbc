"""ORCA (optimal reciprocal collision avoidance) in JAX: RVO2 2.0.3's algorithm, batched.

A re-implementation of ``RVO::Agent::computeNewVelocity`` of the RVO2 library (van den
Berg, Guy, Lin and Manocha, "Reciprocal n-body collision avoidance", ISRR 2009) as a pure,
jittable function of one environment's arrays; ``jax.vmap`` adds the environment axis.
Per agent it builds

1. obstacle ORCA lines for every line segment in range, exactly as RVO2 builds them for
   a 2-vertex obstacle (the edge the agent is on the right of, the "already covered"
   test against earlier obstacle lines, vertex/segment collision, oblique views, legs,
   foreign legs, cut-off circles and cut-off line), nearest segment first as RVO2's
   obstacle k-d tree returns them;
2. agent ORCA lines against every other active agent within ``neighbor_distance``,
   nearest first as RVO2's agent k-d tree returns them, with RVO2's collision branch
   (cut-off circle of time ``time_step``) for overlapping agents; the line's point is
   ``v + u / 2`` (reciprocal) or ``v + u`` against agents flagged ``static``;
3. RVO2's incremental linear programs: ``linearProgram2`` (closest velocity to the
   preferred one inside the max-speed disc and all half-planes) and, when it is
   infeasible, ``linearProgram3`` (minimise the largest violation of the agent lines
   while keeping the obstacle lines hard).

Every loop is a fixed-size ``lax`` loop over line *slots* with validity masks; masked
slots are skipped exactly as if they were absent, so the result equals RVO2's on the
compacted list. Shapes: ``N`` agents, ``S`` segments, ``M = K + 2 S + N`` line slots
per agent (``K`` optional extra hard lines, two candidate edges per segment).

Deviations from RVO2, all outside its well-defined domain:

* all agents within range are neighbours (RVO2 keeps the ``maxNeighbors`` closest);
* RVO2's obstacle k-d tree splits an edge that crosses another obstacle's supporting
  line into two pieces; here segments are never split (parity holds for segment sets
  in which no segment crosses another's supporting line);
* ties in distance are broken by index (RVO2: k-d tree traversal order);
* where RVO2 divides by zero (coincident agents with equal velocities, an agent exactly
  on a cut-off centre, zero-length segments) this code uses a fixed fallback direction
  or masks the segment, and never returns NaN or Inf.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rvojax.controller import command_to_action
from rvojax.env import EnvParams, EnvState
from rvojax.observation import Observation, desired_velocity
from rvojax.validation import check_range

Array = jax.Array

# RVO2's RVO_EPSILON (Vector2.cc): parallel-line and "already covered" tolerance.
RVO_EPSILON = 1e-5


@struct.dataclass
class OrcaParams:
    """Constants of ORCA (RVO2's per-agent parameters). Units: m, s, m/s.

    Attributes:
      neighbor_distance: other agents whose centre is closer than this are neighbours
        (m). Default 4.0, the robots' sensing range (docs/method.md section 3).
      time_horizon: ORCA's time horizon against other agents (s).
      time_horizon_obstacle: time horizon against segments (s). Default 5.0, the same as
        ``time_horizon``, as in RVO2's own examples (Blocks: 5/5, Circle: 10/10). It also
        sets the obstacle search range ``time_horizon_obstacle * max_speed + radius``.
      max_speed: radius of the velocity disc the new velocity lies in (m/s); 1.5, the
        environment's speed limit.
      time_step: the control period (s). Only RVO2's collision branch uses it: overlapping
        agents are given the cut-off circle of time ``time_step``, i.e. they try to
        separate within one step.
      radius_margin: added to every body radius to get the ORCA radius (m). Default 0.1,
        so the ORCA radius of a 0.2 m robot is the training collision radius
        ``R_c = body + safety margin = 0.3 m`` (docs/method.md section 1); segment constraints use
        the same inflated radius.
    """

    neighbor_distance: float = 4.0
    time_horizon: float = 5.0
    time_horizon_obstacle: float = 5.0
    max_speed: float = 1.5
    time_step: float = 0.1
    radius_margin: float = 0.1

    def __post_init__(self) -> None:
        o = "OrcaParams"
        check_range(o, "neighbor_distance", self.neighbor_distance, 0.0, 1e4)
        check_range(o, "time_horizon", self.time_horizon, 0.0, 1e4, low_open=True)
        check_range(o, "time_horizon_obstacle", self.time_horizon_obstacle, 0.0, 1e4, low_open=True)
        check_range(o, "max_speed", self.max_speed, 0.0, 1e4, low_open=True)
        check_range(o, "time_step", self.time_step, 0.0, 1e3, low_open=True)
        check_range(o, "radius_margin", self.radius_margin, 0.0, 1e3)

    def replace(self, **changes: Any) -> OrcaParams:  # typed wrapper of flax's replace
        return dataclasses.replace(self, **changes)


class Lines(NamedTuple):
    """ORCA half-planes in RVO2's ``Line`` form, one set per agent.

    A velocity ``v`` satisfies line ``k`` when ``det(direction_k, point_k - v) <= 0``,
    i.e. it lies on the left of the directed line.

    Attributes:
      point: ``(..., M, 2)`` a point on each line (m/s).
      direction: ``(..., M, 2)`` unit direction of each line.
      valid: ``(..., M)`` bool, slots that hold a line (others constrain nothing).
      hard: ``(..., M)`` bool, slots RVO2 counts as obstacle lines (kept hard by
        ``linearProgram3``); they come before every agent slot.
    """

    point: Array
    direction: Array
    valid: Array
    hard: Array


# --------------------------------------------------------------------------- helpers


def _det(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _vec(x: Array, y: Array) -> Array:
    return jnp.stack([x, y], axis=-1)


def _safe_sqrt(x: Array) -> Array:
    return jnp.sqrt(jnp.maximum(x, 0.0))


def _normalize(v: Array, fallback: Array | None = None) -> Array:
    """RVO2's ``normalize`` (``v / abs(v)``); ``fallback`` (default +x) for a zero vector."""
    length = jnp.sqrt(_dot(v, v))
    nonzero = length > 0.0
    inv = 1.0 / jnp.where(nonzero, length, 1.0)
    if fallback is None:
        fallback = jnp.array([1.0, 0.0], dtype=v.dtype)
    return jnp.where(nonzero[..., None], v * inv[..., None], fallback)


def _left_leg(rel: Array, dist_sq: Array, radius: Array) -> Array:
    """Left tangent direction from the agent to a disc of ``radius`` at ``rel``."""
    leg = _safe_sqrt(dist_sq - radius * radius)
    inv = 1.0 / jnp.where(dist_sq > 0.0, dist_sq, 1.0)
    return (
        _vec(rel[..., 0] * leg - rel[..., 1] * radius, rel[..., 0] * radius + rel[..., 1] * leg)
        * inv[..., None]
    )


def _right_leg(rel: Array, dist_sq: Array, radius: Array) -> Array:
    """Right tangent direction from the agent to a disc of ``radius`` at ``rel``."""
    leg = _safe_sqrt(dist_sq - radius * radius)
    inv = 1.0 / jnp.where(dist_sq > 0.0, dist_sq, 1.0)
    return (
        _vec(rel[..., 0] * leg + rel[..., 1] * radius, -rel[..., 0] * radius + rel[..., 1] * leg)
        * inv[..., None]
    )


# ------------------------------------------------------------------- obstacle lines


def _edge_lines(
    a: Array,
    b: Array,
    position: Array,
    velocity: Array,
    radius: Array,
    inv_horizon: Array,
) -> tuple[Array, Array, Array]:
    """Candidate ORCA line of one agent for 2-vertex-obstacle edges ``a -> b``.

    Follows the obstacle branch of RVO2's ``computeNewVelocity`` after the "already
    covered" test. For a 2-vertex obstacle the vertex at ``a`` (obstacle1) has
    direction ``d = unit(b - a)``, the vertex at ``b`` (obstacle2) direction ``-d``, both
    are convex and each is the other's previous/next vertex. Kept as one function, in
    RVO2's order, so it can be read line by line against the reference implementation.

    Shapes: ``a, b (E, 2)``; agent data unbatched. Returns ``point (E, 2)``,
    ``direction (E, 2)`` and ``emits (E,)`` (False where RVO2 ``continue``s without
    adding a line).
    """
    rel1 = a - position
    rel2 = b - position
    dist_sq1 = _dot(rel1, rel1)
    dist_sq2 = _dot(rel2, rel2)
    radius_sq = radius * radius
    obstacle_vector = b - a
    length_sq = _dot(obstacle_vector, obstacle_vector)
    s = _dot(-rel1, obstacle_vector) / jnp.where(length_sq > 0.0, length_sq, 1.0)
    dist_sq_line = _dot(-rel1 - s[:, None] * obstacle_vector, -rel1 - s[:, None] * obstacle_vector)
    d = _normalize(obstacle_vector)  # obstacle1->direction_
    d_b = _normalize(-obstacle_vector)  # obstacle2->direction_ (2-vertex obstacle)
    zero = jnp.zeros_like(rel1)

    # Collision branches: a line through the origin.
    hit_left = (s < 0.0) & (dist_sq1 <= radius_sq)
    hit_right = ~hit_left & (s > 1.0) & (dist_sq2 <= radius_sq)
    hit_segment = ~hit_left & ~hit_right & (s >= 0.0) & (s <= 1.0) & (dist_sq_line <= radius_sq)
    collision = hit_left | hit_right | hit_segment
    # The fallbacks only matter for an agent exactly on a vertex, where RVO2 divides by
    # zero; such an agent has leftOf == 0 and the edge is never queried anyway.
    dir_left_hit = _normalize(_vec(-rel1[:, 1], rel1[:, 0]), -d)
    dir_right_hit = _normalize(_vec(-rel2[:, 1], rel2[:, 0]), -d)
    collision_dir = jnp.where(
        hit_left[:, None], dir_left_hit, jnp.where(hit_right[:, None], dir_right_hit, -d)
    )
    # Right vertex: "ignore if it will be taken care of by the neighbouring obstacle".
    collision_emits = ~hit_right | (_det(rel2, d_b) >= 0.0)

    # No collision: legs. Oblique views let one vertex define both legs.
    oblique_left = (s < 0.0) & (dist_sq_line <= radius_sq)
    oblique_right = ~oblique_left & (s > 1.0) & (dist_sq_line <= radius_sq)
    same = oblique_left | oblique_right
    left_leg = jnp.where(
        oblique_right[:, None], _left_leg(rel2, dist_sq2, radius), _left_leg(rel1, dist_sq1, radius)
    )
    right_leg = jnp.where(
        oblique_left[:, None],
        _right_leg(rel1, dist_sq1, radius),
        _right_leg(rel2, dist_sq2, radius),
    )
    # obstacle1/obstacle2 after RVO2's reassignment in the oblique cases.
    o1_point = jnp.where(oblique_right[:, None], b, a)
    o1_dir = jnp.where(oblique_right[:, None], d_b, d)
    o2_point = jnp.where(oblique_left[:, None], a, b)
    o2_dir = jnp.where(oblique_left[:, None], d, d_b)
    left_neighbor_dir = jnp.where(oblique_right[:, None], d, d_b)  # obstacle1->previous_

    # Legs can never point into the neighbouring edge of a convex vertex.
    left_foreign = _det(left_leg, -left_neighbor_dir) >= 0.0
    left_leg = jnp.where(left_foreign[:, None], -left_neighbor_dir, left_leg)
    right_foreign = _det(right_leg, o2_dir) <= 0.0
    right_leg = jnp.where(right_foreign[:, None], o2_dir, right_leg)

    left_cutoff = inv_horizon * (o1_point - position)
    right_cutoff = inv_horizon * (o2_point - position)
    cutoff_vector = right_cutoff - left_cutoff
    cutoff_sq = _dot(cutoff_vector, cutoff_vector)
    t = jnp.where(
        same,
        0.5,
        _dot(velocity - left_cutoff, cutoff_vector) / jnp.where(cutoff_sq > 0.0, cutoff_sq, 1.0),
    )
    t_left = _dot(velocity - left_cutoff, left_leg)
    t_right = _dot(velocity - right_cutoff, right_leg)

    on_left_circle = ((t < 0.0) & (t_left < 0.0)) | (same & (t_left < 0.0) & (t_right < 0.0))
    on_right_circle = ~on_left_circle & (t > 1.0) & (t_right < 0.0)
    circle_center = jnp.where(on_right_circle[:, None], right_cutoff, left_cutoff)
    unit_w = _normalize(velocity - circle_center, -d)
    circle_dir = _vec(unit_w[:, 1], -unit_w[:, 0])
    circle_point = circle_center + (radius * inv_horizon) * unit_w

    inf = jnp.inf
    dist_sq_cutoff = jnp.where(
        (t < 0.0) | (t > 1.0) | same,
        inf,
        _dot(
            velocity - (left_cutoff + t[:, None] * cutoff_vector),
            velocity - (left_cutoff + t[:, None] * cutoff_vector),
        ),
    )
    left_foot = velocity - (left_cutoff + t_left[:, None] * left_leg)
    right_foot = velocity - (right_cutoff + t_right[:, None] * right_leg)
    dist_sq_left = jnp.where(t_left < 0.0, inf, _dot(left_foot, left_foot))
    dist_sq_right = jnp.where(t_right < 0.0, inf, _dot(right_foot, right_foot))

    on_cutoff = (dist_sq_cutoff <= dist_sq_left) & (dist_sq_cutoff <= dist_sq_right)
    on_left_leg = ~on_cutoff & (dist_sq_left <= dist_sq_right)
    on_right_leg = ~on_cutoff & ~on_left_leg
    leg_dir = jnp.where(
        on_cutoff[:, None], -o1_dir, jnp.where(on_left_leg[:, None], left_leg, -right_leg)
    )
    leg_base = jnp.where(on_right_leg[:, None], right_cutoff, left_cutoff)
    leg_point = leg_base + (radius * inv_horizon) * _vec(-leg_dir[:, 1], leg_dir[:, 0])
    leg_emits = ~(on_left_leg & left_foreign) & ~(on_right_leg & right_foreign)

    on_circle = on_left_circle | on_right_circle
    point = jnp.where(
        collision[:, None], zero, jnp.where(on_circle[:, None], circle_point, leg_point)
    )
    direction = jnp.where(
        collision[:, None], collision_dir, jnp.where(on_circle[:, None], circle_dir, leg_dir)
    )
    emits = jnp.where(collision, collision_emits, on_circle | leg_emits)
    return point, direction, emits


def _obstacle_lines(
    position: Array,
    velocity: Array,
    radius: Array,
    max_speed: Array,
    segment: Array,
    segment_mask: Array,
    params: OrcaParams,
) -> tuple[Array, Array, Array]:
    """Obstacle ORCA lines of one agent: ``(2S, 2)`` points, directions, ``(2S,)`` valid.

    RVO2 stores a segment as two edges, ``p0 -> p1`` and ``p1 -> p0``; its k-d tree
    returns an edge only when the agent is strictly on its right (``leftOf < 0``) and the
    point-segment distance is below ``time_horizon_obstacle * max_speed + radius``,
    sorted by that distance. Lines are then emitted in that order, each skipped when
    earlier obstacle lines already cover both of its vertices.
    """
    a = jnp.concatenate([segment[:, 0], segment[:, 1]], axis=0)
    b = jnp.concatenate([segment[:, 1], segment[:, 0]], axis=0)
    mask = jnp.concatenate([segment_mask, segment_mask], axis=0)
    edge = b - a
    length_sq = _dot(edge, edge)
    left_of = _det(a - position, edge)  # RVO2 leftOf(a, b, position)
    r = _dot(position - a, edge) / jnp.where(length_sq > 0.0, length_sq, 1.0)
    closest = jnp.where(
        (r < 0.0)[:, None], a, jnp.where((r > 1.0)[:, None], b, a + r[:, None] * edge)
    )
    dist_sq = _dot(position - closest, position - closest)
    search = params.time_horizon_obstacle * max_speed + radius
    queried = mask & (length_sq > 0.0) & (left_of < 0.0) & (dist_sq < search * search)

    order = jnp.argsort(jnp.where(queried, dist_sq, jnp.inf), stable=True)
    a, b, queried = a[order], b[order], queried[order]
    inv_horizon = 1.0 / params.time_horizon_obstacle
    point, direction, emits = _edge_lines(a, b, position, velocity, radius, inv_horizon)

    # covered[k, j]: line j (if emitted) already covers both vertices of edge k.
    def side(vertex: Array) -> Array:
        rel = inv_horizon * (vertex - position)
        return (
            _det(rel[:, None, :] - point[None, :, :], direction[None, :, :]) - inv_horizon * radius
            >= -RVO_EPSILON
        )

    covered = side(a) & side(b)
    count = a.shape[0]

    def emit(k: Array, kept: Array) -> Array:
        earlier = jnp.arange(count) < k
        already = jnp.any(kept & earlier & covered[k])
        return kept.at[k].set(queried[k] & emits[k] & ~already)

    kept = jax.lax.fori_loop(0, count, emit, jnp.zeros(count, bool))
    return point, direction, kept


# ---------------------------------------------------------------------- agent lines


def _agent_lines(
    index: Array,
    position: Array,
    velocity: Array,
    radius: Array,
    all_position: Array,
    all_velocity: Array,
    all_radius: Array,
    active: Array,
    static: Array,
    params: OrcaParams,
) -> tuple[Array, Array, Array]:
    """Agent ORCA lines of agent ``index`` against all ``N`` agents, nearest first.

    Returns ``point (N, 2)``, ``direction (N, 2)`` and ``valid (N,)`` in RVO2's order
    (ascending centre distance; invalid slots last).
    """
    n = all_position.shape[0]
    rel_pos = all_position - position
    rel_vel = velocity - all_velocity
    dist_sq = _dot(rel_pos, rel_pos)
    combined = radius + all_radius
    combined_sq = combined * combined
    inv_horizon = 1.0 / params.time_horizon
    others = jnp.arange(n) != index
    valid = others & active & (dist_sq < params.neighbor_distance**2)

    # No collision: project on the cut-off circle or on a leg.
    w = rel_vel - inv_horizon * rel_pos
    w_sq = _dot(w, w)
    dot_product = _dot(w, rel_pos)
    on_circle = (dot_product < 0.0) & (dot_product * dot_product > combined_sq * w_sq)
    w_len = jnp.sqrt(w_sq)
    unit_w = w / jnp.where(w_len > 0.0, w_len, 1.0)[:, None]
    circle_dir = _vec(unit_w[:, 1], -unit_w[:, 0])
    circle_u = ((combined * inv_horizon - w_len)[:, None]) * unit_w
    left = _det(rel_pos, w) > 0.0
    leg_dir = jnp.where(
        left[:, None],
        _left_leg(rel_pos, dist_sq, combined),
        -_right_leg(rel_pos, dist_sq, combined),
    )
    leg_u = _dot(rel_vel, leg_dir)[:, None] * leg_dir - rel_vel
    free_dir = jnp.where(on_circle[:, None], circle_dir, leg_dir)
    free_u = jnp.where(on_circle[:, None], circle_u, leg_u)

    # Collision: cut-off circle of time time_step. Coincident agents with equal
    # velocities (w = 0, a division by zero in RVO2) separate along +-x by index.
    inv_step = 1.0 / params.time_step
    w_hit = rel_vel - inv_step * rel_pos
    hit_len = jnp.sqrt(_dot(w_hit, w_hit))
    sign = jnp.where(jnp.arange(n) > index, 1.0, -1.0).astype(position.dtype)
    fallback = _vec(sign, jnp.zeros_like(sign))
    unit_hit = jnp.where(
        (hit_len > 0.0)[:, None],
        w_hit / jnp.where(hit_len > 0.0, hit_len, 1.0)[:, None],
        fallback,
    )
    hit_dir = _vec(unit_hit[:, 1], -unit_hit[:, 0])
    hit_u = ((combined * inv_step - hit_len)[:, None]) * unit_hit

    free = dist_sq > combined_sq
    direction = jnp.where(free[:, None], free_dir, hit_dir)
    u = jnp.where(free[:, None], free_u, hit_u)
    # Static agents (stopped robots) will not reciprocate: take full responsibility.
    share = jnp.where(static, 1.0, 0.5).astype(position.dtype)
    point = velocity + share[:, None] * u

    order = jnp.argsort(jnp.where(valid, dist_sq, jnp.inf), stable=True)
    return point[order], direction[order], valid[order]


# ------------------------------------------------------------------ linear programs


def _lp1(
    lines: Lines, k: Array, radius: Array, opt: Array, direction_opt: bool
) -> tuple[Array, Array]:
    """RVO2 ``linearProgram1`` on slot ``k`` against the valid slots before it.

    The loop of the C++ code is vectorised: ``tLeft`` only grows and ``tRight`` only
    shrinks, so failing at some prefix is the same as failing at the end.
    Returns ``(success, result)``.
    """
    point, direction = lines.point, lines.direction
    m = point.shape[0]
    pk, dk = point[k], direction[k]
    dot_product = _dot(pk, dk)
    discriminant = dot_product * dot_product + radius * radius - _dot(pk, pk)
    root = _safe_sqrt(discriminant)
    t_left = -dot_product - root
    t_right = -dot_product + root

    denominator = _det(dk, direction)
    numerator = _det(direction, pk - point)
    before = lines.valid & (jnp.arange(m) < k)
    parallel = jnp.abs(denominator) <= RVO_EPSILON
    parallel_fail = jnp.any(before & parallel & (numerator < 0.0))
    t = numerator / jnp.where(parallel, 1.0, denominator)
    bounds_right = before & ~parallel & (denominator >= 0.0)
    bounds_left = before & ~parallel & (denominator < 0.0)
    t_right = jnp.minimum(t_right, jnp.min(jnp.where(bounds_right, t, jnp.inf)))
    t_left = jnp.maximum(t_left, jnp.max(jnp.where(bounds_left, t, -jnp.inf)))
    success = (discriminant >= 0.0) & ~parallel_fail & (t_left <= t_right)

    if direction_opt:
        t_opt = jnp.where(_dot(opt, dk) > 0.0, t_right, t_left)
    else:
        t_opt = _dot(dk, opt - pk)
        t_opt = jnp.where(t_opt < t_left, t_left, jnp.where(t_opt > t_right, t_right, t_opt))
    return success, pk + t_opt * dk


def _lp2(lines: Lines, radius: Array, opt: Array, direction_opt: bool) -> tuple[Array, Array]:
    """RVO2 ``linearProgram2``: returns ``(result (2,), failed slot or M)``."""
    m = lines.point.shape[0]
    if direction_opt:
        result = opt * radius
    else:
        opt_sq = _dot(opt, opt)
        result = jnp.where(opt_sq > radius * radius, _normalize(opt) * radius, opt)

    def body(k: Array, carry: tuple[Array, Array]) -> tuple[Array, Array]:
        result, fail = carry
        violated = (
            (fail == m) & lines.valid[k] & (_det(lines.direction[k], lines.point[k] - result) > 0.0)
        )
        success, candidate = _lp1(lines, k, radius, opt, direction_opt)
        result = jnp.where(violated & success, candidate, result)
        fail = jnp.where(violated & ~success, k, fail)
        return result, fail

    return jax.lax.fori_loop(0, m, body, (result, jnp.asarray(m, jnp.int32)))


def _lp3(lines: Lines, begin: Array, radius: Array, result: Array) -> Array:
    """RVO2 ``linearProgram3``: from the failed slot on, minimise the largest violation
    of the agent lines, keeping the hard (obstacle) lines hard. A ``while_loop`` so that
    agents (and batches) with no failure pay nothing."""
    point, direction, valid, hard = lines
    m = point.shape[0]
    slots = jnp.arange(m)

    def body(carry: tuple[Array, Array, Array]) -> tuple[Array, Array, Array]:
        i, result, distance = carry
        pi, di = point[i], direction[i]
        violated = valid[i] & (_det(di, pi - result) > distance)
        determinant = _det(di, direction)
        parallel = jnp.abs(determinant) <= RVO_EPSILON
        same_direction = parallel & (_dot(di, direction) > 0.0)
        projected_point = jnp.where(
            parallel[:, None],
            0.5 * (pi + point),
            pi
            + (_det(direction, pi - point) / jnp.where(parallel, 1.0, determinant))[:, None] * di,
        )
        projected_dir = _normalize(direction - di)
        projected = Lines(
            point=jnp.where(hard[:, None], point, projected_point),
            direction=jnp.where(hard[:, None], direction, projected_dir),
            valid=valid & (hard | ((slots < i) & ~same_direction)),
            hard=hard,
        )
        candidate, fail = _lp2(projected, radius, _vec(-di[1], di[0]), True)
        # A failure here is floating-point error only: RVO2 keeps the current result.
        candidate = jnp.where(fail < m, result, candidate)
        result = jnp.where(violated, candidate, result)
        distance = jnp.where(violated, _det(di, pi - result), distance)
        return i + 1, result, distance

    _, result, _ = jax.lax.while_loop(
        lambda carry: carry[0] < m, body, (begin, result, jnp.zeros((), result.dtype))
    )
    return result


def solve_lines(lines: Lines, max_speed: Array, pref_velocity: Array) -> Array:
    """RVO2's solver for one agent: ``linearProgram2``, then ``linearProgram3`` on
    failure. ``lines`` has shapes ``(M, ...)``; returns the new velocity ``(2,)``."""
    result, fail = _lp2(lines, max_speed, pref_velocity, False)
    # With no failure ``fail == M`` and the while loop of LP3 runs zero iterations.
    return _lp3(lines, fail, max_speed, result)


# ---------------------------------------------------------------------- public API


def orca_lines(
    position: Array,
    velocity: Array,
    radius: Array,
    active: Array,
    static: Array,
    segment: Array,
    segment_mask: Array,
    params: OrcaParams,
    *,
    max_speed: Array | None = None,
    extra_lines: Lines | None = None,
) -> Lines:
    """Every agent's ORCA lines in RVO2's order: ``Lines`` with shapes ``(N, M, ...)``.

    Slots are ``[extra hard lines (K), obstacle lines (2 S), agent lines (N)]``. See
    :func:`orca_velocities` for the arguments.
    """
    n = position.shape[0]
    dtype = position.dtype
    orca_radius = radius + params.radius_margin
    if max_speed is None:
        max_speed = jnp.full((n,), params.max_speed, dtype)
    segment = jnp.asarray(segment, dtype).reshape(-1, 2, 2)
    segment_mask = jnp.asarray(segment_mask, bool).reshape(-1)

    def one(i, p, v, r, vmax):
        parts_point, parts_dir, parts_valid, parts_hard = [], [], [], []
        if segment.shape[0] > 0:
            op, od, ov = _obstacle_lines(p, v, r, vmax, segment, segment_mask, params)
            parts_point.append(op)
            parts_dir.append(od)
            parts_valid.append(ov)
            parts_hard.append(jnp.ones(ov.shape, bool))
        ap, ad, av = _agent_lines(
            i, p, v, r, position, velocity, orca_radius, active, static, params
        )
        parts_point.append(ap)
        parts_dir.append(ad)
        parts_valid.append(av)
        parts_hard.append(jnp.zeros(av.shape, bool))
        return (
            jnp.concatenate(parts_point),
            jnp.concatenate(parts_dir),
            jnp.concatenate(parts_valid),
            jnp.concatenate(parts_hard),
        )

    point, direction, valid, hard = jax.vmap(one)(
        jnp.arange(n), position, velocity, orca_radius, max_speed
    )
    if extra_lines is not None:
        point = jnp.concatenate([extra_lines.point.astype(dtype), point], axis=1)
        direction = jnp.concatenate([extra_lines.direction.astype(dtype), direction], axis=1)
        valid = jnp.concatenate([extra_lines.valid, valid], axis=1)
        hard = jnp.concatenate([jnp.ones(extra_lines.valid.shape, bool), hard], axis=1)
    # Clean the unused slots so nothing undefined ever enters the solver's arithmetic.
    unit_x = jnp.array([1.0, 0.0], dtype)
    point = jnp.where(valid[..., None] & jnp.isfinite(point), point, 0.0)
    direction = jnp.where(valid[..., None] & jnp.isfinite(direction), direction, unit_x)
    return Lines(point=point, direction=direction, valid=valid, hard=hard)


def orca_velocities(
    position: Array,
    velocity: Array,
    pref_velocity: Array,
    radius: Array,
    active: Array,
    static: Array,
    segment: Array,
    segment_mask: Array,
    params: OrcaParams,
    *,
    max_speed: Array | None = None,
    extra_lines: Lines | None = None,
) -> Array:
    """New ORCA velocities of every agent of one environment (RVO2's ``doStep`` velocity).

    Args:
      position: ``(N, 2)`` agent centres (m).
      velocity: ``(N, 2)`` current velocities (m/s), RVO2's ``velocity_``.
      pref_velocity: ``(N, 2)`` preferred velocities (m/s).
      radius: ``(N,)`` body radii (m); ``params.radius_margin`` is added.
      active: ``(N,)`` bool; inactive agents are invisible to the others and get zero.
      static: ``(N,)`` bool agents that will not reciprocate (stopped robots): the others
        take the whole avoidance ``u`` instead of half of it.
      segment: ``(S, 2, 2)`` line-segment obstacles ``[[x0, y0], [x1, y1]]`` (m).
      segment_mask: ``(S,)`` bool.
      params: :class:`OrcaParams`.
      max_speed: optional ``(N,)`` per-agent speed limit (m/s), default
        ``params.max_speed``.
      extra_lines: optional per-agent hard half-planes ``Lines`` of shape ``(N, K, ...)``
        (``hard`` is ignored), placed before the obstacle lines; NH-ORCA uses them for
        its trackable-velocity polygon.

    Returns:
      ``(N, 2)`` new velocities (m/s), finite for any finite input.
    """
    n = position.shape[0]
    if max_speed is None:
        max_speed = jnp.full((n,), params.max_speed, position.dtype)
    lines = orca_lines(
        position,
        velocity,
        radius,
        active,
        static,
        segment,
        segment_mask,
        params,
        max_speed=max_speed,
        extra_lines=extra_lines,
    )
    new_velocity = jax.vmap(solve_lines)(lines, max_speed, pref_velocity)
    return jnp.where(active[:, None], new_velocity, 0.0)


# ---------------------------------------------------------------------- controller


def state_agents(
    state: EnvState, env_params: EnvParams, velocity: Array
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """ORCA agents of one environment: the robots, then the static discs.

    Returns ``position, velocity, pref_velocity (N + D, 2)`` and ``radius, active,
    static (N + D,)``. The preferred velocity is the desired velocity ``v_des`` (zero
    for stopped robots); ``velocity`` ``(N, 2)`` is the robots' current velocity as the
    caller chooses it. Stopped robots (arrived or collided) and discs are static
    agents: they do not move, so the others take full responsibility against them.
    """
    moving = state.moving
    pref = desired_velocity(
        state.position,
        state.goal,
        ~moving,
        env_params.desired_speed,
        env_params.goal_tolerance,
    )
    d = state.disc_position.shape[0]
    dtype = state.position.dtype
    zeros = jnp.zeros((d, 2), dtype)
    return (
        jnp.concatenate([state.position, state.disc_position.astype(dtype)]),
        jnp.concatenate([velocity, zeros]),
        jnp.concatenate([pref, zeros]),
        jnp.concatenate([state.radius, state.disc_radius.astype(dtype)]),
        jnp.concatenate([state.present(env_params), state.disc_mask]),
        jnp.concatenate([state.stopped, jnp.ones(d, bool)]),
    )


@dataclasses.dataclass(frozen=True)
class OrcaController:
    """The ORCA baseline: holonomic ORCA velocities tracked by the unicycle conversion.

    Each step every moving robot is an RVO2 agent with preferred velocity ``v_des``
    (``rvojax.observation.desired_velocity``), current velocity its actual velocity
    ``state.velocity`` and ORCA radius ``body + params.radius_margin``; stopped robots and
    static discs are static agents, segments are 2-vertex RVO2 obstacles. The new ORCA
    velocity is commanded exactly (``rvojax.controller.command_to_action``); the
    environment then applies its velocity box and the omni -> differential-drive
    conversion of docs/method.md section 2. Nothing accounts for the unicycle's tracking error, so
    ORCA's collision-free guarantee does not carry over (see :class:`NHOrcaController`).

    Attributes:
      params: :class:`OrcaParams`.
    """

    params: OrcaParams = dataclasses.field(default_factory=OrcaParams)
    name: str = "orca"

    def __call__(self, key: Array, obs: Observation, state: EnvState, params: EnvParams) -> Array:
        """``(N, 2)`` action for one environment (see :class:`rvojax.controller.Controller`)."""
        del key, obs
        n = state.position.shape[0]
        agents = state_agents(state, params, state.velocity)
        velocity = orca_velocities(*agents, state.segment, state.segment_mask, self.params)[:n]
        return command_to_action(velocity, state, params)
