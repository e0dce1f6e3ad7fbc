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
    EnvParams,
    LayoutScenario,
    MixtureScenario,
    NavigationEnv,
    PooledScenario,
    RandomScenario,
    make_scenario,
)
from rvojax.scenarios import Layout, make_layout, protocol_scenario, scenario_names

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


def each(layouts: Layout):
    """The episodes of a batch of layouts, one :class:`Layout` each."""
    for i in range(layouts.start.shape[0]):
        yield jax.tree.map(lambda x, i=i: x[i], layouts)


# ---------------------------------------------------------------------------------------
# Circle
# ---------------------------------------------------------------------------------------
def test_circle_layout():
    n = 6
    lay = np_layout(quick_jit(CircleScenario(num_robots=n))(jax.random.key(3)))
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


def test_random_parked_robots_start_on_their_goals():
    """Each draw parks a uniform count in [0, parked] of robots on their goals; the
    others keep the protocol's spacing, and every count is drawn."""
    scen = RandomScenario(num_robots=8, parked=5)
    lays = batch(scen, 200, seed=3)
    on_goal = np.linalg.norm(lays.goal - lays.start, axis=-1) == 0.0
    counts = on_goal.sum(axis=1)
    assert set(counts.tolist()) == set(range(6))
    for park, start, goal in zip(on_goal, lays.start, lays.goal, strict=True):
        # The parked robots are a prefix: index order is random in this scenario.
        assert np.all(park == (np.arange(8) < park.sum()))
        points = np.concatenate([start[~park], goal])
        assert pairwise(points).min() >= 1.0 - 1e-5
    # parked = 0 is the protocol's scenario, draw for draw.
    plain = batch(RandomScenario(num_robots=8), 4, seed=3)
    again = batch(RandomScenario(num_robots=8, parked=0), 4, seed=3)
    np.testing.assert_array_equal(plain.start, again.start)
    with pytest.raises(ConfigError, match=r"RandomScenario\.parked"):
        RandomScenario(num_robots=8, parked=8)  # at least one robot must drive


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


def test_corridor_slots_by_hand():
    # 5 robots, 4 per rank (4 m wide, 0.5 m clearance, 1 m spacing): the left group's 3
    # in one rank at x = -3.5, centred; the right group's 2 at x = 3.5.
    lay = np_layout(CorridorScenario(num_robots=5)(jax.random.key(0)))
    np.testing.assert_allclose(
        lay.start, [[-3.5, -1.0], [-3.5, 0.0], [-3.5, 1.0], [3.5, -0.5], [3.5, 0.5]]
    )
    np.testing.assert_allclose(lay.goal, lay.start * [-1.0, 1.0])
    # 10 robots: the left group's 5 in two ranks, 4 then 1.
    lay = np_layout(CorridorScenario(num_robots=10)(jax.random.key(0)))
    np.testing.assert_allclose(lay.start[:5, 0], [-3.5] * 4 + [-4.5])
    np.testing.assert_allclose(lay.start[:5, 1], [-1.5, -0.5, 0.5, 1.5, 0.0])


def _corridor_draws(count=256, **options):
    scen = CorridorScenario(num_robots=10, **options)
    return scen, batch(scen, count)


def test_corridor_jitter_stays_within_bounds():
    jitter = 0.15
    scen, lays = _corridor_draws(position_jitter=jitter)
    slots = np_layout(CorridorScenario(num_robots=10)(jax.random.key(0)))
    for lay in (lays.start - slots.start, lays.goal - slots.goal):
        assert np.abs(lay).max() <= jitter + 1e-6
        assert np.abs(lay).max() > 0.9 * jitter  # the noise is used
    assert np.std(lays.start[:, 0, 0]) > 0.05  # starts differ between episodes
    for start, goal in zip(lays.start, lays.goal, strict=True):
        assert pairwise(start).min() > 2 * scen.body_radius
        assert pairwise(goal).min() > 2 * scen.body_radius
    # Clear of both walls by more than a body radius, inside the walls' span.
    assert np.all(2.0 - np.abs(lays.start[..., 1]) > scen.body_radius)
    assert np.all(np.abs(lays.start[..., 0]) < 6.0 - scen.body_radius)


