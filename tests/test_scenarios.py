"""Scenario generators: geometry of each layout, spacing guarantees, padding and the
ConfigError checks on infeasible settings."""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest

from rvojax import (
    CircleScenario,
    ConfigError,
    CorridorScenario,
    LayoutScenario,
    MixtureScenario,
    RandomScenario,
    make_scenario,
)
from rvojax.scenarios import Layout, make_layout, scenario_names

# These programs run for milliseconds: compile them without LLVM's optimisation passes
# (the same XLA graph, about half the compile time).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def np_layout(layout: Layout) -> Layout:
    return jax.tree.map(np.asarray, layout)


def pairwise(points):
    points = np.asarray(points, np.float64)
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return d[np.triu_indices(len(points), 1)]


def batch(scenario, count, seed=0):
    keys = jax.random.split(jax.random.key(seed), count)
    return np_layout(quick_jit(jax.vmap(scenario))(keys))


# ---------------------------------------------------------------------------------------
# Circle
# ---------------------------------------------------------------------------------------
def test_circle_layout():
    n = 6
    lay = np_layout(CircleScenario(num_robots=n)(jax.random.key(3)))
    assert lay.start.shape == (n, 2) and lay.goal.shape == (n, 2)
    np.testing.assert_allclose(np.linalg.norm(lay.start, axis=1), 4.0, atol=1e-5)
    np.testing.assert_allclose(lay.goal, -lay.start, atol=1e-6)  # antipodal goals
    angles = np.sort(np.mod(np.arctan2(lay.start[:, 1], lay.start[:, 0]), 2 * np.pi))
    np.testing.assert_allclose(
        np.diff(np.append(angles, angles[0] + 2 * np.pi)), 2 * np.pi / n, atol=1e-5
    )  # even spacing
    assert np.all(lay.heading >= -np.pi) and np.all(lay.heading <= np.pi)
    assert np.all(lay.active) and np.allclose(lay.radius, 0.2)
    assert lay.segment.shape == (0, 2, 2) and lay.disc_position.shape == (0, 2)


def test_circle_headings_random_positions_fixed():
    lays = batch(CircleScenario(num_robots=5), 8)
    np.testing.assert_allclose(
        lays.start, np.broadcast_to(lays.start[0], lays.start.shape), atol=1e-6
    )  # the authors never re-randomise starts
    assert np.std(lays.heading[:, 0]) > 0.3  # headings differ between keys
    assert np.all(np.abs(lays.heading) <= np.pi)


def test_circle_random_rotation_keeps_the_ring():
    lays = batch(CircleScenario(num_robots=5, random_rotation=True), 8)
    assert np.ptp(lays.start[:, 0, 0]) > 0.5  # the starts move between draws
    np.testing.assert_allclose(np.linalg.norm(lays.start, axis=-1), 4.0, atol=1e-5)
    np.testing.assert_allclose(lays.goal, -lays.start, atol=1e-6)
    for start in lays.start:
        np.testing.assert_allclose(
            pairwise(start).min(), 2 * 4.0 * math.sin(math.pi / 5), atol=1e-4
        )


def test_circle_jitter_bounds():
    lays = batch(CircleScenario(num_robots=4, position_jitter=0.1), 8)
    ring = np.asarray(CircleScenario(num_robots=4)(jax.random.key(0)).start)
    assert np.all(np.abs(lays.start - ring) <= 0.1 + 1e-6)
    assert np.all(np.abs(lays.goal + ring) <= 0.1 + 1e-6)
    assert np.abs(lays.start - ring).max() > 0.01


def test_circle_overlap_raises():
    # 2 * 1.0 * sin(pi / 20) = 0.313 < 0.4
    with pytest.raises(ConfigError, match=r"CircleScenario.*overlap"):
        CircleScenario(num_robots=20, radius=1.0)
    with pytest.raises(ConfigError, match=r"CircleScenario.*jitter"):
        CircleScenario(num_robots=20, radius=4.0, position_jitter=0.5)
    with pytest.raises(ConfigError, match=r"CircleScenario\.radius"):
        CircleScenario(radius=0.0)
    with pytest.raises(ConfigError, match=r"CircleScenario\.num_robots"):
        CircleScenario(num_robots=0)
    CircleScenario(num_robots=20, radius=4.0)  # the paper's largest circle is fine


