"""Batched episode runner: statistics consistency, recorded positions, and the arrival
time of a lone robot against an independent step count."""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest

from rvojax import CircleScenario, EnvParams, LayoutScenario, NavigationEnv
from rvojax.baselines.desired import DesiredVelocityController
from rvojax.env import HIT_KINDS
from rvojax.rollout import run_episodes

# These programs run for milliseconds: compile them without LLVM's optimisation passes
# (the same XLA graph, about half the compile time).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

CONTROLLER = DesiredVelocityController()


@pytest.fixture(scope="module")
def crowd():
    """A crowded circle driven by the naive controller: a mix of outcomes."""
    env = NavigationEnv(CircleScenario(num_robots=6, radius=2.0))
    params = EnvParams.evaluation(max_steps=45, reset_on_collision=False)
    run = quick_jit(lambda keys: run_episodes(env, params, CONTROLLER, keys, record_positions=True))
    stats, positions = run(jax.random.split(jax.random.key(0), 8))
    return jax.tree.map(np.asarray, stats), np.asarray(positions), params


def test_stats_are_consistent(crowd):
    stats, _, params = crowd
    e, n = stats.arrived.shape
    assert (e, n) == (8, 6)
    np.testing.assert_array_equal(stats.collision, stats.collided.any(axis=1))
    np.testing.assert_array_equal(stats.success, stats.arrived.all(axis=1) & ~stats.collision)
    np.testing.assert_array_equal(stats.timeout, ~stats.success & ~stats.collision)
    assert not (stats.arrived & stats.collided).any()  # a robot ends one way only
    np.testing.assert_array_equal(stats.arrival_step > 0, stats.arrived)
    np.testing.assert_array_equal(stats.travel_steps, stats.arrival_step.max(axis=1))
    assert np.all(stats.travel_steps <= stats.length)
    assert np.all((stats.length >= 1) & (stats.length <= params.max_steps))
    # On success the episode ends exactly when the last robot arrives.
    np.testing.assert_array_equal(stats.length[stats.success], stats.travel_steps[stats.success])
    # Every robot either arrives, collides or is still moving at the step limit.
    unfinished = ~(stats.arrived | stats.collided).all(axis=1)
    np.testing.assert_array_equal(stats.length[unfinished], params.max_steps)
    assert np.all((stats.mean_speed >= 0.0) & (stats.mean_speed <= 1.5 + 1e-5))
    assert stats.collision.any()  # the naive controller crashes in the middle of the ring


def test_recorded_positions(crowd):
    stats, positions, params = crowd
    assert positions.shape == (8, params.max_steps + 1, 6, 2)
    ring = np.asarray(CircleScenario(num_robots=6, radius=2.0)(jax.random.key(0)).start)
    np.testing.assert_allclose(np.linalg.norm(positions[:, 0], axis=-1), 2.0, atol=1e-5)
    np.testing.assert_allclose(
        np.sort(np.linalg.norm(positions[:, 0] - ring[0], axis=-1), 1)[:, 0], 0.0, atol=1e-5
    )
    steps = np.linalg.norm(np.diff(positions, axis=1), axis=-1)
    assert steps.max() <= 1.5 * params.dt + 1e-5  # speed limit
    for ep in range(8):
        # Frozen after the episode ends; arrived and collided robots stop at once.
        assert not steps[ep, stats.length[ep] :].any()
        for i in range(6):
            if stats.arrived[ep, i]:
                assert not steps[ep, stats.arrival_step[ep, i] :, i].any()


@pytest.mark.parametrize(
    "params", [EnvParams.train(), EnvParams.evaluation()], ids=["train", "evaluation"]
)
def test_lone_robot_arrival_time(params, ramp_speeds):
    # Two robots 10 m apart (beyond sensing range), so each is alone: one aimed at its
    # goal, one facing 90 degrees away from it.
    env = NavigationEnv(
        LayoutScenario(
            [[0.0, 0.0], [0.0, 10.0]], [[6.0, 0.0], [6.0, 10.0]], heading=[0.0, math.pi / 2]
        )
    )
    run = quick_jit(lambda keys: run_episodes(env, params, CONTROLLER, keys, record_positions=True))
    stats, positions = jax.tree.map(np.asarray, run(jax.random.split(jax.random.key(1), 1)))
    assert stats.success[0] and not stats.collision[0]
    tol = params.goal_tolerance
    expected = len(ramp_speeds(6.0, tol))
    assert expected == pytest.approx(6.0 / 1.5 / params.dt, abs=2)
    assert stats.arrival_step[0, 0] == expected
    # The turned robot first turns in at 1.5 rad/s (pi/2 takes ~10.5 steps, part of it
    # while already driving), so it is later, but by less than the full turn time.
    turn = (math.pi / 2) / params.max_angular_speed / params.dt
    assert expected < stats.arrival_step[0, 1] <= expected + math.ceil(turn) + 2
    assert stats.travel_steps[0] == stats.arrival_step[0].max() == stats.length[0]
    for i in range(2):
        final = positions[0, stats.arrival_step[0, i], i]
        assert np.linalg.norm(final - [6.0, 10.0 * i]) <= tol
    # The straight robot never leaves the x axis.
    np.testing.assert_allclose(positions[0, :, 0, 1], 0.0, atol=1e-6)
    # Mean speed = path length / time moving, from the recorded positions.
    path = np.linalg.norm(np.diff(positions[0], axis=0), axis=-1).sum(axis=0)
    per_robot = path / (stats.arrival_step[0] * params.dt)
    assert stats.mean_speed[0] == pytest.approx(per_robot.mean(), rel=2e-3)


@pytest.mark.parametrize(
    ("start", "goal", "discs", "kind"),
    [
        # The second robot starts on its goal: it arrives at once and stands in the way.
        ([[0.0, 0.0], [3.0, 0.0]], [[6.0, 0.0], [3.0, 0.0]], None, "stopped robot"),
        ([[0.0, 0.0], [6.0, 0.0]], [[6.0, 0.0], [0.0, 0.0]], None, "moving robot"),
        ([[0.0, 0.0]], [[6.0, 0.0]], [[3.0, 0.0, 0.3]], "obstacle"),
        ([[0.0, 0.0], [0.0, 3.0]], [[6.0, 0.0], [6.0, 3.0]], None, "none"),
    ],
    ids=["stopped", "moving", "obstacle", "none"],
)
def test_first_hit_names_what_the_collision_hit(start, goal, discs, kind):
    # The naive controller drives straight at the goal, through whatever is in the way.
    heading = [0.0 if g[0] > s[0] else math.pi for s, g in zip(start, goal, strict=True)]
    env = NavigationEnv(LayoutScenario(start, goal, heading=heading, discs=discs))
    params = EnvParams.evaluation()
    run = quick_jit(lambda keys: run_episodes(env, params, CONTROLLER, keys))
    stats, _ = jax.tree.map(np.asarray, run(jax.random.split(jax.random.key(2), 1)))
    assert HIT_KINDS[int(stats.first_hit[0])] == kind
    assert bool(stats.collision[0]) == (kind != "none")