def test_corridor_shuffled_goals_permute_each_group():
    _, lays = _corridor_draws(count=64, shuffle_goals=True)
    slots = np_layout(CorridorScenario(num_robots=10)(jax.random.key(0)))
    mirrored = slots.start * [-1.0, 1.0]
    identity = 0
    for lay in each(lays):
        np.testing.assert_allclose(lay.start, slots.start)
        for group in (slice(0, 5), slice(5, 10)):
            got = sorted(map(tuple, np.round(lay.goal[group], 5)))
            assert got == sorted(map(tuple, np.round(mirrored[group], 5)))
        identity += np.allclose(lay.goal, mirrored)
    assert identity < 4  # 1 in 5!^2 draws keeps every robot's own slot


def test_corridor_width_jitter_moves_the_walls_apart():
    _, lays = _corridor_draws(count=128, width_jitter=1.0)
    half = lays.segment[:, 0, 0, 1]
    np.testing.assert_allclose(lays.segment[:, 1, 0, 1], -half)
    assert half.min() >= 2.0 and half.max() <= 2.5
    assert half.max() - half.min() > 0.4
    slots = np_layout(CorridorScenario(num_robots=10)(jax.random.key(0)))
    np.testing.assert_allclose(lays.start, np.broadcast_to(slots.start, lays.start.shape))


def test_corridor_random_robot_count():
    _, lays = _corridor_draws(count=200, min_robots=4)
    counts = lays.active.sum(axis=1)
    assert set(counts) == set(range(4, 11))
    for lay, count in zip(each(lays), counts, strict=True):
        ref = np_layout(CorridorScenario(num_robots=int(count), slots=10)(jax.random.key(0)))
        np.testing.assert_allclose(lay.start[:count], ref.start[:count], atol=1e-6)
        np.testing.assert_array_equal(lay.active, ref.active)
        assert np.all(np.linalg.norm(lay.start[count:], axis=1) > 1e3)  # parked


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
    with pytest.raises(ConfigError, match=r"CorridorScenario\.spacing.*jitter"):
        CorridorScenario(position_jitter=0.25)  # neighbours could touch
    with pytest.raises(ConfigError, match=r"CorridorScenario\.wall_clearance.*jitter"):
        CorridorScenario(wall_clearance=0.3, position_jitter=0.15)
    with pytest.raises(ConfigError, match=r"CorridorScenario\.min_robots"):
        CorridorScenario(num_robots=4, min_robots=5)
    with pytest.raises(ConfigError, match=r"CorridorScenario\.shuffle_goals"):
        CorridorScenario(shuffle_goals="yes")
    with pytest.raises(ConfigError, match=r"CorridorScenario\.width_jitter"):
        CorridorScenario(width_jitter=-1.0)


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
    lay = np_layout(quick_jit(scenario)(jax.random.key(0)))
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


def test_random_scenario_discs_keep_clear_of_starts_and_goals():
    scen = RandomScenario(num_robots=10, discs=8)
    assert scen.num_discs == 8
    lays = batch(scen, 128)
    assert lays.disc_position.shape == (128, 8, 2) and lays.disc_mask.all()
    low, high = scen.disc_radius
    assert lays.disc_radius.min() >= low and lays.disc_radius.max() <= high
    assert lays.disc_radius.max() - lays.disc_radius.min() > 0.2
    for lay in each(lays):
        points = np.concatenate([lay.start, lay.goal, lay.disc_position])
        assert pairwise(points).min() >= scen.min_distance - 1e-5
        robots = np.concatenate([lay.start, lay.goal])
        gap = np.linalg.norm(robots[:, None] - lay.disc_position[None], axis=-1)
        assert np.all(gap - lay.disc_radius > scen.body_radius)  # no start or goal in a disc
        assert np.all(np.abs(points) <= 5.0 + 1e-6)


