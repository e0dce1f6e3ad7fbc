"""The evaluation protocol: metrics on hand-computable episodes, determinism, the
Table III report, the ``eval.py`` command line (JSON schema, outputs, error paths), and
the ORCA and RL policy paths on tiny settings."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rvojax import LayoutScenario
from rvojax.checkpoint import save_policy
from rvojax.config import smoke_config
from rvojax.env import EnvParams
from rvojax.evaluate import (
    PAPER_RESULTS,
    SUMMARY_KEYS,
    EvaluationError,
    Evaluator,
    _label,
    evaluate,
    main,
    markdown_table,
    parse_robots,
    resolve_policy,
    summarize,
)
from rvojax.networks import init_params
from rvojax.rollout import EpisodeStats

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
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


# ------------------------------------------------------------------------- metrics


def test_metrics_of_straight_runs_match_a_hand_count(ramp_speeds):
    result = run_setting("desired", straight_pair(), robots=2)
    tol = EnvParams.evaluation().goal_tolerance
    a, b = ramp_speeds(6.0, tol), ramp_speeds(3.0, tol)
    assert (len(a), len(b)) == (40, 20)  # 0.05 + 0.1 + 0.15 m, then 0.15 m per step
    assert result.success_rate == 1.0
    assert result.collisions == 0 and result.timeouts == 0
    # Travel time: the step at which the LAST robot arrives.
    assert result.travel_time_mean == 40.0 and result.travel_time_std == 0.0
    # Average speed: each robot's mean |v| over its moving steps, averaged over robots.
    expected = 0.5 * (np.mean(a) + np.mean(b))
    assert expected == pytest.approx(0.5 * (58.5 / 40 + 28.5 / 20))
    assert result.avg_speed_mean == pytest.approx(expected, rel=1e-5)
    assert result.avg_speed_std == pytest.approx(0.0, abs=1e-6)
    # SPEC's wording: per step, mean over ALL robots (B stands still after step 20).
    team = (sum(a) + sum(b)) * 0.1 / (2 * 40 * 0.1)
    assert team == pytest.approx((5.85 + 2.85) / 8.0)
    assert result.team_speed_mean == pytest.approx(team, rel=1e-4)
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
    # Speed still counts the steps driven before the limit.
    assert short.avg_speed_mean == pytest.approx(np.mean([0.5, 1.0] + [1.5] * 8), rel=1e-5)


def test_summarize_definitions():
    stats = EpisodeStats(
        success=np.array([True, True, False, False]),
        collision=np.array([False, False, True, False]),
        timeout=np.array([False, False, False, True]),
        length=np.array([80, 100, 30, 300]),
        travel_steps=np.array([80, 100, 0, 0]),
        mean_speed=np.array([1.0, 0.8, 0.5, 0.1]),
        arrived=np.array([[1, 1], [1, 1], [0, 0], [1, 0]], bool),
        collided=np.array([[0, 0], [0, 0], [1, 1], [0, 0]], bool),
        arrival_step=np.zeros((4, 2), np.int32),
    )
    m = summarize(stats)
    assert m["success_rate"] == 0.5 and m["collisions"] == 1 and m["timeouts"] == 1
    assert m["travel_time_mean"] == 90.0 and m["travel_time_std"] == 10.0  # successes only
    assert m["avg_speed_mean"] == pytest.approx(0.6)  # over all episodes
    assert m["avg_speed_std"] == pytest.approx(np.std([1.0, 0.8, 0.5, 0.1]))
    assert m["avg_speed_success_mean"] == pytest.approx(0.9)
    assert m["arrived_fraction"] == 5 / 8 and m["max_length"] == 300


def test_same_seed_same_results_other_seed_other_layouts():
    def run(seed, workers=1):
        results = evaluate(
            ["desired"], ["random"], [2, 3], episodes=4, seed=seed, max_steps=60, workers=workers
        )
        return [{k: v for k, v in r.to_json().items() if k not in TIMING_KEYS} for r in results]

    first = run(3)
    assert [(r["robots"], r["episodes"]) for r in first] == [(2, 4), (3, 4)]
    assert run(3) == first
    # Two worker processes (one robot number each) give the identical numbers.
    assert run(3, workers=2) == first
    assert run(4)[0]["avg_speed_mean"] != first[0]["avg_speed_mean"]


def test_parse_and_label():
    assert parse_robots("6, 10,6,20") == (6, 10, 20)
    for bad in ("6,x", "0", "", "-3"):
        with pytest.raises(EvaluationError):
            parse_robots(bad)
    assert _label("runs/abc/best") == "abc-best"
    assert _label("some/dir/policy.npz") == "dir"
    assert _label("orca") == "orca"


# -------------------------------------------------------------------------- report


def test_table_shows_our_numbers_beside_the_papers():
    rows = [
        dict(
            policy="orca",
            scenario=scenario,
            robots=n,
            episodes=100,
            success_rate=0.5,
            travel_time_mean=None if n == 20 else 123.456,
            travel_time_std=None if n == 20 else 7.0,
            avg_speed_mean=0.987,
            avg_speed_std=0.05,
            collisions=3,
            timeouts=2,
            action_cost_ms=0.0123,
            team_speed_mean=0.5,
            team_speed_std=0.25,
        )
        for scenario in ("circle", "random")
        for n in (6, 20)
    ]
    table = markdown_table(rows)
    for text in (
        "### circle scenario",
        "### random scenario",
        "RL-RVO (paper)",
        "NH-ORCA (paper)",
        "| 6 | 0.50 | 1 | 1 |",  # ours, RL-RVO, NH-ORCA success at 6 robots (circle)
        "78.29/4.48",  # RL-RVO circle 6 travel time
        "128.62/9.52",
        "143.51/27.89",  # NH-ORCA circle 20
        "0.76/0.07",
        "115.25/21.22",  # RL-RVO random 20
        "0.52/0.21",  # NH-ORCA random 20 speed
        "123.46/7.00",
        "0.99/0.05",
        "| circle | 20 | 3 | 2 | 0.50/0.25 | 0.0123 |",
    ):
        assert text in table, text
    assert "| 20 | 0.50 | 0.90 | 0.80 | - |" in table  # no success: travel time undefined
    # SPEC section 7's NH-ORCA success rates.
    assert [PAPER_RESULTS["NH-ORCA"]["random"][n][0] for n in (6, 10, 14, 16, 20)] == [
        0.94,
        0.92,
        0.84,
        0.70,
        0.65,
    ]


# ----------------------------------------------------------------------------- CLI


def test_cli_writes_table_json_and_figures(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["--policy", "desired", "--scenarios", "circle,random", "--robots", "3"]
    argv += ["--episodes", "2", "--max-steps", "80", "--out", str(out), "--no-cache"]
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "### circle scenario" in printed and "RL-RVO (paper)" in printed
    assert (out / "table.md").read_text() in printed
    data = json.loads((out / "results.json").read_text())
    assert len(data["results"]) == 2
    assert data["meta"]["episodes"] == 2 and data["meta"]["seed"] == 0
    assert set(SUMMARY_KEYS) <= set(data["results"][0])
    assert data["paper"]["RL-RVO"]["circle"]["6"][:2] == [1.0, 78.29]
    for name in ("metrics.png", "trajectories_desired.png"):
        blob = (out / name).read_bytes()
        assert blob.startswith(PNG_MAGIC) and len(blob) > 10_000


def test_cli_orca_json_schema(tmp_path):
    """The real ``eval.py`` in a subprocess: stdout is exactly one JSON object."""
    cmd = [sys.executable, str(REPO / "eval.py"), "--policy", "orca,desired"]
    cmd += ["--scenarios", "circle,random", "--robots", "3", "--episodes", "3"]
    cmd += ["--max-steps", "120", "--json", "--no-figures", "--out", str(tmp_path / "o")]
    cmd += ["--cache-dir", str(tmp_path / "cache")]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr
    payload = json.loads(proc.stdout)  # the whole of stdout
    assert list(payload) == ["results"]
    entries = payload["results"]
    assert [(e["policy"], e["scenario"]) for e in entries] == [
        ("orca", "circle"),
        ("orca", "random"),
        ("desired", "circle"),
        ("desired", "random"),
    ]
    for e in entries:
        assert list(e) == list(SUMMARY_KEYS)
        assert e["robots"] == 3 and e["episodes"] == 3
        assert 0.0 <= e["success_rate"] <= 1.0
        assert e["collisions"] + e["timeouts"] + round(3 * e["success_rate"]) == 3
        assert e["action_cost_ms"] > 0.0
        if e["success_rate"] > 0:
            assert 10 < e["travel_time_mean"] <= 120 and e["travel_time_std"] >= 0.0
        assert 0.0 < e["avg_speed_mean"] <= 1.5
    orca_circle = entries[0]
    assert orca_circle["success_rate"] == 1.0  # three robots on a 4 m circle: easy for ORCA
    assert "evaluated 4 settings" in proc.stderr


@pytest.fixture(scope="module")
def smoke_policy(tmp_path_factory):
    """A randomly initialised tiny policy, trained-with ``mu = 0.7``."""
    config = smoke_config(env=EnvParams.train(action_scale=0.7))
    params = init_params(config.network, jax.random.key(0), config.kappa)
    path = save_policy(tmp_path_factory.mktemp("smoke"), params, config).parent
    return path, params, config


def test_cli_rl_policy_path(smoke_policy, tmp_path, capsys):
    smoke_policy, _, _ = smoke_policy
    out = tmp_path / "rl"
    argv = ["--policy", str(smoke_policy), "--scenarios", "circle", "--robots", "3"]
    argv += ["--episodes", "2", "--max-steps", "30", "--json", "--no-figures", "--no-cache"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    (entry,) = json.loads(captured.out)["results"]
    assert entry["policy"] == str(smoke_policy) and entry["episodes"] == 2
    assert entry["collisions"] + entry["timeouts"] + round(2 * entry["success_rate"]) == 2
    data = json.loads((out / "results.json").read_text())
    # Evaluated with the policy's own action scale and the protocol's other settings.
    env = data["meta"]["env_params"][str(smoke_policy)]
    assert env["action_scale"] == 0.7 and env["collision_margin"] == 0.0
    assert env["sensing_range"] == 4.0 and env["max_steps"] == 30


def _error_line(capsys, argv) -> str:
    assert main([*argv, "--no-cache", "--no-progress", "--no-figures"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), captured.err
    assert "Traceback" not in captured.err and captured.out == ""
    return lines[0]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--policy", "no-such-policy"], "unknown policy 'no-such-policy'"),
        (["--policy", "missing/dir"], "no policy found"),
        (["--policy", "orca", "--scenarios", "maze"], "unknown scenario 'maze'"),
        (["--policy", "orca", "--robots", "6,ten"], "bad robot number 'ten'"),
        (["--policy", "orca", "--robots", "0"], "must be >= 1"),
        (["--policy", "orca", "--scenarios", "random", "--robots", "70"], "infeasible"),
        (["--policy", "orca", "--scenarios", "circle", "--robots", "80"], "overlap"),
        (["--policy", "orca", "--episodes", "0"], "--episodes"),
        (["--policy", "orca", "--robots", "6", "--plot-robots", "7"], "--plot-robots"),
        (["--policy", "orca", "--seed", "-1"], "--seed"),
    ],
)
def test_cli_rejects_bad_input(capsys, argv, expected):
    assert expected in _error_line(capsys, argv)


def test_cli_rejects_bad_policy_files(capsys, tmp_path, smoke_policy):
    smoke_policy, params, config = smoke_policy
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "policy.npz").write_bytes(b"this is not a zip file")
    assert "corrupt" in _error_line(capsys, ["--policy", str(garbage)])
    not_policy = tmp_path / "other.npz"
    np.savez(not_policy, weights=np.ones(3))
    assert "corrupt" in _error_line(capsys, ["--policy", str(not_policy)])
    # Parameters that do not fit the stored network config: incompatible.
    wrong = jax.tree.map(lambda x: x[..., :-1] if x.ndim else x, params)
    save_policy(tmp_path / "wrong", wrong, config)
    assert "do not match" in _error_line(capsys, ["--policy", str(tmp_path / "wrong")])
    # A truncated copy of a good policy file.
    good = (Path(smoke_policy) / "policy.npz").read_bytes()
    (tmp_path / "cut").mkdir()
    (tmp_path / "cut" / "policy.npz").write_bytes(good[: len(good) // 2])
    assert "corrupt" in _error_line(capsys, ["--policy", str(tmp_path / "cut")])


def test_help_explains_every_flag(capsys):
    proc = subprocess.run(
        [sys.executable, str(REPO / "eval.py"), "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    for flag in ("--policy", "--scenarios", "--robots", "--episodes", "--seed", "--out"):
        assert flag in proc.stdout
    for flag in ("--json", "--no-figures", "--max-steps", "--plot-robots", "--no-cache"):
        assert flag in proc.stdout
    with pytest.raises(SystemExit) as exc:
        main(["--episodes", "many"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: argument --episodes")
