"""The protocol's definitions: metrics from per-episode statistics, argument parsing,
episode seeds, scenarios and the paper's numbers."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from rvojax.env import HIT_KINDS, EnvParams
from rvojax.evaluation import (
    PAPER_RESULTS,
    EvaluationError,
    build_scenario,
    condition_params,
    episode_keys,
    parse_list,
    parse_robots,
    policy_label,
    summarize,
)
from rvojax.evaluation.paper import paper_json
from rvojax.rollout import EpisodeStats


def test_summarize_definitions():
    stats = EpisodeStats(
        success=np.array([True, True, False, False]),
        collision=np.array([False, False, True, False]),
        timeout=np.array([False, False, False, True]),
        length=np.array([80, 100, 30, 300]),
        travel_steps=np.array([80, 100, 0, 0]),
        mean_speed=np.array([1.0, 0.8, 0.5, 0.1]),
        team_speed=np.array([0.5, 0.25, 0.0, 0.25]),
        arrived=np.array([[1, 1], [1, 1], [0, 0], [1, 0]], bool),
        collided=np.array([[0, 0], [0, 0], [1, 1], [0, 0]], bool),
        arrival_step=np.zeros((4, 2), np.int32),
        first_hit=np.array([0, 0, HIT_KINDS.index("stopped robot"), 0], np.int32),
    )
    m = summarize(stats)
    # Counts and integer step numbers: exact.
    assert m["success_rate"] == 0.5 and m["collisions"] == 1 and m["timeouts"] == 1
    assert (m["collisions_stopped_robot"], m["collisions_moving_robot"]) == (1, 0)
    assert m["collisions_obstacle"] == 0 and "collisions_none" not in m
    assert m["travel_time_mean"] == 90.0 and m["travel_time_std"] == 10.0  # successes only
    assert m["avg_speed_mean"] == pytest.approx(0.6)  # over all episodes
    assert m["avg_speed_std"] == pytest.approx(np.std([1.0, 0.8, 0.5, 0.1]))
    assert m["avg_speed_success_mean"] == pytest.approx(0.9)
    assert m["arrived_fraction"] == 5 / 8 and m["max_length"] == 300
    assert m["team_speed_mean"] == pytest.approx(0.25)  # over all episodes, as the paper
    assert m["team_speed_std"] == pytest.approx(np.std([0.5, 0.25, 0.0, 0.25]))


def test_parse_and_label():
    assert parse_robots("6, 10,6,20") == (6, 10, 20)
    for bad in ("6,x", "0", "", "-3", "6,,10", "1e3"):
        with pytest.raises(EvaluationError):
            parse_robots(bad)
    assert parse_list("a, b,,a") == ("a", "b") and parse_list(" , ") == ()
    assert policy_label("runs/abc/best") == "abc-best"
    assert policy_label("some/dir/policy.npz") == "dir"
    assert policy_label("orca") == "orca"
    assert policy_label("we ird/na:me") == "na_me"
    assert policy_label("runs/abc/best/policy.npz") == "abc-best"
    assert policy_label("runs/abc/best/policy.npz:sampled") == "abc-best-sampled"
    assert policy_label("scenes:sampled") == "scenes-sampled"


def test_episode_keys_are_per_setting_and_keep_the_first_episodes():
    data = lambda *args: np.asarray(jax.random.key_data(episode_keys(*args)))
    five = data(0, "circle", 10, 5)
    assert five.shape[0] == 5
    np.testing.assert_array_equal(data(0, "circle", 10, 3), five[:3])  # same program
    for other in (data(1, "circle", 10, 5), data(0, "random", 10, 5), data(0, "circle", 6, 5)):
        assert not np.array_equal(other, five)
    # A scenario outside the protocol gets its own stream.
    assert not np.array_equal(data(0, "custom", 10, 5), five)


def test_protocol_corridor_and_obstacles():
    """The corridor is randomised (its episodes differ); the obstacle scene is the random
    scenario with static discs, in the 9 m square under the authors' conditions."""
    corridor = build_scenario("corridor", 8)
    assert corridor.num_segments == 2
    assert corridor.position_jitter == 0.15 and corridor.shuffle_goals
    starts = np.asarray(jax.vmap(corridor)(episode_keys(0, "corridor", 8, 4)).start)
    assert not np.allclose(starts[0], starts[1])
    obstacles = build_scenario("obstacles", 10)
    assert obstacles.num_discs == 8 and obstacles.size == 10.0
    assert build_scenario("obstacles", 10, "authors").size == 9.0


def test_build_scenario_names_the_problem():
    assert build_scenario("corridor", 8).num_segments == 2
    with pytest.raises(EvaluationError, match="unknown scenario 'maze'"):
        build_scenario("maze", 6)
    with pytest.raises(EvaluationError, match="infeasible"):
        build_scenario("random", 70)


def test_conditions_pick_the_parameters_and_the_random_square():
    """The authors' random test world samples a 9 m square
    (``policy_test/policy_test_world.yaml``: ``square: [0, 0, 9, 9]``); every other
    scenario and the physical conditions keep the protocol's."""
    assert build_scenario("random", 10, "authors").size == 9.0
    assert build_scenario("random", 10, "physical").size == 10.0
    assert build_scenario("circle", 10, "authors") == build_scenario("circle", 10)
    points = jax.vmap(build_scenario("random", 20, "authors").sample_points)(
        jax.random.split(jax.random.key(0), 8)
    )
    assert float(np.abs(np.asarray(points)).max()) <= 4.5
    physical = EnvParams.evaluation(action_scale=0.7, max_steps=50)
    assert condition_params("physical", physical) is physical
    authors = condition_params("authors", physical)
    assert authors == EnvParams.authors(max_steps=50) and authors.action_scale == 1.0
    with pytest.raises(EvaluationError, match="unknown conditions 'paper'"):
        condition_params("paper", physical)


def test_paper_results_and_their_json_form():
    # docs/method.md section 7's NH-ORCA success rates.
    assert [PAPER_RESULTS["NH-ORCA"]["random"][n][0] for n in (6, 10, 14, 16, 20)] == [
        0.94,
        0.92,
        0.84,
        0.70,
        0.65,
    ]
    data = paper_json()
    assert data["RL-RVO"]["circle"]["6"][:2] == [1.0, 78.29]
    assert math.isnan(data["RL-RVO"]["corridor"]["8"][2])  # Table IV gives no std
    assert set(data) == set(PAPER_RESULTS)
