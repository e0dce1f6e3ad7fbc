"""The training driver and CLI end to end on the smoke preset: run directory contents,
bit-exact resume (stopped mid-stage and at a stage boundary), refusals with exit code 2,
divergence with exit code 3 keeping the last good files, --help and --print-config."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import runpy
import shutil
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvojax.train as train_module
from rvojax.checkpoint import (
    load_policy,
    read_checkpoint_record,
    read_policy,
    restore_training_checkpoint,
    save_training_checkpoint,
)
from rvojax.config import Leg, SelectionConfig, TrainConfig, smoke_config
from rvojax.networks import init_params
from rvojax.ppo import init_train_state
from rvojax.serialization import from_dict
from rvojax.train import TrainingDiverged, build_parser, main, train
from rvojax.validation import ConfigError

SMOKE = ["--preset", "smoke", "--no-progress"]
ROOT = Path(__file__).resolve().parent.parent
# Everything in an iteration record that does not depend on the wall clock.
TIMING = {"wall_s", "robot_steps_per_s"}


# Programs rebuilt from scratch (determinism, resume) are compiled once per module.
pytestmark = pytest.mark.usefixtures("persistent_compilation_cache")


def run_main(argv):
    """``main(argv)`` with stdout and stderr captured: ``(code, out, err)``."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def read_metrics(run):
    lines = (run / "metrics.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert all(isinstance(r, dict) for r in records)
    iterations = [r for r in records if "validation" not in r and "selection" not in r]
    validations = [r for r in records if "validation" in r]
    return iterations, validations


def selection_record(run):
    """The one ``selection`` record of a run's log."""
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    (selection,) = [r["selection"] for r in records if "selection" in r]
    return selection


def final_params(run, which="final"):
    return read_policy(run / which)[0]


def assert_same_params(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb, strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def assert_same_history(run, reference):
    """The same iteration records (timings aside) and validation results."""
    got, got_val = read_metrics(run)
    want, want_val = read_metrics(reference)
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING} for r in rs]
    assert strip(got) == strip(want)
    strip_val = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]
    assert strip_val(got_val) == strip_val(want_val)


def snapshot(directory):
    """``{relative path: sha256}`` of every file below ``directory``."""
    return {
        str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(directory.rglob("*"))
        if p.is_file()
    }


# ------------------------------------------------------------------ runs


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def reference(runs):
    """One uninterrupted smoke run through the CLI."""
    run = runs / "reference"
    code, out, err = run_main([*SMOKE, "--out", run])
    return run, code, out, err


@pytest.fixture(scope="module")
def stopped_at_boundary(runs):
    """The smoke run stopped by ``train(max_iterations=2)``, exactly where stage 1 ends;
    with a pristine copy for the divergence test."""
    run = runs / "boundary"
    messages = []
    result = train(smoke_config(), run, progress=False, max_iterations=2, log=messages.append)
    copy = runs / "boundary-copy"
    shutil.copytree(run, copy)
    return run, copy, result, messages


def test_smoke_end_to_end(reference):
    run, code, out, err = reference
    assert code == 0, err
    assert "finished after 4 iterations" in out and str(run / "best" / "policy.npz") in out
    assert "Traceback" not in err
    stored = json.loads((run / "config.json").read_text())
    assert from_dict(TrainConfig, stored) == smoke_config()
    iterations, validations = read_metrics(run)
    assert [r["iteration"] for r in iterations] == [1, 2, 3, 4]
    assert [(r["stage"], r["robots"]) for r in iterations] == [(0, 2), (0, 2), (1, 3), (1, 3)]
    for r in iterations:
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "mean_reward"):
            assert np.isfinite(r[key]), key
        assert r["update_epochs"] >= 1 and r["samples"] > 0
        assert r["env_steps"] == r["iteration"] * 4 * 16  # num_envs x rollout_steps
    # Stage 2 runs its own simulator settings: 8-step episodes, so each of the 4
    # environments ends at least two per 16-step rollout.
    for r in iterations[2:]:
        assert r["episodes"] >= 8 and r["mean_episode_length"] <= 8
    # Validation every 2 iterations (and at each stage end), on 3 robots.
    assert [v["iteration"] for v in validations] == [2, 4]
    for v in validations:
        result = v["validation"]["3"]
        assert 0.0 <= result["success_rate"] <= 1.0 and 0.0 <= result["collision_rate"] <= 1.0
        assert v["score"] == result["success_rate"] and isinstance(v["best"], bool)
    assert validations[0]["best"]  # the first validation is always the best so far
    # Checkpoints (the last two) and both policies.
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["3", "4"]
    step, record = read_checkpoint_record(run / "checkpoints")
    assert step == 4 and record["iteration"] == 4 and record["leg"] == 2
    best, final = load_policy(run), load_policy(run / "final")
    assert best.config == final.config == smoke_config()
    assert best.extra["iteration"] in (2, 4) and "validation" in best.extra
    assert final.extra == {"iteration": 4, "candidate": 0}
    assert best.extra["candidate"] == 0 and best.extra["seed"] == 0
    assert all(r["candidate"] == 0 for r in iterations + validations)
    assert not (run / "candidates").exists()  # no selection, nothing extra kept