# ---------------------------------------------------------------------------------------
# Random
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("num_robots", [6, 20])
def test_random_spacing_and_bounds(num_robots):
    scen = RandomScenario(num_robots=num_robots)
    lays = batch(scen, 48, seed=num_robots)
    for start, goal in zip(lays.start, lays.goal, strict=True):
        points = np.concatenate([start, goal])
        assert pairwise(points).min() >= 1.0 - 1e-5
        assert np.all(np.abs(points) <= 5.0)
    assert np.all(np.abs(lays.heading) <= np.pi)
    # Different keys give different draws.
    flat = lays.start.reshape(len(lays.start), -1)
    assert len({tuple(np.round(row, 4)) for row in flat}) == len(flat)
    # The draw spreads over the square, not one corner.
    assert lays.start[..., 0].min() < -3.5 and lays.start[..., 0].max() > 3.5


def test_random_sample_points_dense_setting():
    """A crowded square (capacity 16 points on the lattice for 12 needed) still keeps the
    spacing, via rejection or the lattice fallback."""
    scen = RandomScenario(num_robots=6, size=3.0, min_distance=1.0, candidates=2)
    keys = jax.random.split(jax.random.key(1), 32)
    points = np.asarray(quick_jit(jax.vmap(scen.sample_points))(keys))
    assert points.shape == (32, 12, 2)
    for p in points:
        assert pairwise(p).min() >= 1.0 - 1e-5
        assert np.all(np.abs(p) <= 1.5 + 1e-6)


@pytest.mark.parametrize(
    ("size", "min_distance", "num_robots"), [(10.0, 1.0, 60), (3.0, 1.0, 8), (2.5, 0.7, 4)]
)
def test_random_lattice_fallback_spacing(size, min_distance, num_robots):
    scen = RandomScenario(num_robots=num_robots, size=size, min_distance=min_distance)
    keys = jax.vmap(jax.random.key)(np.arange(8))
    for points in np.asarray(quick_jit(jax.vmap(scen._lattice_points))(keys)):
        assert points.shape == (2 * num_robots, 2)
        assert pairwise(points).min() >= min_distance - 1e-5
        assert np.all(np.abs(points) <= 0.5 * size + 1e-6)


def test_random_infeasible_raises():
    with pytest.raises(ConfigError, match=r"RandomScenario.*num_robots <= 60"):
        RandomScenario(num_robots=61)  # 122 points > 11 x 11 lattice
    with pytest.raises(ConfigError, match=r"RandomScenario\.min_distance"):
        RandomScenario(min_distance=0.3)  # below twice the body radius
    with pytest.raises(ConfigError, match=r"RandomScenario\.candidates"):
        RandomScenario(candidates=0)
    RandomScenario(num_robots=60)


# ---------------------------------------------------------------------------------------
# Corridor
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("num_robots", [1, 5, 8])
def test_corridor_layout(num_robots):
    scen = CorridorScenario(num_robots=num_robots)
    lay = np_layout(scen(jax.random.key(0)))
    assert lay.segment.shape == (2, 2, 2) and np.all(lay.segment_mask)
    walls_y = np.sort(lay.segment[:, :, 1].mean(axis=1))
    np.testing.assert_allclose(walls_y, [-2.0, 2.0])
    np.testing.assert_allclose(np.sort(lay.segment[:, :, 0], axis=1), [[-6, 6], [-6, 6]])
    np.testing.assert_allclose(lay.goal, lay.start * np.array([-1.0, 1.0]))  # mirror
    assert np.all(np.abs(lay.start[:, 0]) < 6.0 - 0.5 + 1e-6)  # inside, clear of the ends
    assert np.all(np.abs(np.abs(lay.start[:, 1]) - 2.0) >= 0.5 - 1e-6)  # clear of the walls
    assert np.all(np.abs(lay.start[:, 1]) < 2.0)
    if num_robots > 1:
        assert pairwise(lay.start).min() > 0.4
    left = lay.start[:, 0] < 0
    assert left.sum() == math.ceil(num_robots / 2)
    np.testing.assert_allclose(lay.heading[left], 0.0)
    np.testing.assert_allclose(np.abs(lay.heading[~left]), np.pi, atol=1e-6)


