"""The training driver end to end on the smoke preset: the run directory's contents,
bit-exact resume (stopped mid-stage, at a stage boundary, killed as a real process,
inside candidate selection), restarts of a run stopped before its first checkpoint,
the fallback past damaged checkpoints, and write failures and divergence ending in one
error that keeps the last good checkpoint."""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rvojax.training.legs as legs_module
from rvojax.config import SelectionConfig, TrainConfig, smoke_config
from rvojax.policy import load_policy, read_policy
from rvojax.serialization import from_dict
from rvojax.training import TrainingDiverged, selection, train
from rvojax.training.checkpoints import (
    checkpoint_steps,
    read_checkpoint_record,
    restore_training_checkpoint,
    save_training_checkpoint,
)
from rvojax.training.metrics_log import MetricsLog

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def h(helpers):
    return helpers


def quiet(_):
    pass


@pytest.fixture(scope="module")
def stopped_at_boundary(runs, reference):
    """The smoke run stopped by ``train(max_iterations=2)``, exactly where stage 1 ends;
    with a pristine copy for the divergence test."""
    run = runs / "boundary"
    messages = []
    result = train(smoke_config(), run, progress=False, max_iterations=2, log=messages.append)
    copy = runs / "boundary-copy"
    shutil.copytree(run, copy)
    return run, copy, result, messages


# ------------------------------------------------------------------------- runs


def test_smoke_end_to_end(reference, h):
    run, code, out, err = reference
    assert code == 0, err
    assert "finished after 4 iterations" in out and str(run / "best" / "policy.npz") in out
    assert "Traceback" not in err
    stored = json.loads((run / "config.json").read_text())
    assert from_dict(TrainConfig, stored) == smoke_config()
    iterations, validations = h.read_metrics(run)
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
        # The score is a mean over the one validation setting (another computation).
        np.testing.assert_allclose(v["score"], result["success_rate"], rtol=1e-12)
        assert isinstance(v["best"], bool)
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
    assert not (run / ".lock").exists()  # a finished run leaves no lock


def test_policies_hold_the_parameter_average(reference, h):
    """The smoke preset averages parameters (ema_decay 0.5): the final policy is the
    last checkpoint's moving average, not the learner's own parameters."""
    run = reference[0]
    config = smoke_config()
    learner = selection.fresh_train_state(config, selection.learner_key(config, 0))
    template = legs_module.leg_template(config, config.legs[-1], learner)
    runner, _ = restore_training_checkpoint(run / "checkpoints", template)
    h.assert_same_params(h.final_params(run), jax.device_get(runner.train_state.ema_params))
    own = jax.tree.leaves(jax.device_get(runner.train_state.params))
    assert any(
        not np.array_equal(a, b)
        for a, b in zip(own, jax.tree.leaves(h.final_params(run)), strict=True)
    )


def test_resume_mid_stage_after_a_kill_between_checkpoints(reference, runs, h):
    """Stop after iteration 1 (inside stage 1) with --max-iterations; then, as if killed
    after logging iterations the checkpoint does not hold (the last line cut short
    mid-write), resume: the resumed run drops those records, logs them again once, and
    ends exactly where the uninterrupted run ended."""
    run = runs / "mid"
    code, out, err = h.run_main([*h.SMOKE, "--out", run, "--max-iterations", 1])
    assert code == 0, err
    assert "stopped after 1 iterations" in out and f"--resume {run}" in out
    step, record = read_checkpoint_record(run / "checkpoints")
    assert (step, record["leg"], record["leg_iteration"]) == (1, 0, 1)
    assert read_policy(run / "final")[2] == {"iteration": 1, "candidate": 0, "stopped_early": True}
    log = run / "metrics.jsonl"
    lines = log.read_text().splitlines()
    ghost = {**json.loads(lines[0]), "iteration": 2, "mean_reward": 123.0}
    log.write_text("\n".join([*lines, json.dumps(ghost), json.dumps(ghost)[:25]]))
    code, out, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "finished after 4 iterations" in out
    h.assert_same_run(run, reference[0])