def test_policies_hold_the_parameter_average(reference):
    """The smoke preset averages parameters (ema_decay 0.5): the final policy is the
    last checkpoint's moving average, not the learner's own parameters."""
    run = reference[0]
    config = smoke_config()
    learner = init_train_state(
        config.ppo, init_params(config.network, jax.random.key(0), config.kappa)
    )
    template = train_module._leg_template(config, config.legs[-1], learner)
    runner, _ = restore_training_checkpoint(run / "checkpoints", template)
    assert_same_params(final_params(run), jax.device_get(runner.train_state.ema_params))
    own = jax.tree.leaves(jax.device_get(runner.train_state.params))
    assert any(
        not np.array_equal(a, b)
        for a, b in zip(own, jax.tree.leaves(final_params(run)), strict=True)
    )


def test_resume_mid_stage_is_bit_exact(reference, runs):
    """Stop after iteration 1 (inside stage 1) with --max-iterations, resume, and end
    exactly where the uninterrupted run ended."""
    run = runs / "mid"
    code, out, err = run_main([*SMOKE, "--out", run, "--max-iterations", 1])
    assert code == 0, err
    assert "stopped after 1 iterations" in out
    step, record = read_checkpoint_record(run / "checkpoints")
    assert (step, record["leg"], record["leg_iteration"]) == (1, 0, 1)
    assert read_policy(run / "final")[2] == {
        "iteration": 1,
        "candidate": 0,
        "stopped_early": True,
    }
    code, out, err = run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "finished after 4 iterations" in out
    assert_same_params(final_params(run), final_params(reference[0]))
    assert_same_params(final_params(run, "best"), final_params(reference[0], "best"))
    assert_same_history(run, reference[0])


def test_resume_after_a_kill_between_checkpoints(reference, runs):
    """A run killed after logging iterations its last checkpoint does not hold (the last
    line cut short mid-write): the resumed run drops those records and logs them again,
    once."""
    run = runs / "killed"
    code, _, err = run_main([*SMOKE, "--out", run, "--max-iterations", 1])
    assert code == 0, err
    log = run / "metrics.jsonl"
    lines = log.read_text().splitlines()
    # What iteration 2 would have written before the kill (not checkpointed).
    ghost = {**json.loads(lines[0]), "iteration": 2, "mean_reward": 123.0}
    log.write_text("\n".join([*lines, json.dumps(ghost), json.dumps(ghost)[:25]]))
    code, _, err = run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert_same_history(run, reference[0])
    assert_same_params(final_params(run), final_params(reference[0]))


def test_resume_at_stage_boundary_is_bit_exact(reference, stopped_at_boundary):
    run, _, result, messages = stopped_at_boundary
    assert not result.completed and result.iterations == 2 and result.run_dir == run
    assert 0.0 <= result.best_score <= 1.0
    assert any("stage 1/2" in m for m in messages)
    step, record = read_checkpoint_record(run / "checkpoints")
    assert (step, record["leg"], record["leg_iteration"]) == (2, 1, 0)
    code, out, err = run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "stage 2/2" in out and "stage 1/2" not in out  # stage 1 is not rerun
    assert_same_params(final_params(run), final_params(reference[0]))
    assert_same_history(run, reference[0])


def test_time_limit_stops_with_a_checkpoint(runs):
    run = runs / "timed"
    code, out, err = run_main([*SMOKE, "--out", run, "--max-minutes", "1e-6"])
    assert code == 0, err
    assert "time limit" in out and "stopped after 1 iterations" in out
    assert read_checkpoint_record(run / "checkpoints")[0] == 1
    assert read_policy(run / "final")[2]["stopped_early"]