def test_corridor_infeasible_raises():
    with pytest.raises(ConfigError, match=r"CorridorScenario.*ranks"):
        CorridorScenario(num_robots=40)
    with pytest.raises(ConfigError, match=r"CorridorScenario\.spacing"):
        CorridorScenario(spacing=0.3)
    with pytest.raises(ConfigError, match=r"CorridorScenario\.wall_clearance"):
        CorridorScenario(wall_clearance=0.1)
    with pytest.raises(ConfigError, match=r"CorridorScenario.*width"):
        CorridorScenario(width=0.5)
    with pytest.raises(ConfigError, match=r"CorridorScenario\.row_offset"):
        CorridorScenario(row_offset=0.1)  # the two front ranks would overlap at the centre


# ---------------------------------------------------------------------------------------
# Layout, mixture, slots
# ---------------------------------------------------------------------------------------
def test_layout_scenario_round_trip():
    start = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    goal = np.array([[3.0, 0.0], [1.0, 3.0], [-2.0, 2.0]])
    heading = np.array([0.1, -0.2, 3.0])
    segments = np.array([[[-1.0, -1.0], [1.0, -1.0]]])
    discs = np.array([[2.0, 2.0, 0.3], [-2.0, -2.0, 0.5]])
    scen = LayoutScenario(
        start, goal, radius=[0.2, 0.25, 0.3], heading=heading, segments=segments, discs=discs
    )
    assert (scen.num_slots, scen.num_segments, scen.num_discs) == (3, 1, 2)
    lay = np_layout(scen(jax.random.key(0)))
    np.testing.assert_allclose(lay.start, start)
    np.testing.assert_allclose(lay.goal, goal)
    np.testing.assert_allclose(lay.heading, heading, rtol=1e-6)
    np.testing.assert_allclose(lay.radius, [0.2, 0.25, 0.3])
    np.testing.assert_allclose(lay.segment, segments)
    np.testing.assert_allclose(lay.disc_position, discs[:, :2])
    np.testing.assert_allclose(lay.disc_radius, discs[:, 2])
    assert lay.active.all() and lay.segment_mask.all() and lay.disc_mask.all()
    # Without headings: random, but the positions are fixed.
    free = LayoutScenario(start, goal)
    h0, h1 = (np.asarray(free(jax.random.key(k)).heading) for k in (0, 1))
    assert not np.allclose(h0, h1)


def test_layout_scenario_errors():
    start = np.array([[0.0, 0.0], [0.3, 0.0]])
    with pytest.raises(ConfigError, match=r"LayoutScenario: robots 0 and 1 overlap"):
        LayoutScenario(start, start)
    with pytest.raises(ConfigError, match=r"LayoutScenario\.goal"):
        LayoutScenario(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros((3, 2)))
    with pytest.raises(ConfigError, match=r"LayoutScenario\.start"):
        LayoutScenario(np.zeros(2), np.zeros(2))
    with pytest.raises(ConfigError, match=r"LayoutScenario\.radius"):
        LayoutScenario([[0, 0]], [[1, 1]], radius=-0.1)
    with pytest.raises(ConfigError, match=r"LayoutScenario\.heading"):
        LayoutScenario([[0, 0]], [[1, 1]], heading=[0.0, 1.0])
    with pytest.raises(ConfigError, match=r"LayoutScenario\.discs"):
        LayoutScenario([[0, 0]], [[1, 1]], discs=[[3.0, 3.0, 0.0]])
    with pytest.raises(ConfigError, match=r"LayoutScenario\.slots"):
        LayoutScenario([[0, 0], [1, 1]], [[1, 1], [0, 0]], slots=1)
    with pytest.raises(ConfigError, match=r"LayoutScenario\.start must be finite"):
        LayoutScenario([[np.nan, 0]], [[1, 1]])


