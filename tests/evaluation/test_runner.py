"""Running the protocol: metrics of hand-computable episodes, determinism across reruns
and worker processes, and the library's argument checks."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from rvojax import LayoutScenario
from rvojax.env import EnvParams
from rvojax.evaluation import EvaluationError, Evaluator, evaluate, resolve_policy

# Compiled programs land in a persistent cache shared by the session, so the worker
# processes of the determinism test load what this process compiled.
pytestmark = pytest.mark.usefixtures("persistent_compilation_cache")

TIMING_KEYS = {
    "rollout_s",
    "compile_s",
    "cost_compile_s",
    "draw_s",
    "robot_steps_per_s",
    "action_cost_ms",
}


def straight_pair(distances=(6.0, 3.0)) -> LayoutScenario:
    """Robots 10 m apart (beyond sensing range), each facing its goal."""
    start = [[0.0, 10.0 * i] for i in range(len(distances))]
    goal = [[d, 10.0 * i] for i, d in enumerate(distances)]
    return LayoutScenario(start, goal, heading=[0.0] * len(distances))


def run_setting(policy: str, scenario, robots: int, episodes: int = 3, max_steps=None):
    resolved = resolve_policy(policy).with_max_steps(max_steps)
    return Evaluator(resolved, episodes, seed=0).run("custom", scenario, robots)


def test_metrics_of_straight_runs_match_a_hand_count(ramp_speeds):
    result = run_setting("desired", straight_pair(), robots=2)
    tol = EnvParams.evaluation().goal_tolerance
    a, b = ramp_speeds(6.0, tol), ramp_speeds(3.0, tol)
    assert (len(a), len(b)) == (40, 20)  # 0.05 + 0.1 + 0.15 m, then 0.15 m per step
    # Episode counts and integer step numbers: exact.
    assert result.success_rate == 1.0
    assert result.collisions == 0 and result.timeouts == 0
    # Travel time: the step at which the LAST robot arrives.
    assert result.travel_time_mean == 40.0 and result.travel_time_std == 0.0
    # Average speed: each robot's mean |v| over its moving steps, averaged over robots.
    expected = 0.5 * (np.mean(a) + np.mean(b))
    assert expected == pytest.approx(0.5 * (58.5 / 40 + 28.5 / 20))
    # The simulator (float32) against the hand count (float64): rounding only.
    assert result.avg_speed_mean == pytest.approx(expected, rel=1e-5)
    assert result.avg_speed_std == pytest.approx(0.0, abs=1e-6)
    # The paper's team speed: per step, the mean over ALL robots (B stands still after
    # step 20), averaged over the 40 steps (float32 sums: 1e-5).
    team = (sum(a) + sum(b)) / (2 * 40)
    assert team == pytest.approx((58.5 + 28.5) / 80)
    assert result.team_speed_mean == pytest.approx(team, rel=1e-5)
    assert result.team_speed_std == pytest.approx(0.0, abs=1e-6)
    assert result.mean_length == 40.0 and result.arrived_fraction == 1.0
    assert result.episodes == 3 and result.action_cost_ms > 0.0


def test_head_on_pair_collides_and_a_short_limit_times_out():
    head_on = LayoutScenario(
        [[-2.0, 0.0], [2.0, 0.0]], [[2.0, 0.0], [-2.0, 0.0]], heading=[0, math.pi]
    )
    crash = run_setting("desired", head_on, robots=2)
    assert crash.success_rate == 0.0 and crash.collisions == 3 and crash.timeouts == 0
    assert crash.travel_time_mean is None and crash.travel_time_std is None
    # Both drive at full speed into each other: contact (0.4 m) after ~14 steps.
    assert 10 <= crash.mean_length <= 16
    short = run_setting("desired", straight_pair(), robots=2, max_steps=10)
    assert short.success_rate == 0.0 and short.timeouts == 3 and short.collisions == 0
    assert short.max_length == 10
    # Speed still counts the steps driven before the limit (float32 sums: 1e-5).
    assert short.avg_speed_mean == pytest.approx(np.mean([0.5, 1.0] + [1.5] * 8), rel=1e-5)


def test_same_seed_same_results_other_seed_other_layouts():
    cache = jax.config.jax_compilation_cache_dir

    def run(seed, workers=1):
        results = evaluate(
            ["desired"],
            ["random"],
            [2, 3],
            episodes=2,
            seed=seed,
            max_steps=120,
            workers=workers,
            cache_dir=cache,
            conditions=["physical"],
        )
        return [{k: v for k, v in r.to_json().items() if k not in TIMING_KEYS} for r in results]

    first = run(3)
    assert [(r["robots"], r["episodes"]) for r in first] == [(2, 2), (3, 2)]
    # The same compiled programs on the same inputs, here or in two worker processes
    # (one robot number each): identical numbers.
    assert run(3) == first
    assert run(3, workers=2) == first
    assert run(4)[0]["avg_speed_mean"] != first[0]["avg_speed_mean"]


def test_evaluate_checks_its_arguments_before_any_work():
    for kwargs, match in (
        (dict(episodes=0), "--episodes"),
        (dict(max_steps=0), "--max-steps"),
        (dict(max_steps=10**8), "--max-steps 100000000"),
        (dict(scenarios=[]), "no scenario"),
        (dict(robots=[]), "no robot number"),
        (dict(conditions=[]), "no conditions"),
        (dict(conditions=["paper"]), "unknown conditions 'paper'"),
    ):
        with pytest.raises(EvaluationError, match=match):
            evaluate(["desired"], **{"scenarios": ["circle"], "robots": [3], **kwargs})
    with pytest.raises(EvaluationError, match="no policy"):
        evaluate([], ["circle"], [3])


def test_sampled_actions_are_reproducible_and_differ_from_the_mean():
    """``NAME:sampled`` acts with draws of the policy's Gaussian keyed by the episode
    seeds: the same table twice, another than the mean's; baselines refuse it."""
    mean, sampled = resolve_policy("default"), resolve_policy("default:sampled")
    assert sampled.name == "default:sampled" and sampled.kind == "network"
    assert sampled.program_key != mean.program_key  # separate compiled programs
    assert "sampled" in sampled.description and "sampled" not in mean.description
    scenario = straight_pair()
    runs = [Evaluator(p, 4, seed=0).run("custom", scenario, 2) for p in (mean, sampled, sampled)]
    strip = lambda r: {k: v for k, v in r.to_json().items() if k not in TIMING_KEYS | {"policy"}}
    assert strip(runs[1]) == strip(runs[2])
    assert runs[1].avg_speed_mean != runs[0].avg_speed_mean
    for bad in ("orca:sampled", ":sampled", "nh-orca:sampled"):
        with pytest.raises(EvaluationError, match="sampled"):
            resolve_policy(bad)