def test_resume_of_a_record_that_counts_stages(reference, runs, stopped_at_boundary):
    """Checkpoints written before candidate selection recorded ``stage`` and
    ``stage_iteration`` (then the same as legs); they still resume bit-exactly."""
    run = runs / "old-record"
    shutil.copytree(stopped_at_boundary[1], run)
    step, record = read_checkpoint_record(run / "checkpoints")
    config = smoke_config()
    learner = train_module._fresh_train_state(config, train_module._learner_key(config, 0))
    template = train_module._leg_template(config, config.legs[0], learner)
    runner, _ = restore_training_checkpoint(run / "checkpoints", template)
    old = {k: v for k, v in record.items() if k not in ("leg", "leg_iteration", "candidate_scores")}
    old.update(stage=record["leg"], stage_iteration=record["leg_iteration"])
    shutil.rmtree(run / "checkpoints" / str(step))
    save_training_checkpoint(run / "checkpoints", step, runner, old)
    code, out, err = run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "stage 2/2" in out and "stage 1/2" not in out
    assert_same_params(final_params(run), final_params(reference[0]))


# ------------------------------------------------------------------ candidate selection

# Three candidates through stage 1 of the smoke curriculum, the chosen one through stage 2.
SELECTION = SelectionConfig(candidates=3, stages=1)


def selection_config(seed=0):
    return smoke_config(seed=seed, selection=SELECTION)


@pytest.fixture(scope="module")
def selected(runs):
    """A selection run whose choice is forced to candidate 1 (the smoke preset's 2-episode
    validation often ties, and the first of equals would be candidate 0), and the plain
    runs of the candidates' seeds 0 and 1."""
    return forced_selection_runs(runs, "selected", selection_config(), smoke_config(seed=1))


def forced_selection_runs(runs, name, config, seed1_config):
    """``config`` run with its choice forced to candidate 1, and ``seed1_config``'s plain
    run: ``(run, result, messages, seed1 run)``."""
    patch = pytest.MonkeyPatch()
    patch.setattr(train_module, "_chosen_candidate", lambda scores: 1)
    try:
        run = runs / name
        messages = []
        result = train(config, run, progress=False, log=messages.append)
        seed1 = runs / f"{name}-seed1"
        train(seed1_config, seed1, progress=False, log=lambda _: None)
    finally:
        patch.undo()
    return run, result, messages, seed1


def test_selection_legs_and_choice_rule():
    config = selection_config()
    assert config.legs == (Leg(0, 0), Leg(1, 0), Leg(2, 0), Leg(None, 1))
    assert config.total_iterations == 4 * 2
    assert smoke_config().legs == (Leg(0, 0), Leg(0, 1))
    assert train_module._chosen_candidate([0.2, 0.7, 0.5]) == 1
    assert train_module._chosen_candidate([0.5, 0.3, 0.5]) == 0  # the first of equals


def test_candidates_are_their_seeds_runs_and_the_chosen_one_continues(
    reference, selected, monkeypatch
):
    """Candidate c trains exactly as the plain run of seed c does up to the selection; the
    chosen candidate (1) then continues exactly as seed 1's own run, so the selection run
    ends with that run's parameters."""
    run, result, messages, seed1 = selected
    assert result.completed and result.iterations == 8
    iterations, validations = read_metrics(run)
    assert [r["iteration"] for r in iterations] == list(range(1, 9))
    assert [r["candidate"] for r in iterations] == [0, 0, 1, 1, 2, 2, 1, 1]
    assert [r["stage"] for r in iterations] == [0, 0, 0, 0, 0, 0, 1, 1]
    # The run's env-step count is over every candidate.
    assert [r["env_steps"] for r in iterations] == [64 * i for i in range(1, 9)]
    plain = lambda rs: [
        {k: v for k, v in r.items() if k not in TIMING | {"iteration", "env_steps", "candidate"}}
        for r in rs
    ]
    ref_iterations, _ = read_metrics(reference[0])
    seed1_iterations, _ = read_metrics(seed1)
    assert plain(iterations[0:2]) == plain(ref_iterations[0:2])
    assert plain(iterations[2:4]) == plain(seed1_iterations[0:2])
    assert plain(iterations[6:8]) == plain(seed1_iterations[2:4])
    assert plain(iterations[4:6]) != plain(iterations[0:2])  # seed 2 is another draw
    assert_same_params(final_params(run), final_params(seed1))
    # Every candidate's learner is kept; the record names the scores and the choice.
    assert sorted(p.name for p in (run / "candidates").iterdir()) == ["0", "1", "2"]
    selection = selection_record(run)
    at_selection = {v["candidate"]: v["score"] for v in validations if v["iteration"] in (2, 4, 6)}
    assert selection == {
        "scores": [at_selection[0], at_selection[1], at_selection[2]],
        "seeds": [0, 1, 2],
        "chosen": 1,
    }
    assert [v["candidate"] for v in validations] == [0, 1, 2, 1]
    assert any("candidate 2/3 (seed 1)" in m for m in messages)
    assert read_policy(run / "final")[2] == {"iteration": 8, "candidate": 1}
    best = read_policy(run / "best")[2]
    assert best["seed"] == best["candidate"] and best["score"] == max(
        v["score"] for v in validations
    )