@pytest.mark.parametrize(
    "scenario",
    [
        CircleScenario(num_robots=3, slots=5),
        RandomScenario(num_robots=3, slots=5),
        CorridorScenario(num_robots=3, slots=5),
        LayoutScenario([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], [[0, 1], [1, 1], [2, 1]], slots=5),
    ],
    ids=["circle", "random", "corridor", "layout"],
)
def test_slots_pad_with_inactive_parked_robots(scenario):
    assert scenario.num_slots == 5
    lay = np_layout(scenario(jax.random.key(0)))
    assert lay.start.shape == (5, 2) and lay.heading.shape == (5,) and lay.radius.shape == (5,)
    np.testing.assert_array_equal(lay.active, [True, True, True, False, False])
    parked = lay.start[3:]
    assert np.all(np.linalg.norm(parked, axis=1) > 1e3)  # far outside any arena
    assert np.linalg.norm(parked[0] - parked[1]) >= 10.0 - 1e-3
    np.testing.assert_allclose(lay.goal[3:], parked)


def test_padded_cannot_shrink():
    lay = make_layout(np.array([[0.0, 0.0], [1.0, 0.0]]), np.ones((2, 2)), np.zeros(2), 0.2, 3)
    assert lay.num_slots == 3
    with pytest.raises(ConfigError):
        lay.padded(2, 0, 0)


def test_mixture_draws_every_member_with_padding():
    corridor = CorridorScenario(num_robots=4)
    circle = CircleScenario(num_robots=4)
    mix = MixtureScenario((circle, corridor), probabilities=(0.5, 0.5))
    assert (mix.num_slots, mix.num_segments, mix.num_discs) == (4, 2, 0)
    lays = batch(mix, 64)
    is_corridor = lays.segment_mask.all(axis=1)
    assert 10 < is_corridor.sum() < 54
    ref_corridor = np_layout(corridor(jax.random.key(0)))
    for lay_start, lay_seg, corr in zip(lays.start, lays.segment, is_corridor, strict=True):
        if corr:
            np.testing.assert_allclose(lay_start, ref_corridor.start)
            np.testing.assert_allclose(lay_seg, ref_corridor.segment)
        else:
            np.testing.assert_allclose(np.linalg.norm(lay_start, axis=1), 4.0, atol=1e-5)
    # Zero probability excludes a member.
    only_circle = batch(MixtureScenario((circle, corridor), probabilities=(1.0, 0.0)), 16)
    assert not only_circle.segment_mask.any()


def test_mixture_errors():
    with pytest.raises(ConfigError, match=r"MixtureScenario\.scenarios"):
        MixtureScenario(())
    with pytest.raises(ConfigError, match=r"MixtureScenario.*num_slots"):
        MixtureScenario((CircleScenario(num_robots=4), CircleScenario(num_robots=5)))
    with pytest.raises(ConfigError, match=r"MixtureScenario\.probabilities"):
        MixtureScenario((CircleScenario(num_robots=4),), probabilities=(-1.0,))


def test_make_scenario():
    assert set(scenario_names()) == {"circle", "random", "corridor"}
    scen = make_scenario("random", 7, size=12.0)
    assert isinstance(scen, RandomScenario) and scen.num_robots == 7 and scen.size == 12.0
    with pytest.raises(ConfigError, match="unknown scenario"):
        make_scenario("maze", 4)


