"""Sweeps: many learners in one program per stage (rvojax.training.sweep).

The reference for a sweep's learner is its own single run (``point_config``) through the
ordinary driver: the same keys, parameters and environments, so the two must agree
within float rounding (vmapped matrix products round differently). Resume must be
bit-exact, as for single runs.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from rvojax.config import StageConfig, smoke_config
from rvojax.env import EnvParams
from rvojax.policy import read_policy
from rvojax.training import train
from rvojax.training.grid import SweepGrid, point_config
from rvojax.training.sweep import train_sweep

# One value on every learner axis but the seed: both learners use every override, and
# their single runs share one compiled program (they differ only in the seed).
ITEMS = ["seeds=0:2", "lr_scale=2", "entropy_coef=0.01", "reward.collision_penalty=-5"]
GRID = SweepGrid.parse(ITEMS)
# Two stages like the smoke preset's second, whose 8-step episodes end inside every
# rollout: the learners cross a stage boundary, fresh environments and all, into a stage
# with one environment under the authors' rules (per-environment parameters) that
# restarts every learner from its moving average on a schedule of its own.
_STAGE = StageConfig(num_robots=3, iterations=2, env=EnvParams().replace(max_steps=8))
CONFIG = smoke_config(
    stages=(_STAGE, dataclasses.replace(_STAGE, authors_envs=1, restart_schedule=2))
)
ITERATIONS = sum(stage.iterations for stage in CONFIG.stages)


def quiet(_message):
    pass


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    run = tmp_path_factory.mktemp("sweep") / "run"
    return run, train_sweep(CONFIG, GRID, run, progress=False, log=quiet)


@pytest.fixture(scope="module")
def singles(tmp_path_factory):
    root = tmp_path_factory.mktemp("singles")
    return [
        (root / str(i), train(point_config(CONFIG, p), root / str(i), progress=False, log=quiet))
        for i, p in enumerate(GRID.points())
    ]


def _records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _learner(tree, index):
    return jax.tree.map(lambda x: np.asarray(x)[index], tree)


def test_learners_equal_their_single_runs(swept, singles):
    run, result = swept
    assert result.completed and result.iterations == ITERATIONS
    records = _records(run)
    for index, (single_dir, single) in enumerate(singles):
        got, want = _learner(result.params, index), single.params
        assert jax.tree.structure(got) == jax.tree.structure(want)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=2e-5)
        # The same episodes end in every iteration, with the same outcomes.
        mine = [r for r in records if r.get("learner") == index and "validation" not in r]
        theirs = [r for r in _records(single_dir) if "validation" not in r and "stage" in r]
        assert len(mine) == len(theirs) == ITERATIONS
        for m, t in zip(mine, theirs, strict=True):
            assert (m["stage"], m["episodes"], m["success_rate"]) == (
                t["stage"],
                t["episodes"],
                t["success_rate"],
            )
            assert m["mean_reward"] == pytest.approx(t["mean_reward"], abs=1e-4)
        # Validation scores (held-out episodes) agree, and so the kept best policy.
        assert result.best_scores[index] == pytest.approx(single.best_score)
        _, _, extra = read_policy(run / "learners" / str(index) / "best")
        assert extra["point"] == GRID.points()[index]
        assert extra["iteration"] == result.best_iterations[index]
    # The two seeds really are different learners.
    a, b = (_learner(result.params, i) for i in (0, 1))
    assert any(
        not np.allclose(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


def test_sweep_files(swept):
    run, result = swept
    summary = json.loads((run / "sweep.json").read_text())
    assert summary["completed"] and summary["iterations"] == ITERATIONS
    assert [r["point"] for r in summary["results"]] == GRID.points()
    assert [r["best_score"] for r in summary["results"]] == result.best_scores
    table = (run / "results.md").read_text()
    assert "| 1 | seed=1 lr_scale=2 entropy_coef=0.01 reward.collision_penalty=-5 |" in table
    records = _records(run)
    iterations = [r for r in records if "validation" not in r]
    assert sorted({(r["iteration"], r["learner"]) for r in iterations}) == [
        (i, learner) for i in range(1, ITERATIONS + 1) for learner in range(GRID.size)
    ]
    validations = [r for r in records if "validation" in r]
    assert {r["learner"] for r in validations} == set(range(GRID.size))
    for index in range(GRID.size):
        final, config, _ = read_policy(run / "learners" / str(index) / "final")
        assert config == point_config(CONFIG, GRID.points()[index])
        np.testing.assert_array_equal(
            jax.tree.leaves(final)[0], jax.tree.leaves(_learner(result.params, index))[0]
        )


@pytest.mark.parametrize("stop", [2, 3])  # at the stage boundary, and inside stage 2
def test_resume_is_bit_exact(swept, tmp_path, stop):
    run, result = swept
    part = tmp_path / "run"
    first = train_sweep(CONFIG, GRID, part, progress=False, max_iterations=stop, log=quiet)
    assert not first.completed and first.iterations == stop
    again = train_sweep(CONFIG, GRID, part, resume=True, progress=False, log=quiet)
    assert again.completed and again.best_scores == result.best_scores
    for x, y in zip(jax.tree.leaves(again.params), jax.tree.leaves(result.params), strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    drop = {"wall_s", "robot_steps_per_s"}
    strip = lambda rs: [{k: v for k, v in r.items() if k not in drop} for r in rs]
    assert strip(_records(part)) == strip(_records(run))


def test_command_line_runs_and_resumes_a_sweep(swept, tmp_path, helpers, monkeypatch):
    import rvojax.training.cli as cli

    run, result = swept
    # --preset smoke resolves to this module's config, whose programs are compiled.
    monkeypatch.setattr(cli, "preset", lambda name: CONFIG)
    out = tmp_path / "cli"
    sweep_flags = [f"--sweep={item}" for item in ITEMS]
    code, text, err = helpers.run_main(
        [*helpers.SMOKE, *sweep_flags, "--out", out, "--max-iterations", 3]
    )
    assert code == 0, err
    assert "2 learners" in text and f"--resume {out}" in text
    code, text, err = helpers.run_main(["--resume", out, "--no-progress"])
    assert code == 0, err
    assert "finished after 4 iterations" in text
    table = (out / "results.md").read_text()
    assert table == (run / "results.md").read_text()
    assert not math.isinf(result.best_scores[0])


def test_a_sweep_that_hands_over_final_policies_writes_no_best(swept, tmp_path):
    """``validation.keep = "final"``: every learner is still validated, as in the sweep
    that keeps its best, but only final/ policies are written."""
    config = dataclasses.replace(
        CONFIG, validation=dataclasses.replace(CONFIG.validation, keep="final")
    )
    run = tmp_path / "run"
    result = train_sweep(config, GRID, run, progress=False, log=quiet)
    assert result.best_scores == swept[1].best_scores
    for index in range(GRID.size):
        learner = run / "learners" / str(index)
        assert (learner / "final").is_dir() and not (learner / "best").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--sweep", "seeds=0:2", "--devices", "2"], "--sweep trains on one device"),
        (["--sweep", "temperature=1"], "sweep axis 'temperature' unknown"),
        (["--sweep", "seeds=2:1"], "--sweep seeds=2:1: no values"),
    ],
)
def test_command_line_refuses_bad_sweeps(tmp_path, helpers, argv, message):
    code, _, err = helpers.run_main([*helpers.SMOKE, *argv, "--out", tmp_path / "x"])
    assert code == 2
    assert message in helpers.single_error_line(err)
    assert not (tmp_path / "x").exists()


def test_resume_of_a_sweep_takes_no_new_grid(swept, helpers):
    run, _ = swept
    code, _, err = helpers.run_main(["--resume", run, "--sweep", "seeds=0:3"])
    assert code == 2
    assert "drop --sweep" in helpers.single_error_line(err)