def test_selection_uses_the_highest_validation_score(runs):
    """Unforced, the run chooses the candidate with the highest recorded score."""
    run = runs / "selected-unforced"
    messages = []
    train(selection_config(), run, progress=False, log=messages.append)
    selection = selection_record(run)
    scores = selection["scores"]
    assert selection["chosen"] == scores.index(max(scores))
    iterations, _ = read_metrics(run)
    assert {r["candidate"] for r in iterations[6:]} == {selection["chosen"]}


@pytest.mark.parametrize("stop", [3, 6])
def test_resume_within_selection_is_bit_exact(selected, runs, monkeypatch, stop):
    """Stopped inside candidate 2's stage (3) or exactly at the selection (6, so the
    resumed run restores the chosen learner from candidates/), resumed, and equal to the
    uninterrupted selection run."""
    monkeypatch.setattr(train_module, "_chosen_candidate", lambda scores: 1)
    run = runs / f"selected-stop{stop}"
    train(selection_config(), run, progress=False, max_iterations=stop, log=lambda _: None)
    step, record = read_checkpoint_record(run / "checkpoints")
    assert step == stop and len(record["candidate_scores"]) == stop // 2
    messages = []
    result = train(selection_config(), run, resume=True, progress=False, log=messages.append)
    assert result.completed and result.iterations == 8
    assert all("candidate 1/3" not in m for m in messages)  # finished legs are not rerun
    assert_same_params(final_params(run), final_params(selected[0]))
    assert_same_history(run, selected[0])


# Chosen 2 iterations into stage 2 (of 3 here): candidate c runs iterations 4c+1..4c+4,
# the chosen one iteration 13, stage 2's last.
def inside_stage_config(seed=0, extra=2):
    base = smoke_config()
    stages = (base.stages[0], dataclasses.replace(base.stages[1], iterations=3))
    selection = SelectionConfig(3, 1, extra_iterations=extra) if extra else SelectionConfig()
    return smoke_config(seed=seed, stages=stages, selection=selection)


@pytest.fixture(scope="module")
def selected_inside(runs):
    """A selection inside stage 2 forced to candidate 1, and seed 1's plain run."""
    return forced_selection_runs(
        runs, "selected-inside", inside_stage_config(), inside_stage_config(seed=1, extra=0)
    )


def test_chosen_inside_a_stage_continues_its_own_environments(selected_inside):
    """The chosen candidate goes on from its own environments and key, so its iterations
    are exactly those of its seed's plain run, also across the selection."""
    run, result, messages, seed1 = selected_inside
    assert result.completed and result.iterations == 13
    iterations, validations = read_metrics(run)
    assert [r["candidate"] for r in iterations] == [0] * 4 + [1] * 4 + [2] * 4 + [1]
    assert [r["stage"] for r in iterations] == [0, 0, 1, 1] * 3 + [1]
    assert [r["env_steps"] for r in iterations] == [64 * i for i in range(1, 14)]
    plain = lambda rs: [
        {k: v for k, v in r.items() if k not in TIMING | {"iteration", "env_steps", "candidate"}}
        for r in rs
    ]
    seed1_iterations, _ = read_metrics(seed1)
    assert plain(iterations[4:8] + iterations[12:]) == plain(seed1_iterations)
    assert_same_params(final_params(run), final_params(seed1))
    # The candidates are validated where they stop (iterations 4, 8, 12) and chosen there.
    at_selection = {v["candidate"]: v["score"] for v in validations if v["iteration"] in (4, 8, 12)}
    assert selection_record(run)["scores"] == [at_selection[c] for c in range(3)]
    assert any("iterations 1-2 of 3, candidate 3/3" in m for m in messages)
    assert any("iterations 3-3 of 3, candidate 2/3" in m for m in messages)