def test_resume_at_stage_boundary_is_bit_exact(reference, stopped_at_boundary, h):
    run, _, result, messages = stopped_at_boundary
    assert not result.completed and result.iterations == 2 and result.run_dir == run
    assert 0.0 <= result.best_score <= 1.0
    assert any("stage 1/2" in m for m in messages)
    step, record = read_checkpoint_record(run / "checkpoints")
    assert (step, record["leg"], record["leg_iteration"]) == (2, 1, 0)
    code, out, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "stage 2/2" in out and "stage 1/2" not in out  # stage 1 is not rerun
    h.assert_same_run(run, reference[0])


def test_time_limit_stops_with_a_checkpoint(runs, h):
    run = runs / "timed"
    code, out, err = h.run_main([*h.SMOKE, "--out", run, "--max-minutes", "1e-6"])
    assert code == 0, err
    assert "time limit" in out and "stopped after 1 iterations" in out
    # No validation ran: the line names the policy that exists.
    assert str(run / "final" / "policy.npz") in out and not (run / "best").exists()
    assert read_checkpoint_record(run / "checkpoints")[0] == 1
    assert read_policy(run / "final")[2]["stopped_early"]


def test_a_run_that_hands_over_its_final_policy_writes_no_best(reference, runs, h):
    """``validation.keep = "final"``: validation still runs and is logged, but no best/
    is written, the last line and a policy lookup of the run name final/, and the
    training itself is the reference's, float for float."""
    run = runs / "keep-final"
    code, out, err = h.run_main([*h.SMOKE, "--out", run, "--set", "validation.keep=final"])
    assert code == 0, err
    assert str(run / "final" / "policy.npz") in out and not (run / "best").exists()
    _, validations = h.read_metrics(run)
    _, reference_validations = h.read_metrics(reference[0])
    assert [v["score"] for v in validations] == [v["score"] for v in reference_validations]
    h.assert_same_params(h.final_params(run), h.final_params(reference[0]))
    assert load_policy(run).extra == {"iteration": 4, "candidate": 0}


def test_a_finished_run_extended_equals_the_longer_run(reference, runs, h):
    """``--resume --extend-iterations 2`` of the finished smoke run goes on inside its last
    stage, from the environments it ended with: the same floats as one uninterrupted run
    whose last stage is 2 iterations longer (the schedule's length is kept)."""
    base = smoke_config()
    longer = base.extended(2)
    assert longer.total_iterations == base.total_iterations + 2
    assert longer.ppo == base.ppo and longer.continues(base) and not base.continues(longer)
    straight = runs / "longer"
    train(longer, straight, progress=False, log=quiet)
    extended = runs / "extended"
    shutil.copytree(reference[0], extended)
    code, out, err = h.run_main(["--resume", extended, "--extend-iterations", "2", "--no-progress"])
    assert code == 0, err
    assert "extended: 2 more iterations (6 in all)" in out and "finished after 6" in out
    h.assert_same_run(extended, straight)
    assert read_policy(extended / "final")[1] == longer  # config.json and policies: longer
    assert json.loads((extended / "config.json").read_text())["stages"][1]["iterations"] == 4


