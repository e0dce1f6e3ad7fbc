"""Geometry against independent references: dense sampling, brute-force time stepping
and plain numpy trigonometry (never the closed forms the module uses)."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rvojax import geometry as geo

# ---------------------------------------------------------------------------------------
# Jitted entry points, one compile per module (fixed shapes across examples). They run for
# microseconds: compiled without LLVM's optimisation passes (the same XLA graph, faster
# to compile).
# ---------------------------------------------------------------------------------------
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
_disc_cone = quick_jit(geo.disc_cone)
_segment_cone = quick_jit(geo.segment_cone)
_disc_time = quick_jit(geo.disc_collision_time)
_segment_time = quick_jit(geo.segment_collision_time)
_point_segment = quick_jit(geo.point_segment_distance)
_closest = quick_jit(geo.closest_point_on_segment)
_clip = quick_jit(geo.clip_segment_to_disc)
_wrap = quick_jit(geo.wrap_angle)


def disc_in_cone(velocity, apex, relative_position, combined_radius):
    left, right = geo.disc_cone(relative_position, combined_radius)
    return geo.in_cone(velocity, apex, left, right)


_disc_in_cone = quick_jit(disc_in_cone)


@quick_jit
def _segment_in_cone(velocity, position, start, end, radius):
    left, right = geo.segment_cone(position, start, end, radius)
    return geo.in_cone(velocity, jnp.zeros(2), left, right)


def f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


coord = st.floats(-4.0, 4.0, allow_nan=False, width=32)
point = st.tuples(coord, coord)


# ---------------------------------------------------------------------------------------
# Independent numpy references (float64).
# ---------------------------------------------------------------------------------------
def ref_segment_distance(points, a, b, samples=20001):
    """Distance of each point ``(K, 2)`` to the segment by dense sampling of the segment."""
    s = np.linspace(0.0, 1.0, samples)
    seg = a[None, :] + s[:, None] * (b - a)[None, :]
    points = np.atleast_2d(points)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        out[i] = np.min(np.hypot(*(seg - p).T))
    return out


def ref_capsule_distance(trajectory, a, b):
    """Exact distance from each trajectory point to segment ``[a, b]`` (float64)."""
    d = b - a
    ll = float(d @ d)
    if ll == 0.0:
        return np.hypot(*(trajectory - a).T)
    s = np.clip((trajectory - a) @ d / ll, 0.0, 1.0)
    return np.hypot(*(trajectory - (a + s[:, None] * d)).T)


def ref_first_contact(distance_fn, p, v, horizon, dt=1e-4):
    """First stepped time with ``distance_fn(p + v t) <= 0``, or inf (brute force)."""
    t = np.arange(0.0, horizon, dt)
    traj = p[None, :] + t[:, None] * v[None, :]
    hit = np.nonzero(distance_fn(traj) <= 0.0)[0]
    return t[hit[0]] if hit.size else math.inf, distance_fn(traj)


def ray_min_distance(directions, target, reach, steps=2000):
    """Min over ``t in [0, reach]`` of ``|t * u_hat - target|`` by fine stepping, ``(K,)``."""
    u = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    t = np.linspace(0.0, reach, steps)
    dx = t[None, :] * u[:, None, 0] - target[0]
    dy = t[None, :] * u[:, None, 1] - target[1]
    return np.sqrt(np.min(dx * dx + dy * dy, axis=1))


def unit_at(angle):
    return np.stack([np.cos(angle), np.sin(angle)], -1)


def angle_diff(a, b):
    """``a - b`` wrapped to (-pi, pi] in float64."""
    return (a - b + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------------------------------
# Small helpers.
# ---------------------------------------------------------------------------------------
def test_cross_dot_perpendicular_norm_unit():
    a, b = f32([[1.0, 2.0], [3.0, -1.0]]), f32([[4.0, -5.0], [0.5, 2.0]])
    np.testing.assert_allclose(geo.cross(a, b), [1 * -5 - 2 * 4, 3 * 2 - (-1) * 0.5])
    np.testing.assert_allclose(geo.dot(a, b), [4 - 10, 1.5 - 2])
    np.testing.assert_allclose(geo.perpendicular(f32([1.0, 0.0])), [0.0, 1.0])
    np.testing.assert_allclose(geo.norm(f32([[3.0, 4.0], [0.0, 0.0]])), [5.0, 0.0])
    np.testing.assert_allclose(geo.safe_unit(f32([[0.0, -2.0], [0.0, 0.0]])), [[0, -1], [1, 0]])
    fallback = f32([0.0, 1.0])
    np.testing.assert_allclose(geo.safe_unit(f32([0.0, 0.0]), fallback), [0.0, 1.0])
    np.testing.assert_allclose(geo.safe_sqrt(f32([4.0, 0.0, -1.0])), [2.0, 0.0, 0.0])


def test_rotate_by_sin_matches_trig():
    angles = np.linspace(-np.pi, np.pi, 13)
    rot = np.linspace(-1.2, 1.2, 7)
    a, r = np.meshgrid(angles, rot, indexing="ij")
    got = geo.rotate_by_sin(f32(unit_at(a)), f32(np.sin(r)))
    np.testing.assert_allclose(got, unit_at(a + r), atol=1e-6)


# ---------------------------------------------------------------------------------------
# wrap_angle and inverse_collision_time.
# ---------------------------------------------------------------------------------------
@given(st.lists(st.floats(-60.0, 60.0, allow_nan=False, width=32), min_size=32, max_size=32))
def test_wrap_angle_range_and_congruence(angles):
    x = np.asarray(angles, np.float32)
    w = np.asarray(_wrap(f32(x)), np.float64)
    assert np.all(w <= np.float32(np.pi)) and np.all(w > -np.float32(np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(x.astype(np.float64)), atol=2e-5)
    np.testing.assert_allclose(np.sin(w), np.sin(x.astype(np.float64)), atol=2e-5)


def test_wrap_angle_boundaries():
    x = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 2 * np.pi, 1.0, -1.0], np.float32)
    w = np.asarray(geo.wrap_angle(f32(x)))
    np.testing.assert_allclose(w[:4], np.pi, atol=1e-6)  # -pi maps to +pi: interval (-pi, pi]
    np.testing.assert_allclose(w[4:], [0.0, 0.0, 1.0, -1.0], atol=1e-6)
    # Values just above -pi stay (they are inside the range).
    just_above = np.nextafter(np.float32(-np.pi), np.float32(0.0))
    assert -np.pi < float(geo.wrap_angle(f32(just_above))) < -3.14


def test_inverse_collision_time():
    t = f32([np.inf, 0.0, 0.8, 4.8])
    np.testing.assert_allclose(geo.inverse_collision_time(t), [0.0, 5.0, 1.0, 0.2], rtol=1e-6)
    np.testing.assert_allclose(geo.inverse_collision_time(t, 0.5), [0.0, 2.0, 1 / 1.3, 1 / 5.3])
    assert np.all(np.isfinite(geo.inverse_collision_time(f32([np.inf, -np.inf]))))


# ---------------------------------------------------------------------------------------
# disc_cone / in_cone.
# ---------------------------------------------------------------------------------------
@given(point, st.floats(0.05, 1.0))
def test_disc_cone_matches_trig(rel, radius):
    # The float64 reference sees the same (float32-rounded) inputs as the kernel.
    rel = np.asarray(rel, np.float32).astype(np.float64)
    radius = float(np.float32(radius))
    dist = np.hypot(*rel)
    left, right = (np.asarray(x, np.float64) for x in _disc_cone(f32(rel), f32(radius)))
    np.testing.assert_allclose(np.linalg.norm(left), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(right), 1.0, atol=1e-5)
    if dist < 1e-3:
        return  # coincident centres: tested separately
    phi = math.atan2(rel[1], rel[0])
    ratio = radius / max(dist, radius)
    alpha = math.asin(ratio)
    # asin is ill-conditioned at 1 (touching discs): a float32 rounding of the ratio
    # there moves the half-angle by ~sqrt(2 * 1.2e-7) = 5e-4.
    atol = 2e-4 if ratio < 1 - 1e-4 else 1e-3
    np.testing.assert_allclose(left, unit_at(phi + alpha), atol=atol)
    np.testing.assert_allclose(right, unit_at(phi - alpha), atol=atol)
    # Left is counter-clockwise of right (or the half-plane's two opposite rays).
    assert right[0] * left[1] - right[1] * left[0] >= -1e-6


def test_disc_cone_coincident_and_overlapping():
    left, right = geo.disc_cone(f32([0.0, 0.0]), f32(0.5))
    np.testing.assert_allclose(left, [0.0, 1.0], atol=1e-6)  # faces +x, half-angle pi/2
    np.testing.assert_allclose(right, [0.0, -1.0], atol=1e-6)
    left, right = geo.disc_cone(f32([0.0, 0.3]), f32(0.5))  # overlapping: half-plane
    np.testing.assert_allclose(left, [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(right, [1.0, 0.0], atol=1e-6)


_GRID = np.stack(np.meshgrid(np.linspace(-3, 3, 41), np.linspace(-3, 3, 41)), -1).reshape(-1, 2)


@settings(max_examples=25)
@given(
    st.floats(0.6, 3.5),
    st.floats(-np.pi, np.pi),
    st.floats(0.2, 0.6),
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
)
def test_in_cone_matches_brute_force_ray(dist, bearing, radius, apex):
    """``v`` is in the cone iff the ray from the apex along ``v - apex`` (relative motion)
    passes within the combined radius of the neighbour: fine stepping over the ray."""
    radius = min(radius, 0.95 * dist)
    rel = dist * unit_at(bearing)
    apex = np.asarray(apex)
    offset = _GRID - apex
    keep = np.linalg.norm(offset, axis=-1) > 1e-3
    min_dist = ray_min_distance(offset[keep], rel, dist + radius, steps=2000)
    expected = min_dist <= radius
    # Skip samples within the stepping resolution of the cone boundary.
    clear = np.abs(min_dist - radius) > 4e-3
    got = np.asarray(_disc_in_cone(f32(_GRID), f32(apex), f32(rel), f32(radius)))[keep]
    assert clear.sum() > 0.9 * clear.size
    np.testing.assert_array_equal(got[clear], expected[clear])
    assert expected[clear].any()  # the cone is not empty on this grid


def test_in_cone_overlapping_is_half_plane():
    rel = np.array([0.1, 0.2])
    got = np.asarray(_disc_in_cone(f32(_GRID), f32([0.0, 0.0]), f32(rel), f32(0.5)))
    facing = _GRID @ rel
    clear = np.abs(facing) > 1e-3
    np.testing.assert_array_equal(got[clear], facing[clear] > 0)


def test_in_cone_boundary_counts_as_inside():
    left, right = f32([0.0, 1.0]), f32([1.0, 0.0])  # quarter plane x >= 0, y >= 0
    v = f32([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [-0.1, 1.0], [1.0, -0.1], [0.0, 0.0]])
    np.testing.assert_array_equal(
        geo.in_cone(v, f32([0.0, 0.0]), left, right), [True, True, True, False, False, True]
    )


# ---------------------------------------------------------------------------------------
# disc_collision_time vs fine stepping of two discs.
# ---------------------------------------------------------------------------------------
def ref_disc_time(p, v, radius, horizon):
    dist_fn = lambda traj: np.hypot(*traj.T) - radius
    return ref_first_contact(dist_fn, p, v, horizon)


@settings(max_examples=40)
@given(point, st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)), st.floats(0.1, 1.0))
def test_disc_collision_time_matches_stepping(p, v, radius):
    p, v = np.asarray(p, np.float64), np.asarray(v, np.float64)
    got = float(_disc_time(f32(p), f32(v), f32(radius)))
    speed = np.linalg.norm(v)
    if np.hypot(*p) <= radius:
        assert got == 0.0
        return
    if speed < 1e-3:
        assert got == math.inf
        return
    horizon = (np.hypot(*p) + radius) / speed + 0.5
    expected, distance = ref_disc_time(p, v, radius, horizon)
    if abs(distance.min()) < 1e-2:
        return  # grazing: the stepped reference cannot resolve contact
    if expected == math.inf:
        assert got == math.inf
    else:
        assert got == pytest.approx(expected, abs=2e-4 + 1e-5 * expected)


@pytest.mark.parametrize(
    ("p", "v", "radius", "expected"),
    [
        ([2.0, 0.0], [-1.0, 0.0], 0.5, 1.5),  # head on
        ([0.2, 0.1], [1.0, 0.0], 0.5, 0.0),  # overlapping, moving away -> 0
        ([0.3, 0.4], [0.0, 0.0], 0.5, 0.0),  # exactly touching, still
        ([2.0, 0.0], [1.0, 0.0], 0.5, math.inf),  # moving away
        ([2.0, 1.0], [-1.0, 0.0], 0.5, math.inf),  # passes by, misses
        ([2.0, 0.0], [0.0, 0.0], 0.5, math.inf),  # zero relative velocity
        ([3.0, 0.4], [-2.0, 0.0], 0.5, (3.0 - 0.3) / 2.0),  # off-centre hit
    ],
)
def test_disc_collision_time_cases(p, v, radius, expected):
    got = float(geo.disc_collision_time(f32(p), f32(v), f32(radius)))
    if math.isinf(expected):
        assert got == math.inf
        return
    ref, _ = ref_disc_time(np.asarray(p, float), np.asarray(v, float), radius, 5.0)
    assert got == pytest.approx(expected, abs=1e-5)
    assert got == pytest.approx(ref, abs=2e-4)


# ---------------------------------------------------------------------------------------
# Segment distance, closest point, capsule collision time, clipping, segment cone.
# ---------------------------------------------------------------------------------------
@settings(max_examples=30)
@given(point, point, point)
def test_point_segment_distance_matches_dense_sampling(p, a, b):
    p, a, b = (np.asarray(x, np.float64) for x in (p, a, b))
    expected = ref_segment_distance(p, a, b)[0]
    got = float(_point_segment(f32(p), f32(a), f32(b)))
    length = np.hypot(*(b - a))
    assert got == pytest.approx(expected, abs=2e-5 + length * 1e-4)
    closest = np.asarray(_closest(f32(p), f32(a), f32(b)), np.float64)
    # The closest point lies on the segment and realises the distance.
    assert ref_segment_distance(closest, a, b)[0] < 1e-3 + length * 1e-4
    assert np.hypot(*(closest - p)) == pytest.approx(expected, abs=1e-4 + length * 1e-4)


def test_point_segment_distance_zero_length_and_on_segment():
    a = f32([1.0, 1.0])
    assert float(geo.point_segment_distance(f32([4.0, 5.0]), a, a)) == pytest.approx(5.0)
    np.testing.assert_allclose(geo.closest_point_on_segment(f32([4.0, 5.0]), a, a), a)
    assert float(geo.point_segment_distance(f32([0.5, 0.0]), f32([0, 0]), f32([1, 0]))) == 0.0


def ref_segment_time(p, v, a, b, radius, horizon):
    return ref_first_contact(lambda traj: ref_capsule_distance(traj, a, b) - radius, p, v, horizon)


@settings(max_examples=40)
@given(
    point,
    st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)),
    point,
    point,
    st.floats(0.1, 0.6),
    st.booleans(),
)
def test_segment_collision_time_matches_stepping(p, v, a, b, radius, zero_length):
    p, v, a, b = (np.asarray(x, np.float64) for x in (p, v, a, b))
    if zero_length:
        b = a.copy()
    got = float(_segment_time(f32(p), f32(v), f32(a), f32(b), f32(radius)))
    if ref_capsule_distance(p[None], a, b)[0] <= radius:
        assert got == 0.0
        return
    speed = np.linalg.norm(v)
    if speed < 1e-3:
        assert got == math.inf
        return
    horizon = (np.hypot(*(p - a)) + np.hypot(*(b - a)) + radius) / speed + 0.5
    expected, distance = ref_segment_time(p, v, a, b, radius, horizon)
    if abs(distance.min()) < 1e-2:
        return  # grazing
    if expected == math.inf:
        assert got == math.inf
    else:
        assert got == pytest.approx(expected, abs=2e-4 + 1e-5 * expected)


@pytest.mark.parametrize(
    ("p", "v", "a", "b", "expected"),
    [
        ([0.0, 2.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0], 1.7),  # flat side
        ([3.0, 0.0], [-1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], 1.7),  # end cap along the axis
        ([1.2, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0], 1.0 - math.sqrt(0.09 - 0.04)),  # cap
        ([0.0, 2.0], [0.0, -1.0], [0.0, 0.0], [0.0, 0.0], 1.7),  # zero-length segment
        ([0.0, 0.25], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0], 0.0),  # already touching
        ([0.0, 2.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0], math.inf),  # moving away
        ([0.0, 2.0], [1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], math.inf),  # parallel, misses
        ([2.0, 2.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0], math.inf),  # passes beyond the end
        ([0.0, 2.0], [0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], math.inf),  # standing still
    ],
)
def test_segment_collision_time_cases(p, v, a, b, expected):
    got = float(geo.segment_collision_time(f32(p), f32(v), f32(a), f32(b), f32(0.3)))
    if math.isinf(expected):
        assert got == math.inf
        return
    assert got == pytest.approx(expected, abs=1e-5)
    ref, _ = ref_segment_time(*(np.asarray(x, float) for x in (p, v, a, b)), 0.3, 4.0)
    assert got == pytest.approx(ref, abs=2e-4)


@settings(max_examples=30)
@given(point, point, point, st.floats(0.3, 4.0))
def test_clip_segment_to_disc_matches_dense_sampling(a, b, c, radius):
    a, b, c = (np.asarray(x, np.float64) for x in (a, b, c))
    samples = 20001
    s = np.linspace(0.0, 1.0, samples)
    seg = a[None] + s[:, None] * (b - a)[None]
    gap = np.hypot(*(seg - c).T) - radius
    inside = np.nonzero(gap <= 0.0)[0]
    cs, ce, nonempty = _clip(f32(a), f32(b), f32(c), f32(radius))
    length = np.hypot(*(b - a))
    if abs(gap.min()) < 1e-3 or (inside.size and inside.size * length / samples < 1e-3):
        return  # tangent or a vanishing chord
    if length < 1e-5:
        assert bool(nonempty) == (np.hypot(*(a - c)) <= radius)
        np.testing.assert_allclose(cs, a, atol=1e-6)
        return
    assert bool(nonempty) == bool(inside.size)
    if inside.size:
        tol = 2e-4 + 2 * length / samples
        np.testing.assert_allclose(np.asarray(cs), seg[inside[0]], atol=tol)
        np.testing.assert_allclose(np.asarray(ce), seg[inside[-1]], atol=tol)


def test_clip_segment_cases():
    cs, ce, ok = geo.clip_segment_to_disc(f32([-10.0, 0.0]), f32([10.0, 0.0]), f32([0, 0]), 4.0)
    np.testing.assert_allclose(cs, [-4.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(ce, [4.0, 0.0], atol=1e-5)
    assert bool(ok)
    _, _, ok = geo.clip_segment_to_disc(f32([-10.0, 5.0]), f32([10.0, 5.0]), f32([0, 0]), 4.0)
    assert not bool(ok)
    _, _, ok = geo.clip_segment_to_disc(f32([5.0, 0.0]), f32([9.0, 0.0]), f32([0, 0]), 4.0)
    assert not bool(ok)  # on the line through the disc, but entirely outside it
    cs, ce, ok = geo.clip_segment_to_disc(f32([1.0, 1.0]), f32([2.0, 1.0]), f32([0, 0]), 4.0)
    np.testing.assert_allclose(np.stack([cs, ce]), [[1.0, 1.0], [2.0, 1.0]], atol=1e-6)
    assert bool(ok)


def ref_segment_cone(p, a, b, radius):
    """Left/right rays from numpy trig: the CCW endpoint is left; each ray widened outward
    by ``asin(radius / distance)`` (docs/method.md section 3)."""
    ang_a, ang_b = (math.atan2(*(q - p)[::-1]) for q in (a, b))
    b_is_left = angle_diff(ang_b, ang_a) > 0
    (ang_l, q_l), (ang_r, q_r) = ((ang_b, b), (ang_a, a)) if b_is_left else ((ang_a, a), (ang_b, b))
    wide = lambda q: math.asin(min(radius / np.hypot(*(q - p)), 1.0))
    return unit_at(ang_l + wide(q_l)), unit_at(ang_r - wide(q_r))


@given(point, point, point, st.floats(0.1, 0.5))
def test_segment_cone_matches_trig(p, a, b, radius):
    p, a, b = (np.asarray(x, np.float64) for x in (p, a, b))
    da, db = np.hypot(*(a - p)), np.hypot(*(b - p))
    left, right = (
        np.asarray(x, np.float64) for x in _segment_cone(f32(p), f32(a), f32(b), f32(radius))
    )
    np.testing.assert_allclose(np.linalg.norm(left), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(right), 1.0, atol=1e-5)
    ang_a, ang_b = math.atan2(*(a - p)[::-1]), math.atan2(*(b - p)[::-1])
    if min(da, db) < 1e-2 or abs(abs(angle_diff(ang_a, ang_b)) - np.pi) < 1e-2:
        return  # on an endpoint or collinear between the endpoints
    if abs(angle_diff(ang_a, ang_b)) < 1e-3 or min(da, db) < radius * 1.01:
        return  # collinear beyond an end (left/right ambiguous) or inside an end cap
    ref_left, ref_right = ref_segment_cone(p, a, b, radius)
    np.testing.assert_allclose(left, ref_left, atol=3e-4)
    np.testing.assert_allclose(right, ref_right, atol=3e-4)


def test_segment_cone_contains_directions_toward_the_segment():
    """Every direction aimed at a point of the segment is inside the cone, and directions
    beyond the widened endpoints are not (sampled, independent of the module)."""
    p = np.array([0.3, -1.5])
    a, b = np.array([-1.0, 0.0]), np.array([2.0, 0.5])
    targets = a[None] + np.linspace(0, 1, 101)[:, None] * (b - a)[None]
    got = np.asarray(_segment_in_cone(f32(targets - p), f32(p), f32(a), f32(b), f32(0.3)))
    assert got.all()
    ang = np.arctan2(*(targets - p).T[::-1])
    outside = np.concatenate(
        [ang.max() + np.linspace(0.5, 1.5, 5), ang.min() - np.linspace(0.5, 1.5, 5)]
    )
    got = np.asarray(_segment_in_cone(f32(unit_at(outside)), f32(p), f32(a), f32(b), f32(0.3)))
    assert not got.any()


# ---------------------------------------------------------------------------------------
# Batching and gradient safety at degenerate inputs.
# ---------------------------------------------------------------------------------------
def test_functions_broadcast_over_leading_axes():
    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, (3, 4, 2)).astype(np.float32)
    v = rng.uniform(-1, 1, (3, 4, 2)).astype(np.float32)
    r = np.full((3, 4), 0.5, np.float32)
    batched = np.asarray(_disc_time(f32(p), f32(v), f32(r)))
    assert batched.shape == (3, 4)
    single = [
        [float(_disc_time(f32(p[i, j]), f32(v[i, j]), f32(0.5))) for j in range(4)]
        for i in range(3)
    ]
    np.testing.assert_allclose(batched, single, rtol=1e-6)
    left, right = _disc_cone(f32(p), f32(r))
    assert left.shape == right.shape == (3, 4, 2)


def _finite_sum(x):
    return jnp.sum(jnp.where(jnp.isfinite(x), x, 0.0))


def _all_finite(tree):
    return all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(tree))


_ZERO = f32([0.0, 0.0])
_DEGENERATE_DISC = [
    (f32([0.0, 0.0]), f32([0.0, 0.0]), f32(0.5)),  # coincident, still
    (f32([0.0, 0.0]), f32([1.0, 0.0]), f32(0.5)),  # coincident, moving
    (f32([0.1, 0.2]), f32([0.0, 0.0]), f32(0.5)),  # overlapping, still
    (f32([0.3, 0.4]), f32([-1.0, 0.0]), f32(0.5)),  # exactly touching
    (f32([2.0, 0.0]), f32([0.0, 0.0]), f32(0.5)),  # zero velocity
    (f32([2.0, 0.5]), f32([-1.0, 0.0]), f32(0.5)),  # exactly tangent ray
]


@quick_jit
def _disc_grads(p, v, r):
    """The three gradients of the disc test, one compiled program for every case."""
    return (
        jax.grad(lambda *a: _finite_sum(geo.disc_collision_time(*a)), argnums=(0, 1, 2))(p, v, r),
        jax.grad(lambda p, r: jnp.sum(jnp.stack(geo.disc_cone(p, r))), argnums=(0, 1))(p, r),
        jax.grad(lambda v, p, r: jnp.sum(disc_in_cone(v, _ZERO, p, r) * v), argnums=(0, 1, 2))(
            v, p, r
        ),
    )


@pytest.mark.parametrize("args", _DEGENERATE_DISC)
def test_disc_gradients_finite(args):
    for g in _disc_grads(*args):
        assert _all_finite(g)


_DEGENERATE_SEGMENT = [
    (f32([0.0, 0.0]), f32([0.0, 0.0]), f32([0.0, 0.0]), f32([0.0, 0.0])),  # all coincident
    (f32([1.0, 1.0]), f32([0.0, 0.0]), f32([0.0, 0.0]), f32([0.0, 0.0])),  # zero length, still
    (f32([1.0, 1.0]), f32([-1.0, -1.0]), f32([0.0, 0.0]), f32([0.0, 0.0])),  # zero length
    (f32([0.5, 0.0]), f32([1.0, 0.0]), f32([0.0, 0.0]), f32([1.0, 0.0])),  # on the segment
    (f32([0.0, 0.0]), f32([0.0, 1.0]), f32([0.0, 0.0]), f32([1.0, 0.0])),  # on an endpoint
    (f32([2.0, 0.0]), f32([-1.0, 0.0]), f32([0.0, 0.0]), f32([1.0, 0.0])),  # collinear
    (f32([0.5, 0.3]), f32([0.0, -1.0]), f32([0.0, 0.0]), f32([1.0, 0.0])),  # touching side
]


@quick_jit
def _segment_grads(p, v, a, b, r):
    """The segment test's gradients and its cone, one compiled program for every case."""
    return (
        jax.grad(lambda *x: _finite_sum(geo.segment_collision_time(*x)), argnums=(0, 1, 2, 3, 4))(
            p, v, a, b, r
        ),
        jax.grad(lambda *x: geo.point_segment_distance(*x), argnums=(0, 1, 2))(p, a, b),
        jax.grad(lambda *x: jnp.sum(jnp.stack(geo.segment_cone(*x))), argnums=(0, 1, 2, 3))(
            p, a, b, r
        ),
        jax.grad(
            lambda *x: jnp.sum(jnp.stack(geo.clip_segment_to_disc(*x)[:2])), argnums=(0, 1, 2, 3)
        )(a, b, p, r),
        geo.segment_cone(p, a, b, r),
    )


@pytest.mark.parametrize("args", _DEGENERATE_SEGMENT)
def test_segment_gradients_finite(args):
    p, v, a, b = args
    for g in _segment_grads(p, v, a, b, f32(0.3)):
        assert _all_finite(g)


def test_norm_unit_wrap_gradients_finite_at_zero():
    @quick_jit
    def grads(zero, inf, pi):  # one program
        return (
            jax.grad(geo.norm)(zero),
            jax.grad(lambda x: jnp.sum(geo.safe_unit(x)))(zero),
            jax.grad(lambda t: _finite_sum(geo.inverse_collision_time(t)))(inf),
            jax.grad(geo.wrap_angle)(pi),
        )

    norm, unit, inverse, wrap = grads(_ZERO, f32(np.inf), f32(np.pi))
    assert _all_finite(norm) and _all_finite(unit) and _all_finite(inverse)
    assert float(wrap) == pytest.approx(1.0)