def test_random_scenario_disc_errors():
    with pytest.raises(ConfigError, match=r"RandomScenario\.disc_radius\[1\]"):
        RandomScenario(discs=2, disc_radius=(0.2, 0.8))  # reaches a start 1 m away
    with pytest.raises(ConfigError, match=r"RandomScenario\.disc_radius\[1\]"):
        RandomScenario(discs=2, disc_radius=(0.4, 0.3))
    with pytest.raises(ConfigError, match=r"RandomScenario\.disc_radius must be"):
        RandomScenario(discs=2, disc_radius=0.3)
    with pytest.raises(ConfigError, match=r"RandomScenario\.discs"):
        RandomScenario(discs=-1)
    with pytest.raises(ConfigError, match=r"RandomScenario: 128 start/goal points"):
        RandomScenario(num_robots=60, discs=8)  # 120 robots' points fit, 128 do not


def test_pooled_discs_turn_with_the_robots():
    pool = PooledScenario(RandomScenario(num_robots=6, discs=4), size=8)
    lays = batch(pool, 64)
    for lay in each(lays):
        points = np.concatenate([lay.start, lay.goal, lay.disc_position])
        assert pairwise(points).min() >= 1.0 - 1e-5


def test_make_scenario():
    assert set(scenario_names()) == {"circle", "random", "corridor", "obstacles"}
    obstacles = make_scenario("obstacles", 6, size=9.0)
    assert isinstance(obstacles, RandomScenario) and obstacles.num_discs == 8
    assert obstacles.size == 9.0
    scen = make_scenario("random", 7, size=12.0)
    assert isinstance(scen, RandomScenario) and scen.num_robots == 7 and scen.size == 12.0
    with pytest.raises(ConfigError, match="unknown scenario"):
        make_scenario("maze", 4)


def test_protocol_scenario():
    # The paper's 10 m square, the authors' 9 m one under their rules; the corridor
    # randomised under both; the circle unchanged.
    assert protocol_scenario("random", 10) == RandomScenario(num_robots=10, size=10.0)
    assert protocol_scenario("random", 10, "authors") == RandomScenario(num_robots=10, size=9.0)
    assert protocol_scenario("obstacles", 6, "authors") == make_scenario("obstacles", 6, size=9.0)
    for conditions in ("physical", "authors"):
        corridor = protocol_scenario("corridor", 8, conditions)
        assert corridor == CorridorScenario(8, position_jitter=0.15, shuffle_goals=True)
        assert protocol_scenario("circle", 6, conditions) == make_scenario("circle", 6)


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


# ---------------------------------------------------------------------------------------
# Pooled layouts (fast random auto-reset)
# ---------------------------------------------------------------------------------------
# One small pool shared by the tests below (drawn once per process, then cached) and one
# compiled batched draw of it: 3 robots in 5 slots, so parked slots are covered too.
POOL_BASE = RandomScenario(num_robots=3, size=4.0, slots=5)
POOL = PooledScenario(POOL_BASE, size=8, seed=3)
_pool_draws = quick_jit(jax.vmap(POOL))


def pooled(seed):
    """48 draws of POOL from the keys of ``seed``."""
    return np_layout(_pool_draws(jax.random.split(jax.random.key(seed), 48)))


def _square_images(points):
    """The 8 images of ``(..., 2)`` points under the symmetries of the square."""
    x, y = points[..., 0], points[..., 1]
    rotations = [(x, y), (-y, x), (-x, -y), (y, -x)]
    return [np.stack(p, -1) for r in rotations for p in (r, (r[0], -r[1]))]


def _pool_image(points, pool):
    """``(pool entry, symmetry)`` of which ``(6, 2)`` active starts + goals are the exact
    image, or None."""
    for i in range(pool.start.shape[0]):
        entry = np.concatenate([pool.start[i, :3], pool.goal[i, :3]])
        for s, image in enumerate(_square_images(entry)):
            if np.array_equal(image, points):
                return i, s
    return None