@pytest.mark.parametrize("stop", [11, 12])
def test_resume_inside_the_selection_stage_is_bit_exact(selected_inside, runs, monkeypatch, stop):
    """Stopped inside candidate 3's part of stage 2 (11) or exactly at the selection (12,
    so the resumed run restores the chosen runner from candidates/), resumed, and equal to
    the uninterrupted run."""
    monkeypatch.setattr(train_module, "_chosen_candidate", lambda scores: 1)
    run = runs / f"selected-inside-stop{stop}"
    config = inside_stage_config()
    train(config, run, progress=False, max_iterations=stop, log=lambda _: None)
    result = train(config, run, resume=True, progress=False, log=lambda _: None)
    assert result.completed and result.iterations == 13
    assert_same_params(final_params(run), final_params(selected_inside[0]))
    assert_same_history(run, selected_inside[0])


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        (dict(selection=SelectionConfig(2, 2)), r"selection.stages must be in \[1, 1\]"),
        (dict(selection=SelectionConfig(2, 1), seed=2**32 - 1), "seed \\+ selection.candidates"),
        (dict(selection=SelectionConfig(2, 1, 2)), r"extra_iterations must be in \[0, 1\]"),
    ],
)  # fmt: skip
def test_bad_selection_configs(changes, pattern):
    with pytest.raises(ConfigError, match=pattern):
        smoke_config(**changes)


# ------------------------------------------------------------------ refusals


def test_refuses_a_directory_holding_a_run(reference, tmp_path):
    run = reference[0]
    before = snapshot(run)
    code, _, err = run_main([*SMOKE, "--out", run])
    assert code == 2
    assert err.startswith("error: ") and "already holds a run" in err and "--resume" in err
    assert snapshot(run) == before
    # Checkpoints alone (no config.json) also mark a run.
    partial = tmp_path / "partial"
    shutil.copytree(run / "checkpoints", partial / "checkpoints")
    code, _, err = run_main([*SMOKE, "--out", partial])
    assert code == 2 and "already holds a run" in err
    assert not (partial / "config.json").exists()


def _single_error_line(err):
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_refuses_a_run_another_process_is_training(reference, tmp_path):
    """A live process's lock refuses a second trainer (exit 2, nothing touched); the lock
    of a process that is gone (a killed run) is taken over, and released at the end."""
    import subprocess

    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run / ".lock").write_text(str(other.pid))
        before = snapshot(run)
        code, _, err = run_main(["--resume", run, "--no-progress"])
        assert code == 2
        line = _single_error_line(err)
        assert f"being trained by process {other.pid}" in line and ".lock" in line
        assert snapshot(run) == before
    finally:
        other.kill()
        other.wait()
    # The same lock, its process now gone: the resume goes ahead.
    code, _, err = run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert not (run / ".lock").exists()
    assert not (reference[0] / ".lock").exists()  # a finished run leaves no lock


def test_resume_missing_run(tmp_path):
    missing = tmp_path / "nowhere"
    code, _, err = run_main(["--resume", missing, "--no-progress"])
    assert code == 2
    line = _single_error_line(err)
    assert str(missing) in line and "no training checkpoint" in line
    assert not missing.exists()


@pytest.mark.parametrize("part", ["record", "state"])
def test_resume_corrupt_checkpoint(reference, tmp_path, part):
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    damaged = 0
    for step in ("3", "4"):
        for path in (run / "checkpoints" / step / part).rglob("*"):
            if path.is_file() and path.stat().st_size > 0:
                path.write_bytes(b"\x00garbage" * 8)
                damaged += 1
    assert damaged
    code, _, err = run_main(["--resume", run, "--no-progress"])
    assert code == 2
    assert str(run) in _single_error_line(err)


@pytest.mark.parametrize(
    "flags",
    [
        ["--seed", "3"],
        ["--set", "ppo.actor_lr=1e-4"],
        ["--out", "elsewhere"],
        ["--num-envs", "8"],
        ["--rollout-steps", "8"],
        ["--max-minutes", "5"],
    ],
)
def test_resume_refuses_config_flags(reference, flags):
    run = reference[0]
    before = snapshot(run)
    code, _, err = run_main(["--resume", run, *flags])
    assert code == 2
    line = _single_error_line(err)
    assert "--resume uses the stored config" in line and flags[0] in line
    assert snapshot(run) == before