def test_a_restarted_stage_is_a_fine_tune_of_the_stage_before(runs, h):
    """A stage with ``restart_schedule`` trains as a second run fine-tuning the policy the
    first stage kept (its moving average) would, with fresh optimiser states and a
    schedule of its own: the same floats as a run whose first stage is empty (so its
    one stage draws the keys of stage 2) started from that policy by ``init_policy``;
    and a run resumed at the restart is the run that never stopped."""
    smoke = smoke_config()
    ppo = dataclasses.replace(smoke.ppo, anneal_lr=True, total_iterations=8)
    first, second = smoke.stages
    restarted = dataclasses.replace(second, restart_schedule=2)
    chained = smoke_config(ppo=ppo, stages=(first, restarted))
    assert [s.ppo(ppo).total_iterations for s in chained.stages] == [8, 2]
    assert "a fresh learner on a 2-iteration schedule" in restarted.describe()
    run, head, tuned = runs / "restarted", runs / "restart-head", runs / "restart-tuned"
    train(chained, run, progress=False, log=quiet)
    train(chained, head, progress=False, max_iterations=2, log=quiet)  # stage 1 alone
    empty_first = dataclasses.replace(first, iterations=0)
    fine_tune = dataclasses.replace(
        chained, init_policy=str(head / "final"), stages=(empty_first, restarted)
    )
    train(fine_tune, tuned, progress=False, log=quiet)
    h.assert_same_params(h.final_params(run), h.final_params(tuned))
    # The learner itself differs from its average (decay 0.5): the restart starts from
    # the average, as a fine-tune of the kept policy does.
    learner = selection.fresh_train_state(chained, selection.learner_key(chained, 0))
    template = legs_module.leg_template(chained, chained.legs[0], learner)
    at_boundary, _ = restore_training_checkpoint(head / "checkpoints", template)
    own = jax.tree.leaves(jax.device_get(at_boundary.train_state.params))
    kept = jax.tree.leaves(h.final_params(head))
    assert any(not np.array_equal(a, b) for a, b in zip(own, kept, strict=True))
    # Resumed at the boundary, the run restarts its learner from the checkpoint.
    train(chained, head, resume=True, progress=False, log=quiet)
    h.assert_same_run(head, run)


def test_a_capped_run_continues_with_a_new_limit(reference, runs, h):
    """A run its wall-time limit stopped resumes with ``--max-minutes`` (its new limit)
    and ends exactly as the run that never stopped."""
    run = runs / "capped"
    code, out, err = h.run_main([*h.SMOKE, "--out", run, "--max-minutes", "1e-6"])
    assert code == 0 and "time limit" in out, err
    code, out, err = h.run_main(["--resume", run, "--no-progress"])  # the old limit: spent
    assert code == 0 and "stopped after 2 iterations" in out, err
    code, out, err = h.run_main(["--resume", run, "--max-minutes", "600", "--no-progress"])
    assert code == 0 and "finished after 4 iterations" in out, err
    assert "wall-time limit 600 min in all" in out
    h.assert_same_params(h.final_params(run), h.final_params(reference[0]))
    h.assert_same_history(run, reference[0])


# Stopped at the stage boundary and resumed past its limit; inside stage 2, at it.
@pytest.mark.parametrize(("stop", "limit"), [(2, 1), (3, 3)])
def test_resume_at_its_iteration_limit_trains_nothing(reference, runs, stop, limit, h):
    """A run resumed with a ``--max-iterations`` it has already reached stops at once: no
    iteration is trained, logged or checkpointed, and its final policy stays; resumed
    without the limit it ends as the run that never stopped."""
    run = runs / f"at-limit-{stop}"
    code, out, err = h.run_main([*h.SMOKE, "--out", run, "--max-iterations", stop])
    assert code == 0 and f"stopped after {stop} iterations" in out, err
    log, steps = (run / "metrics.jsonl").read_text(), checkpoint_steps(run / "checkpoints")
    final = h.final_params(run)
    code, out, err = h.run_main(["--resume", run, "--max-iterations", limit, "--no-progress"])
    assert code == 0 and f"stopped after {stop} iterations" in out, err
    assert (run / "metrics.jsonl").read_text() == log
    assert checkpoint_steps(run / "checkpoints") == steps
    h.assert_same_params(h.final_params(run), final)
    assert read_policy(run / "final")[2]["stopped_early"]
    code, out, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0 and "finished after 4 iterations" in out, err
    h.assert_same_run(run, reference[0])


def test_resume_of_a_record_that_counts_stages(reference, runs, stopped_at_boundary, h):
    """Checkpoints written before candidate selection recorded ``stage`` and
    ``stage_iteration`` (then the same as legs); they still resume bit-exactly."""
    run = runs / "old-record"
    shutil.copytree(stopped_at_boundary[1], run)
    step, record = read_checkpoint_record(run / "checkpoints")
    config = smoke_config()
    learner = selection.fresh_train_state(config, selection.learner_key(config, 0))
    template = legs_module.leg_template(config, config.legs[0], learner)
    runner, _ = restore_training_checkpoint(run / "checkpoints", template)
    old = {k: v for k, v in record.items() if k not in ("leg", "leg_iteration", "candidate_scores")}
    old.update(stage=record["leg"], stage_iteration=record["leg_iteration"])
    shutil.rmtree(run / "checkpoints" / str(step))
    save_training_checkpoint(run / "checkpoints", step, runner, old)
    code, out, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "stage 2/2" in out and "stage 1/2" not in out
    h.assert_same_params(h.final_params(run), h.final_params(reference[0]))


