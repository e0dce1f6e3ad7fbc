"""Planar geometry of velocity obstacles: cones, collision times, segment distances.

Every function is pure, works on arrays with arbitrary leading batch axes (the last axis
of a vector argument has size 2) and is NaN-free, in value and gradient, for the
degenerate cases a simulator meets: coincident centres, overlapping discs, zero
velocity and zero-length segments. Units are metres, seconds and metres per second.

"No collision" is reported as ``+inf`` by the collision-time functions; callers turn it
into a finite feature with :func:`inverse_collision_time` before anything leaves the
simulator.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

# Squared lengths below this are treated as zero (1e-6 m): far below any physical
# length in the simulator but well above float32 round-off of unit-scale numbers.
_TINY_SQ = 1e-12
_TINY = 1e-6


def cross(a: Array, b: Array) -> Array:
    """z-component of the 2-d cross product ``a x b``; shapes ``(..., 2) -> (...)``."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def dot(a: Array, b: Array) -> Array:
    """Dot product over the last axis; ``(..., 2) -> (...)``."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def safe_sqrt(x: Array) -> Array:
    """``sqrt(max(x, 0))`` whose gradient stays finite at and below zero."""
    positive = x > _TINY_SQ
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def norm(x: Array) -> Array:
    """Euclidean norm over the last axis, exact above 1e-6 and gradient-safe at zero."""
    return safe_sqrt(dot(x, x))


def safe_unit(x: Array, fallback: Array | None = None) -> Array:
    """``x / |x|``; where ``|x| < 1e-6`` returns ``fallback`` (default the x axis)."""
    length_sq = dot(x, x)
    nonzero = length_sq > _TINY_SQ
    inv = jax.lax.rsqrt(jnp.where(nonzero, length_sq, 1.0))
    if fallback is None:
        fallback = jnp.array([1.0, 0.0], dtype=x.dtype)
    return jnp.where(nonzero[..., None], x * inv[..., None], fallback)


def perpendicular(x: Array) -> Array:
    """``x`` rotated by +90 degrees (counter-clockwise)."""
    return jnp.stack([-x[..., 1], x[..., 0]], axis=-1)


def rotate_by_sin(unit: Array, sin_angle: Array) -> Array:
    """Rotate unit vectors counter-clockwise by the angle in ``[-pi/2, pi/2]`` whose sine is
    ``sin_angle``. Avoids trigonometric calls in the hot path."""
    cos_angle = safe_sqrt(1.0 - sin_angle * sin_angle)
    return cos_angle[..., None] * unit + sin_angle[..., None] * perpendicular(unit)


def wrap_angle(angle: Array) -> Array:
    """Wrap angles (rad) to the interval ``(-pi, pi]``."""
    return jnp.pi - jnp.mod(jnp.pi - angle, 2.0 * jnp.pi)


def disc_cone(relative_position: Array, combined_radius: Array) -> tuple[Array, Array]:
    """Unit left and right rays of the collision cone of a disc.

    Args:
      relative_position: ``p_j - p_i``, shape ``(..., 2)`` (m).
      combined_radius: ``R_c + r_j``, shape ``(...)`` (m).

    Returns:
      ``(left, right)``, each ``(..., 2)``: unit vectors at bearing ``phi +/- alpha`` with
      ``alpha = asin(R / max(dist, R))``. Overlapping discs give ``alpha = pi/2`` (the cone
      is the half-plane facing the neighbour); coincident centres face the +x axis.
    """
    distance = norm(relative_position)
    sin_half_angle = combined_radius / jnp.maximum(jnp.maximum(distance, combined_radius), _TINY)
    axis = safe_unit(relative_position)
    return rotate_by_sin(axis, sin_half_angle), rotate_by_sin(axis, -sin_half_angle)


def in_cone(velocity: Array, apex: Array, left: Array, right: Array) -> Array:
    """Paper eq. 6: ``(v - apex) x left >= 0  and  (v - apex) x right <= 0``.

    Exact for cones with half-angle up to pi/2. Boundaries count as inside. Returns bool.
    """
    offset = velocity - apex
    return (cross(offset, left) >= 0.0) & (cross(offset, right) <= 0.0)


def disc_collision_time(
    relative_position: Array, relative_velocity: Array, combined_radius: Array
) -> Array:
    """First time ``t >= 0`` with ``|p + v t| = R`` (s): when disc ``i`` moving at ``v``
    relative to disc ``j`` first touches it.

    Args:
      relative_position: ``p_i - p_j``, ``(..., 2)`` (m).
      relative_velocity: ``v_i - v_j``, ``(..., 2)`` (m/s).
      combined_radius: sum of the two radii, ``(...)`` (m).

    Returns:
      ``0`` when already overlapping, ``+inf`` when the ray misses or moves away.
    """
    pv = dot(relative_position, relative_velocity)
    vv = dot(relative_velocity, relative_velocity)
    gap = dot(relative_position, relative_position) - combined_radius * combined_radius
    discriminant = pv * pv - vv * gap
    moving = vv > _TINY_SQ
    hits = moving & (pv < 0.0) & (discriminant >= 0.0)
    # Smaller root written as gap / (-pv + sqrt(disc)): no cancellation, no 0/0.
    denominator = -pv + safe_sqrt(discriminant)
    t = gap / jnp.where(hits, denominator, 1.0)
    t = jnp.where(hits, jnp.maximum(t, 0.0), jnp.inf)
    return jnp.where(gap <= 0.0, 0.0, t)


def point_segment_distance(point: Array, start: Array, end: Array) -> Array:
    """Distance (m) from ``point`` to the segment ``[start, end]``; all ``(..., 2)``."""
    return norm(point - closest_point_on_segment(point, start, end))


def closest_point_on_segment(point: Array, start: Array, end: Array) -> Array:
    """Closest point of the segment to ``point``; zero-length segments give ``start``."""
    direction = end - start
    length_sq = dot(direction, direction)
    nonzero = length_sq > _TINY_SQ
    s = dot(point - start, direction) / jnp.where(nonzero, length_sq, 1.0)
    s = jnp.where(nonzero, jnp.clip(s, 0.0, 1.0), 0.0)
    return start + s[..., None] * direction


def segment_collision_time(
    position: Array, velocity: Array, start: Array, end: Array, radius: Array
) -> Array:
    """First time ``t >= 0`` (s) at which a disc of ``radius`` at ``position`` moving with
    ``velocity`` touches the static segment ``[start, end]``.

    The disc touches the segment when its centre enters the capsule (segment swept by a
    disc of ``radius``), so the answer is the earliest hit among the two end caps and the
    two flat sides. ``0`` when already in contact, ``+inf`` when it never touches.
    """
    cap_start = disc_collision_time(position - start, velocity, radius)
    cap_end = disc_collision_time(position - end, velocity, radius)

    direction = end - start
    length = norm(direction)
    tangent = safe_unit(direction)
    normal = perpendicular(tangent)
    offset = dot(position - start, normal)
    approach = dot(velocity, normal)
    # The side facing the disc is at signed offset sign(offset) * radius.
    side = jnp.where(offset >= 0.0, radius, -radius)
    towards = (offset * approach < 0.0) & (jnp.abs(approach) > _TINY)
    t_side = (side - offset) / jnp.where(towards, approach, 1.0)
    along = dot(position + t_side[..., None] * velocity - start, tangent)
    side_hit = towards & (t_side >= 0.0) & (along >= 0.0) & (along <= length) & (length > _TINY)
    t_side = jnp.where(side_hit, t_side, jnp.inf)

    t = jnp.minimum(jnp.minimum(cap_start, cap_end), t_side)
    touching = point_segment_distance(position, start, end) <= radius
    return jnp.where(touching, 0.0, t)


def clip_segment_to_disc(
    start: Array, end: Array, centre: Array, radius: Array
) -> tuple[Array, Array, Array]:
    """Part of the segment ``[start, end]`` inside the disc ``(centre, radius)``.

    Returns:
      ``(clipped_start, clipped_end, nonempty)``; where the segment misses the disc the
      clipped points equal the closest point and ``nonempty`` is False.
    """
    direction = end - start
    rel = start - centre
    aa = dot(direction, direction)
    bb = dot(rel, direction)
    cc = dot(rel, rel) - radius * radius
    nonzero = aa > _TINY_SQ
    safe_aa = jnp.where(nonzero, aa, 1.0)
    discriminant = bb * bb - aa * cc
    root = safe_sqrt(discriminant)
    s_lo = jnp.clip((-bb - root) / safe_aa, 0.0, 1.0)
    s_hi = jnp.clip((-bb + root) / safe_aa, 0.0, 1.0)
    # A zero-length segment is a point: inside iff the point is in the disc.
    s_lo = jnp.where(nonzero, s_lo, 0.0)
    s_hi = jnp.where(nonzero, s_hi, 0.0)
    nonempty = jnp.where(nonzero, (discriminant >= 0.0) & (s_lo < s_hi) | (cc <= 0.0), cc <= 0.0)
    clipped_start = start + s_lo[..., None] * direction
    clipped_end = start + s_hi[..., None] * direction
    return clipped_start, clipped_end, nonempty


def segment_cone(position: Array, start: Array, end: Array, radius: Array) -> tuple[Array, Array]:
    """Unit left and right rays of the velocity obstacle of a static segment.

    The rays point from ``position`` toward the two endpoints, the counter-clockwise one
    being left, each widened outward by ``asin(radius / distance_to_endpoint)`` (clamped
    at pi/2 inside the end cap). The apex is the origin of the velocity plane.
    """
    to_start = start - position
    to_end = end - position
    end_is_left = cross(to_start, to_end) > 0.0
    to_left = jnp.where(end_is_left[..., None], to_end, to_start)
    to_right = jnp.where(end_is_left[..., None], to_start, to_end)

    def widened(to_point: Array, sign: float) -> Array:
        distance = norm(to_point)
        sin_angle = radius / jnp.maximum(jnp.maximum(distance, radius), _TINY)
        # Fall back to the direction across the segment when standing on an endpoint.
        across = safe_unit(perpendicular(end - start))
        return rotate_by_sin(safe_unit(to_point, across), sign * sin_angle)

    return widened(to_left, 1.0), widened(to_right, -1.0)


def inverse_collision_time(collision_time: Array, offset: float | Array = 0.2) -> Array:
    """``r_e = 1 / (t_e + offset)``, exactly 0 for ``t_e = inf`` (no expected collision)."""
    finite = jnp.isfinite(collision_time)
    return jnp.where(finite, 1.0 / (jnp.where(finite, collision_time, 0.0) + offset), 0.0)