@pytest.mark.parametrize(
    ("flags", "pattern"),
    [
        (["--set", "ppo.bogus=1"], "PPOConfig has no field 'bogus'"),
        (["--set", "seed"], "FIELD=VALUE"),
        (["--set", "ppo.num_envs=0"], "PPOConfig.num_envs"),
        (["--set", 'stages=[{"num_robots": 2, "bogus": 1}]'], "bogus"),
        (["--set", 'stages=[{"num_robots": "two"}]'], "num_robots"),
        (["--seed", "-1"], "TrainConfig.seed"),
        (["--num-envs", "0"], "PPOConfig.num_envs"),
    ],
)
def test_bad_config_flags(tmp_path, flags, pattern):
    code, _, err = run_main([*SMOKE, "--out", tmp_path / "run", *flags])
    assert code == 2
    assert pattern in _single_error_line(err)
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ divergence


def test_divergence_keeps_the_last_good_state(stopped_at_boundary, monkeypatch):
    """NaN observations from the start of stage 2 (a simulator gone wrong): exit code 3,
    and the checkpoint, best policy and metrics of iteration 2 stay as they were."""
    _, run, _, _ = stopped_at_boundary
    real_init_runner = train_module.init_runner

    def poisoned(*args, **kwargs):
        runner = real_init_runner(*args, **kwargs)
        return runner.replace(obs=runner.obs.replace(proprio=runner.obs.proprio * jnp.nan))

    monkeypatch.setattr(train_module, "init_runner", poisoned)
    kept = {name: snapshot(run / name) for name in ("checkpoints", "best", "final")}
    metrics_before = (run / "metrics.jsonl").read_text()
    code, _, err = run_main(["--resume", run, "--no-progress"])
    assert code == 3
    line = _single_error_line(err)
    assert "NaN/Inf at iteration 3" in line and "is kept" in line
    for name, files in kept.items():
        assert snapshot(run / name) == files, name
    assert read_checkpoint_record(run / "checkpoints")[0] == 2
    assert (run / "metrics.jsonl").read_text() == metrics_before
    # The Python API raises the exception itself.
    with pytest.raises(TrainingDiverged, match="NaN/Inf"):
        train(smoke_config(), run, resume=True, progress=False, log=lambda _: None)
    assert read_checkpoint_record(run / "checkpoints")[0] == 2


# ------------------------------------------------------------------ CLI surface


EXPECTED_FLAGS = {
    "--preset",
    "--out",
    "--resume",
    "--seed",
    "--max-minutes",
    "--num-envs",
    "--rollout-steps",
    "--set",
    "--max-iterations",
    "--print-config",
    "--no-progress",
    "--tensorboard",
}


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    parser_flags = {
        option
        for action in build_parser()._actions
        for option in action.option_strings
        if option.startswith("--") and option != "--help"
    }
    assert parser_flags == EXPECTED_FLAGS
    for action in build_parser()._actions:
        assert action.help and len(action.help) > 10, action.option_strings
    for flag in EXPECTED_FLAGS:
        assert flag in text, flag
    for word in ("default", "paper", "smoke", "FIELD=VALUE", "ppo.actor_lr", "--resume"):
        assert word in text


def test_train_py_front(capsys, monkeypatch):
    """``python train.py`` runs rvojax.train.main."""
    monkeypatch.setattr(sys, "argv", ["train.py", "--preset", "smoke", "--print-config"])
    with pytest.raises(SystemExit) as info:
        runpy.run_path(str(ROOT / "train.py"), run_name="__main__")
    assert info.value.code == 0
    assert from_dict(TrainConfig, json.loads(capsys.readouterr().out)) == smoke_config()


def test_print_config(reference):
    code, out, _ = run_main(
        ["--preset", "smoke", "--print-config", "--seed", 5, "--num-envs", 3,
         "--set", "network.actor_hidden=[8, 8]", "--set", "max_minutes=2"]
    )  # fmt: skip
    assert code == 0
    base = smoke_config(seed=5, max_minutes=2.0)
    expected = dataclasses.replace(
        base,
        ppo=dataclasses.replace(base.ppo, num_envs=3),
        network=dataclasses.replace(base.network, actor_hidden=(8, 8)),
    )
    assert from_dict(TrainConfig, json.loads(out)) == expected
    # With --resume, the stored config of that run.
    code, out, _ = run_main(["--resume", reference[0], "--print-config"])
    assert code == 0 and from_dict(TrainConfig, json.loads(out)) == smoke_config()
    code, out, _ = run_main(["--preset", "paper", "--print-config"])
    assert code == 0 and json.loads(out)["name"] == "paper"