def test_killed_training_process_resumes_bit_exactly(reference, runs, xla_cache, h):
    """``python train.py --preset smoke`` killed (SIGKILL) once its first checkpoint is
    committed, then ``--resume``d in a new process: the same policies and log as the
    uninterrupted run, and the resume prints no library warnings."""
    run = runs / "sigkill"
    env = {**os.environ, **xla_cache}
    front = [sys.executable, str(ROOT / "train.py")]
    child = subprocess.Popen(
        [*front, *h.SMOKE, "--out", str(run)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 600
    try:
        while not (run / "checkpoints" / "1").is_dir():
            assert child.poll() is None, child.communicate()
            assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
            time.sleep(0.005)
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        _, err = child.communicate()
    assert child.returncode == -signal.SIGKILL, f"the run ended before the kill: {err}"
    assert 1 <= checkpoint_steps(run / "checkpoints")[-1] < 4
    resumed = subprocess.run(
        [*front, "--resume", str(run), "--no-progress"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "finished after 4 iterations" in resumed.stdout
    # Orbax's absl warnings ("Given directory is read only", ...) stay quiet.
    assert "absl" not in resumed.stderr and "read only" not in resumed.stderr
    assert "Traceback" not in resumed.stderr
    h.assert_same_run(run, reference[0])


# ------------------------------------------------------------------ candidate selection

# Three candidates through stage 1 of the smoke curriculum, the chosen one through stage 2.
SELECTION = SelectionConfig(candidates=3, stages=1)


def selection_config(seed=0):
    return smoke_config(seed=seed, selection=SELECTION)


def force_choice(monkeypatch, seen=None):
    """Make the selection choose candidate 1 (the smoke preset's 2-episode validation
    often ties, and the first of equals would be candidate 0); record what it was given."""

    def choose(scores):
        if seen is not None:
            seen.append(list(scores))
        return 1

    monkeypatch.setattr(selection, "chosen_candidate", choose)


def forced_selection_runs(runs, name, config, seed1_config):
    """``config`` run with its choice forced to candidate 1, and ``seed1_config``'s plain
    run: ``(run, result, messages, seed1 run, scores the rule was given)``."""
    patch, seen = pytest.MonkeyPatch(), []
    force_choice(patch, seen)
    try:
        run = runs / name
        messages = []
        result = train(config, run, progress=False, log=messages.append)
        seed1 = runs / f"{name}-seed1"
        train(seed1_config, seed1, progress=False, log=quiet)
    finally:
        patch.undo()
    return run, result, messages, seed1, seen


@pytest.fixture(scope="module")
def selected(runs, reference):
    """A selection run forced to candidate 1, and the plain run of seed 1."""
    return forced_selection_runs(runs, "selected", selection_config(), smoke_config(seed=1))


def test_candidates_are_their_seeds_runs_and_the_chosen_one_continues(reference, selected, h):
    """Candidate c trains exactly as the plain run of seed c does up to the selection; the
    chosen candidate (1) then continues exactly as seed 1's own run, so the selection run
    ends with that run's parameters. The choice rule is given the recorded scores."""
    run, result, messages, seed1, seen = selected
    assert result.completed and result.iterations == 8
    iterations, validations = h.read_metrics(run)
    assert [r["iteration"] for r in iterations] == list(range(1, 9))
    assert [r["candidate"] for r in iterations] == [0, 0, 1, 1, 2, 2, 1, 1]
    assert [r["stage"] for r in iterations] == [0, 0, 0, 0, 0, 0, 1, 1]
    # The run's env-step count is over every candidate.
    assert [r["env_steps"] for r in iterations] == [64 * i for i in range(1, 9)]
    plain = lambda rs: h.strip_timing(rs, h.TIMING | {"iteration", "env_steps", "candidate"})
    ref_iterations, _ = h.read_metrics(reference[0])
    seed1_iterations, _ = h.read_metrics(seed1)
    assert plain(iterations[0:2]) == plain(ref_iterations[0:2])
    assert plain(iterations[2:4]) == plain(seed1_iterations[0:2])
    assert plain(iterations[6:8]) == plain(seed1_iterations[2:4])
    assert plain(iterations[4:6]) != plain(iterations[0:2])  # seed 2 is another draw
    h.assert_same_params(h.final_params(run), h.final_params(seed1))
    # Every candidate's learner is kept; the record names the scores and the choice.
    assert sorted(p.name for p in (run / "candidates").iterdir()) == ["0", "1", "2"]
    at_selection = {v["candidate"]: v["score"] for v in validations if v["iteration"] in (2, 4, 6)}
    scores = [at_selection[0], at_selection[1], at_selection[2]]
    assert h.selection_record(run) == {"scores": scores, "seeds": [0, 1, 2], "chosen": 1}
    assert seen and all(s == scores for s in seen)
    assert [v["candidate"] for v in validations] == [0, 1, 2, 1]
    assert any("candidate 2/3 (seed 1)" in m for m in messages)
    assert read_policy(run / "final")[2] == {"iteration": 8, "candidate": 1}
    best = read_policy(run / "best")[2]
    assert best["seed"] == best["candidate"]
    assert best["score"] == max(v["score"] for v in validations)


def test_resume_within_selection_is_bit_exact(selected, runs, monkeypatch, h):
    """Stopped inside candidate 2's stage (3); resumed and interrupted at the selection
    after candidate 3's learner was kept but before the checkpoint that scores it (the
    stale learner is dropped and kept again); resumed and stopped exactly at the selection
    (6, so the next session restores the chosen learner from candidates/); resumed to the
    end: equal to the uninterrupted selection run."""
    force_choice(monkeypatch)
    config, run = selection_config(), runs / "selected-stops"
    train(config, run, progress=False, max_iterations=3, log=quiet)
    step, record = read_checkpoint_record(run / "checkpoints")
    assert step == 3 and len(record["candidate_scores"]) == 1
    real_checkpoint = legs_module.Session.checkpoint

    def interrupted(session, runner):
        if session.progress.iteration == 6:
            raise KeyboardInterrupt
        real_checkpoint(session, runner)

    monkeypatch.setattr(legs_module.Session, "checkpoint", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(config, run, resume=True, progress=False, log=quiet)
    assert (run / "candidates" / "2").is_dir() and checkpoint_steps(run / "checkpoints")[-1] == 5
    monkeypatch.setattr(legs_module.Session, "checkpoint", real_checkpoint)
    train(config, run, resume=True, progress=False, max_iterations=6, log=quiet)
    assert len(read_checkpoint_record(run / "checkpoints")[1]["candidate_scores"]) == 3
    messages = []
    result = train(config, run, resume=True, progress=False, log=messages.append)
    assert result.completed and result.iterations == 8
    # Finished legs are not rerun: only the chosen candidate's stage 2 is announced.
    assert [m for m in messages if m.startswith("stage")] == [
        "stage 2/2: circle x3, 2 iterations, candidate 2/3 (seed 1)"
    ]
    h.assert_same_run(run, selected[0])


# Chosen 2 iterations into stage 2 (of 3 here): candidate c runs iterations 4c+1..4c+4,
# the chosen one iteration 13, stage 2's last.
def inside_stage_config(seed=0, extra=2):
    base = smoke_config()
    stages = (base.stages[0], dataclasses.replace(base.stages[1], iterations=3))
    chooser = SelectionConfig(3, 1, extra_iterations=extra) if extra else SelectionConfig()
    return smoke_config(seed=seed, stages=stages, selection=chooser)


@pytest.fixture(scope="module")
def selected_inside(runs, reference):
    """A selection inside stage 2 forced to candidate 1, and seed 1's plain run."""
    return forced_selection_runs(
        runs, "selected-inside", inside_stage_config(), inside_stage_config(seed=1, extra=0)
    )


def test_chosen_inside_a_stage_continues_its_own_environments(selected_inside, h):
    """The chosen candidate goes on from its own environments and key, so its iterations
    are exactly those of its seed's plain run, also across the selection."""
    run, result, messages, seed1, _ = selected_inside
    assert result.completed and result.iterations == 13
    iterations, validations = h.read_metrics(run)
    assert [r["candidate"] for r in iterations] == [0] * 4 + [1] * 4 + [2] * 4 + [1]
    assert [r["stage"] for r in iterations] == [0, 0, 1, 1] * 3 + [1]
    assert [r["env_steps"] for r in iterations] == [64 * i for i in range(1, 14)]
    plain = lambda rs: h.strip_timing(rs, h.TIMING | {"iteration", "env_steps", "candidate"})
    seed1_iterations, _ = h.read_metrics(seed1)
    assert plain(iterations[4:8] + iterations[12:]) == plain(seed1_iterations)
    h.assert_same_params(h.final_params(run), h.final_params(seed1))
    # The candidates are validated where they stop (iterations 4, 8, 12) and chosen there.
    at_selection = {v["candidate"]: v["score"] for v in validations if v["iteration"] in (4, 8, 12)}
    assert h.selection_record(run)["scores"] == [at_selection[c] for c in range(3)]
    assert any("iterations 1-2 of 3, candidate 3/3" in m for m in messages)
    assert any("iterations 3-3 of 3, candidate 2/3" in m for m in messages)


def test_resume_inside_the_selection_stage_is_bit_exact(selected_inside, runs, monkeypatch, h):
    """Stopped inside candidate 3's part of stage 2 (11), resumed and stopped exactly at
    the selection (12, so the last session restores the chosen runner from candidates/),
    resumed to the end: equal to the uninterrupted run."""
    force_choice(monkeypatch)
    config, run = inside_stage_config(), runs / "selected-inside-stops"
    train(config, run, progress=False, max_iterations=11, log=quiet)
    train(config, run, resume=True, progress=False, max_iterations=12, log=quiet)
    assert read_checkpoint_record(run / "checkpoints")[0] == 12
    result = train(config, run, resume=True, progress=False, log=quiet)
    assert result.completed and result.iterations == 13
    h.assert_same_run(run, selected_inside[0])


# ------------------------------------------------- runs stopped before a checkpoint


def poison_observations(monkeypatch):
    """NaN observations from the next leg's start on (a simulator gone wrong)."""
    real_init_runner = legs_module.init_runner

    def poisoned(*args, **kwargs):
        runner = real_init_runner(*args, **kwargs)
        return runner.replace(obs=runner.obs.replace(proprio=runner.obs.proprio * jnp.nan))

    monkeypatch.setattr(legs_module, "init_runner", poisoned)


def test_divergence_before_the_first_checkpoint_then_resume(reference, runs, monkeypatch, h):
    """A run diverging at iteration 1 says no checkpoint was written; ``--resume`` of
    its directory starts the stored config over from iteration 0 (saying so) and ends
    exactly as the uninterrupted run."""
    run = runs / "diverged-at-1"
    poison_observations(monkeypatch)
    code, _, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 3
    line = h.single_error_line(err)
    assert "NaN/Inf at iteration 1" in line and "No checkpoint had been written yet" in line
    assert "is kept" not in line
    assert checkpoint_steps(run / "checkpoints") == [] and (run / "config.json").is_file()
    monkeypatch.undo()
    code, out, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "has no training checkpoint" in out and "from iteration 0" in out
    h.assert_same_run(run, reference[0])


def test_interrupt_before_the_first_checkpoint_then_a_fresh_run(reference, runs, monkeypatch, h):
    """Ctrl-C before the first checkpoint (after iteration 1 was logged): the message
    says what is true; a fresh run into the directory is allowed (it says so), replaces
    the attempt's log and ends exactly as the uninterrupted run."""
    run = runs / "interrupted-at-1"

    def interrupted(session, runner):
        raise KeyboardInterrupt

    monkeypatch.setattr(legs_module.Session, "checkpoint", interrupted)
    code, _, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 130
    assert err.strip() == (
        f"interrupted; no checkpoint was written yet: python train.py --resume {run} "
        "starts it over from iteration 0"
    )
    assert [r["iteration"] for r in h.read_records(run)] == [1]
    assert not (run / ".lock").exists()
    monkeypatch.undo()
    code, out, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 0, err
    assert "stopped before its first checkpoint" in out and "starting over" in out
    h.assert_same_run(run, reference[0])


def test_divergence_keeps_the_last_good_state(stopped_at_boundary, monkeypatch, h):
    """NaN observations from the start of stage 2: exit code 3, and the checkpoint, best
    policy and metrics of iteration 2 stay as they were."""
    _, run, _, _ = stopped_at_boundary
    poison_observations(monkeypatch)
    kept = {name: h.snapshot(run / name) for name in ("checkpoints", "best", "final")}
    metrics_before = (run / "metrics.jsonl").read_text()
    code, _, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 3
    line = h.single_error_line(err)
    assert "NaN/Inf at iteration 3" in line
    assert f"The last good checkpoint (iteration 2) in {run / 'checkpoints'} is kept" in line
    for name, files in kept.items():
        assert h.snapshot(run / name) == files, name
    assert read_checkpoint_record(run / "checkpoints")[0] == 2
    assert (run / "metrics.jsonl").read_text() == metrics_before
    # The Python API raises the exception itself.
    with pytest.raises(TrainingDiverged, match="NaN/Inf"):
        train(smoke_config(), run, resume=True, progress=False, log=quiet)
    assert read_checkpoint_record(run / "checkpoints")[0] == 2


# ------------------------------------------------------------ damaged checkpoints


def damage(step_dir, part):
    """Overwrite every non-empty file of one part (``record`` or ``state``)."""
    damaged = 0
    for path in (step_dir / part).rglob("*"):
        if path.is_file() and path.stat().st_size > 0:
            path.write_bytes(b"\x00garbage" * 8)
            damaged += 1
    assert damaged


@pytest.mark.parametrize("part", ["record", "state"])
def test_damaged_latest_checkpoint_falls_back(reference, tmp_path, part, caplog, h):
    """A damaged newest checkpoint is named, moved aside, and the run resumes from the
    newest good one, ending exactly as the uninterrupted run; orbax's warnings stay quiet."""
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    damage(run / "checkpoints" / "4", part)
    bad = h.snapshot(run / "checkpoints" / "4")
    with caplog.at_level(logging.WARNING):
        code, out, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert "checkpoint 4 is damaged" in out and "resuming from checkpoint 3" in out
    assert h.snapshot(run / "checkpoints-damaged" / "4") == bad
    assert not [r for r in caplog.records if r.name == "absl"]
    assert "WARNING" not in err
    h.assert_same_run(run, reference[0])


def test_every_checkpoint_damaged_says_what_to_do(reference, tmp_path, h):
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    for step in ("3", "4"):
        damage(run / "checkpoints" / step, "state")
    before = h.snapshot(run)
    code, _, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 2
    line = h.single_error_line(err)
    assert "every training checkpoint is damaged (4, 3" in line
    assert f"move {run / 'checkpoints'} aside" in line
    assert h.snapshot(run) == before


# ----------------------------------------------------------------- write failures


def test_metrics_write_failure_is_one_error_and_resumes(reference, runs, monkeypatch, h):
    """The disk refuses the metrics log at iteration 3 (after checkpoint 2): exit code 4
    with one line naming the file, the reason and the kept checkpoint; the run resumes
    from it to the uninterrupted run's end."""
    run = runs / "disk-full"
    real_write = MetricsLog.write

    def write(self, record):
        if record.get("iteration") == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_write(self, record)

    monkeypatch.setattr(MetricsLog, "write", write)
    code, _, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 4
    line = h.single_error_line(err)
    assert f"cannot write {run / 'metrics.jsonl'} ({os.strerror(errno.ENOSPC)})" in line
    assert "training stopped at iteration 3" in line
    assert "last good checkpoint (iteration 2)" in line and f"--resume {run}" in line
    assert checkpoint_steps(run / "checkpoints") == [1, 2]
    assert not (run / ".lock").exists()
    monkeypatch.undo()
    code, _, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    h.assert_same_run(run, reference[0])


def test_checkpoint_write_failure_keeps_the_last_good_checkpoint(runs, monkeypatch, h):
    """Orbax fails to write checkpoint 3: one error line, checkpoints 1-2 untouched."""
    import orbax.checkpoint as ocp

    run = runs / "checkpoint-refused"
    real_save = ocp.CheckpointManager.save

    def save(self, step, *args, **kwargs):
        if step == 3:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
        return real_save(self, step, *args, **kwargs)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    code, _, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 4
    line = h.single_error_line(err)
    reason = os.strerror(errno.EROFS)
    assert f"cannot write checkpoint 3 to {run / 'checkpoints'} ({reason})" in line
    assert "last good checkpoint (iteration 2)" in line
    assert checkpoint_steps(run / "checkpoints") == [1, 2]
    assert read_checkpoint_record(run / "checkpoints")[1]["iteration"] == 2


@pytest.fixture
def small_filesystem(tmp_path):
    """A 16 MB tmpfs (needs root with CAP_SYS_ADMIN; skipped elsewhere)."""
    mount = tmp_path / "fs"
    mount.mkdir()
    made = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(mount)], capture_output=True
    )
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_full_disk_during_a_checkpoint(reference, small_filesystem, monkeypatch, h):
    """A real full file system when checkpoint 3 is written: one error line, checkpoint 2
    intact, and after space is freed the run resumes to the uninterrupted run's end."""
    run, filler = small_filesystem / "run", small_filesystem / "filler"
    real_save = legs_module.save_training_checkpoint

    def save(directory, step, runner, record, keep=2):
        if step == 3:
            with filler.open("wb", buffering=0) as f, pytest.raises(OSError):
                while True:
                    f.write(b"\0" * 2**20)
                    f.flush()
        real_save(directory, step, runner, record, keep)

    monkeypatch.setattr(legs_module, "save_training_checkpoint", save)
    code, _, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 4
    line = h.single_error_line(err)
    assert f"cannot write checkpoint 3 to {run / 'checkpoints'}" in line
    assert "last good checkpoint (iteration 2)" in line
    assert checkpoint_steps(run / "checkpoints") == [1, 2]
    monkeypatch.undo()
    filler.unlink()
    code, _, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    h.assert_same_run(run, reference[0])


# ------------------------------------------------------------------ refusals


def test_refuses_a_directory_holding_a_run(reference, tmp_path, h):
    run = reference[0]
    before = h.snapshot(run)
    code, _, err = h.run_main([*h.SMOKE, "--out", run])
    assert code == 2
    line = h.single_error_line(err)
    assert "already holds a run" in line and f"--resume {run}" in line
    assert h.snapshot(run) == before
    # Checkpoints alone (no config.json) also mark a run.
    partial = tmp_path / "partial"
    shutil.copytree(run / "checkpoints", partial / "checkpoints")
    code, _, err = h.run_main([*h.SMOKE, "--out", partial])
    assert code == 2 and "already holds a run" in err
    assert not (partial / "config.json").exists()


def test_refuses_a_run_another_process_is_training(reference, tmp_path, h):
    """A live process's lock refuses a second trainer (exit 2, nothing touched); the lock
    of a process that is gone (a killed run) is taken over, and released at the end."""
    run = tmp_path / "run"
    shutil.copytree(reference[0], run)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (run / ".lock").write_text(str(other.pid))
        before = h.snapshot(run)
        for argv in (["--resume", run], [*h.SMOKE, "--out", run]):
            code, _, err = h.run_main([*argv, "--no-progress"])
            assert code == 2
            line = h.single_error_line(err)
            assert f"being trained by process {other.pid}" in line and ".lock" in line
            assert h.snapshot(run) == before
    finally:
        other.kill()
        other.wait()
    # The same lock, its process now gone: the resume goes ahead.
    code, _, err = h.run_main(["--resume", run, "--no-progress"])
    assert code == 0, err
    assert not (run / ".lock").exists()