def test_pooled_layouts_keep_the_random_constraints():
    assert (POOL.num_slots, POOL.num_segments, POOL.num_discs) == (5, 0, 0)
    lays = pooled(1)
    for start, goal in zip(lays.start[:, :3], lays.goal[:, :3], strict=True):
        points = np.concatenate([start, goal])
        assert pairwise(points).min() >= 1.0 - 1e-5
        assert np.all(np.abs(points) <= 2.0)
    np.testing.assert_array_equal(lays.active, np.tile([True] * 3 + [False] * 2, (48, 1)))
    assert np.all(np.linalg.norm(lays.start[:, 3:], axis=-1) > 1e3)  # parked slots stay
    np.testing.assert_array_equal(lays.heading[:, 3:], 0.0)
    assert np.all(np.abs(lays.heading) <= np.pi) and np.std(lays.heading[:, 0]) > 0.3
    # Every draw is the exact image of a pooled layout under a symmetry of the square,
    # and the draws use several pool entries and several symmetries.
    pool, varying = POOL.layouts()
    assert varying.start and not varying.radius and pool.start.shape == (8, 5, 2)
    hits = [
        _pool_image(np.concatenate([s[:3], g[:3]]), pool)
        for s, g in zip(lays.start, lays.goal, strict=True)
    ]
    assert None not in hits
    assert len({i for i, _ in hits}) >= 5 and len({s for _, s in hits}) >= 5


def test_pooled_draw_is_deterministic_per_key():
    a, b, c = pooled(5), pooled(5), pooled(6)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.heading, c.heading) and not np.array_equal(a.start, c.start)
    flat = a.start[:, :3].reshape(48, -1)
    assert len({tuple(row) for row in flat}) > 16  # 64 distinct layouts to draw from


def test_pooled_scenario_value_semantics():
    same = PooledScenario(RandomScenario(num_robots=3, size=4.0, slots=5), size=8, seed=3)
    assert same == POOL and hash(same) == hash(POOL)
    # The evaluation keys compiled programs by repr: it must not hold the arrays.
    assert repr(POOL) == f"PooledScenario(base={POOL_BASE!r}, size=8, seed=3, augment=True)"
    assert PooledScenario(POOL_BASE, size=8, seed=4) != POOL
    # Without augmentation a draw is one pooled layout as drawn (the same pool).
    plain = PooledScenario(POOL_BASE, size=8, seed=3, augment=False)
    lay = np_layout(quick_jit(plain)(jax.random.key(0)))
    pool, varying = plain.layouts()
    assert varying.heading
    i = int(np.argmax([np.array_equal(lay.start, s) for s in pool.start]))
    np.testing.assert_array_equal(lay.start, pool.start[i])
    np.testing.assert_array_equal(lay.heading, pool.heading[i])
    PooledScenario(CorridorScenario(num_robots=2), size=2, augment=False)  # any base
    # Its robots are the base's: an export reads the training body radius through it.
    wide = RandomScenario(num_robots=3, size=4.0, body_radius=0.25)
    assert PooledScenario(wide, size=2).body_radius == 0.25 == wide.body_radius


def test_pooled_scenario_in_the_auto_reset():
    env = NavigationEnv(POOL)
    params = EnvParams.train(max_steps=1)  # every step ends the episode and resets

    @quick_jit
    def reset_then_step(key):
        k_reset, k_step = jax.random.split(key)
        _, state = env.reset(k_reset, params)
        action = jax.numpy.zeros((POOL.num_slots, 2))
        _, new, _, _, _, info = env.step(k_step, state, action, params)
        return state, new, info["episode_done"]

    first, after, done = reset_then_step(jax.random.key(7))
    assert bool(done) and int(after.step) == 0
    pool, _ = POOL.layouts()
    for state in (first, after):
        points = np.concatenate([state.position[:3], state.goal[:3]])
        assert _pool_image(points, pool) is not None


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(base=POOL_BASE, size=0), "size"),
        (dict(base=POOL_BASE, size=2.5), "size"),
        (dict(base=POOL_BASE, size=10**6), "size"),
        (dict(base=POOL_BASE, seed=-1), "seed"),
        (dict(base=POOL_BASE, augment="yes"), "augment"),
        (dict(base=3), "base"),
        (dict(base=CorridorScenario(num_robots=2)), "augment"),  # not square-symmetric
    ],
)
def test_pooled_scenario_errors(kwargs, field):
    with pytest.raises(ConfigError, match=rf"PooledScenario\.{field}\b"):
        PooledScenario(**kwargs)