def test_layout_start_touching_obstacle_raises():
    with pytest.raises(ConfigError, match="touching segment 0"):
        LayoutScenario(start=[[0.0, 0.1]], goal=[[3.0, 0.0]], segments=[[[-1, 0], [1, 0]]])
    with pytest.raises(ConfigError, match="touching disc 0"):
        LayoutScenario(start=[[0.0, 0.0]], goal=[[3.0, 0.0]], discs=[[0.3, 0.0, 0.2]])
    # Clear of both: accepted.
    LayoutScenario(
        start=[[0.0, 1.0]], goal=[[3.0, 1.0]], segments=[[[-1, 0], [1, 0]]], discs=[[0, -1, 0.2]]
    )


def test_circle_min_robots_draws_a_range_of_crowd_sizes():
    scenario = CircleScenario(num_robots=12, min_robots=6, random_rotation=True)
    counts = set()
    draw = quick_jit(scenario)
    for i in range(40):
        layout = draw(jax.random.key(i))
        k = int(layout.active.sum())
        counts.add(k)
        start = np.asarray(layout.start[:k])
        # The k active robots are evenly spaced on the ring and head for antipodes.
        np.testing.assert_allclose(np.linalg.norm(start, axis=1), 4.0, atol=1e-5)
        angles = np.sort(np.mod(np.arctan2(start[:, 1], start[:, 0]), 2 * np.pi))
        gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
        np.testing.assert_allclose(gaps, 2 * np.pi / k, atol=1e-4)
        np.testing.assert_allclose(np.asarray(layout.goal[:k]), -start, atol=1e-5)
        assert np.all(np.asarray(layout.start[k:]) > 1e3)  # parked
    assert min(counts) == 6 and max(counts) == 12 and len(counts) >= 5
    with pytest.raises(ConfigError, match="min_robots"):
        CircleScenario(num_robots=5, min_robots=6)


# ---------------------------------------------------------------------------------------
# Bounds: every constant finite and in range, the field named
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (CircleScenario, dict(num_robots=2000), "num_robots"),
        (CircleScenario, dict(num_robots=4, slots=2.5), "slots"),
        (CircleScenario, dict(num_robots=4, slots=5000), "slots"),
        (CircleScenario, dict(radius=1e4), "radius"),
        (CircleScenario, dict(body_radius=20.0), "body_radius"),
        (CircleScenario, dict(position_jitter=1e4), "position_jitter"),
        (RandomScenario, dict(size=1e4), "size"),
        (RandomScenario, dict(body_radius=math.inf), "body_radius"),
        (RandomScenario, dict(min_distance=1e4), "min_distance"),
        (CorridorScenario, dict(length=1e4), "length"),
        (CorridorScenario, dict(width=math.nan), "width"),
        (CorridorScenario, dict(body_radius=20.0), "body_radius"),
    ],
)
def test_scenario_constants_are_bounded(cls, kwargs, field):
    with pytest.raises(ConfigError, match=rf"{cls.__name__}\.{field}\b.*(allowed range|integer)"):
        cls(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(heading=[math.nan]), "heading"),
        (dict(segments=[[[0.0, 5.0], [math.inf, 5.0]]]), "segments"),
        (dict(discs=[[3.0, math.nan, 0.2]]), "discs"),
        (dict(discs=[[3.0, 3.0, math.inf]]), "discs"),
        (dict(radius=20.0), "radius"),
        (dict(goal=[[2e3, 0.0]]), "goal"),  # beyond the arena bound, toward the parking
    ],
)
def test_layout_scenario_arrays_are_finite_and_bounded(kwargs, field):
    values = {"start": [[0.0, 0.0]], "goal": [[1.0, 1.0]], **kwargs}
    with pytest.raises(ConfigError, match=rf"LayoutScenario\.{field}\[.*allowed range"):
        LayoutScenario(**values)


def test_mixture_probabilities_must_be_finite():
    with pytest.raises(ConfigError, match=r"MixtureScenario\.probabilities must be finite"):
        MixtureScenario(
            (CircleScenario(num_robots=4), CircleScenario(num_robots=4)),
            probabilities=(math.nan, 1.0),
        )
