"""Training checkpoints (rvojax.training.checkpoints): exact round trips of the whole
runner, compiled programs reused after a restore, retention, refused old formats, corrupt
files, the fallback past damaged checkpoints, write failures, quiet orbax logs."""

from __future__ import annotations

import errno
import gc
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import CircleScenario, EnvParams, NavigationEnv
from rvojax.config import smoke_config
from rvojax.policy import CheckpointError
from rvojax.ppo import PPOConfig, init_runner, init_train_state
from rvojax.training import checkpoints as checkpoint
from rvojax.training.checkpoints import (
    CheckpointWriteError,
    CorruptCheckpointError,
    checkpoint_steps,
    latest_checkpoint_step,
    read_checkpoint_record,
    restore_newest_good,
    restore_training_checkpoint,
    save_training_checkpoint,
    set_aside,
)

CONFIG = smoke_config(kappa=3)


@pytest.fixture(scope="module")
def params(make_perturbed_params):
    return make_perturbed_params(CONFIG.network, CONFIG.kappa)


ENV = NavigationEnv(CircleScenario(num_robots=2), kappa=CONFIG.kappa)
PPO = PPOConfig(num_envs=3)


def _runner(params, seed):
    runner = jax.jit(lambda ts, k: init_runner(ENV, EnvParams.train(), PPO, ts, k, 11))(
        init_train_state(PPO, params), jax.random.key(seed)
    )
    return runner.replace(train_state=runner.train_state.replace(iteration=jnp.int32(seed)))


@pytest.fixture(scope="module")
def runners(params):
    return _runner(params, 5), _runner(jax.tree.map(lambda x: x * 2.0, params), 9)


def test_runner_has_keys_and_empty_arrays(runners):
    runner, _ = runners
    leaves = jax.tree.leaves(runner)
    assert any(jnp.issubdtype(x.dtype, jax.dtypes.prng_key) for x in leaves)
    assert any(x.size == 0 for x in leaves)  # no segments, no discs
    assert runner.env_state.segment.shape == (3, 0, 2, 2)


def test_training_checkpoint_round_trip(tmp_path, runners, assert_bitwise_equal):
    runner, template = runners
    record = {"config": {"seed": 1}, "stage": 1, "stage_iteration": 0, "wall_s": 1.5}
    directory = tmp_path / "checkpoints"
    save_training_checkpoint(directory, 4, runner, record)
    assert latest_checkpoint_step(directory) == 4
    assert read_checkpoint_record(directory) == (4, record)
    restored, got_record = restore_training_checkpoint(directory, template)
    assert got_record == record
    assert_bitwise_equal(restored, runner)  # not the template's values
    assert jax.random.key_impl(restored.key) == jax.random.key_impl(runner.key)
    # The restored key draws the same numbers.
    np.testing.assert_array_equal(
        jax.random.uniform(restored.key, (4,)), jax.random.uniform(runner.key, (4,))
    )
    # Orbax's temporary directories are gone; the saved step is committed.
    assert sorted(os.listdir(directory)) == ["4"]
    assert not [p for p in directory.rglob("*") if "tmp" in p.name.lower()]


def test_restored_runner_reuses_compiled_programs(tmp_path, runners):
    """A restored runner has the same jit signature as a fresh one (uncommitted arrays of
    the same types), so resuming does not recompile the training step."""
    runner, template = runners
    save_training_checkpoint(tmp_path / "c", 1, runner, {})
    restored, _ = restore_training_checkpoint(tmp_path / "c", template)
    step = jax.jit(lambda r: r.replace(env_steps=r.env_steps + 1))
    step(template)
    step(restored)
    assert step._cache_size() == 1
    signature = lambda x: (x.dtype, x.shape, getattr(x, "weak_type", None), x.committed)
    for a, b in zip(jax.tree.leaves(template), jax.tree.leaves(restored), strict=True):
        assert signature(a) == signature(b)


def test_training_checkpoints_keep_the_latest_two(tmp_path, runners):
    runner, template = runners
    directory = tmp_path / "checkpoints"
    for step in (1, 2, 3):
        later = runner.replace(env_steps=jnp.int32(100 * step))
        save_training_checkpoint(directory, step, later, {"step": step})
    assert sorted(os.listdir(directory)) == ["2", "3"]
    restored, record = restore_training_checkpoint(directory, template)
    assert record == {"step": 3} and int(restored.env_steps) == 300


def test_training_checkpoint_of_an_older_state_format_is_refused(tmp_path, runners, monkeypatch):
    """A checkpoint written before the optimiser-state layout changed (format 1, or no
    format field at all) is refused by name, not restored into the wrong leaves."""
    runner, template = runners
    monkeypatch.setattr(checkpoint, "TRAINING_STATE_FORMAT", 1)
    save_training_checkpoint(tmp_path / "old", 3, runner, {"stage": 0})
    monkeypatch.setattr(checkpoint, "TRAINING_STATE_FORMAT", 2)
    with pytest.raises(CheckpointError, match=r"training-state format 1.*format 2"):
        read_checkpoint_record(tmp_path / "old")
    with pytest.raises(CheckpointError, match="training-state format 1"):
        restore_training_checkpoint(tmp_path / "old", template)


def test_missing_and_corrupt_training_checkpoints(tmp_path, runners):
    runner, template = runners
    assert latest_checkpoint_step(tmp_path / "none") is None
    with pytest.raises(CheckpointError, match="no training checkpoint found"):
        read_checkpoint_record(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no training checkpoint found"):
        restore_training_checkpoint(tmp_path / "empty", template)
    # A template of another shape (other num_envs): incompatible, named as such.
    directory = tmp_path / "checkpoints"
    save_training_checkpoint(directory, 2, runner, {"a": 1})
    other = jax.jit(
        lambda ts, k: init_runner(ENV, EnvParams.train(), PPOConfig(num_envs=2), ts, k)
    )(runner.train_state, jax.random.key(0))
    with pytest.raises(CheckpointError, match="incompatible") as info:
        restore_training_checkpoint(directory, other)
    assert str(directory) in str(info.value)
    # Damaged state files.
    for path in (directory / "2" / "state").rglob("*"):
        if path.is_file() and path.stat().st_size > 0 and "METADATA" not in path.name:
            path.write_bytes(b"\0" * path.stat().st_size)
    with pytest.raises(CheckpointError):
        restore_training_checkpoint(directory, template)


# ------------------------------------------------------------- damaged checkpoints


def _damage(step_dir):
    for path in (step_dir / "state").rglob("*"):
        if path.is_file() and path.stat().st_size > 0 and "METADATA" not in path.name:
            path.write_bytes(b"\0" * path.stat().st_size)


def _saved_steps(directory, runner, steps):
    for step in steps:
        later = runner.replace(env_steps=jnp.int32(100 * step))
        save_training_checkpoint(directory, step, later, {"step": step}, keep=None)


def test_restore_newest_good_steps_past_damaged_ones(tmp_path, runners):
    runner, template = runners
    directory = tmp_path / "checkpoints"
    _saved_steps(directory, runner, (1, 2, 3))
    _damage(directory / "3")
    (directory / "2" / "record").rename(directory / "2" / "gone")  # record lost
    messages = []
    step, restored, record = restore_newest_good(directory, lambda r: template, messages.append)
    assert (step, record, int(restored.env_steps)) == (1, {"step": 1}, 100)
    # Set aside out of orbax's sight, one line each, then where the run goes on from.
    assert checkpoint_steps(directory) == [1]
    assert sorted(os.listdir(tmp_path / "checkpoints-damaged")) == ["2", "3"]
    assert len(messages) == 3 and messages[-1].startswith("resuming from checkpoint 1")
    assert messages[0].startswith("checkpoint 3 is damaged")
    assert "checkpoints-damaged" in messages[0]
    # A step set aside again (the resumed run damaged it anew) gets its own name.
    _saved_steps(directory, runner, (3,))
    assert set_aside(directory, 3).name == "3.1"


def test_restore_newest_good_moves_nothing_when_every_one_is_damaged(tmp_path, runners):
    runner, template = runners
    directory = tmp_path / "checkpoints"
    _saved_steps(directory, runner, (1, 2))
    for step in ("1", "2"):
        _damage(directory / step)
    with pytest.raises(CheckpointError, match=r"every training checkpoint is damaged \(2, 1"):
        restore_newest_good(directory, lambda r: template, print)
    assert checkpoint_steps(directory) == [1, 2]
    assert not (tmp_path / "checkpoints-damaged").exists()
    with pytest.raises(CheckpointError, match="no training checkpoint found"):
        restore_newest_good(tmp_path / "none", lambda r: template, print)


def test_restore_newest_good_does_not_step_past_a_refused_record(tmp_path, runners):
    """A record the caller refuses (another config's) is an error, not damage."""
    runner, _ = runners
    directory = tmp_path / "checkpoints"
    _saved_steps(directory, runner, (1, 2))

    def refuse(record):
        raise CheckpointError("written by a different config")

    with pytest.raises(CheckpointError, match="different config") as info:
        restore_newest_good(directory, refuse, print)
    assert not isinstance(info.value, CorruptCheckpointError)
    assert checkpoint_steps(directory) == [1, 2]


def test_write_failure_is_a_checkpoint_write_error(tmp_path, runners, monkeypatch):
    import orbax.checkpoint as ocp

    runner, template = runners
    directory = tmp_path / "checkpoints"
    save_training_checkpoint(directory, 1, runner, {"step": 1})

    def full(self, step, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ocp.CheckpointManager, "save", full)
    with pytest.raises(CheckpointWriteError) as info:
        save_training_checkpoint(directory, 2, runner, {"step": 2})
    assert str(info.value) == (
        f"cannot write checkpoint 2 to {directory} ({os.strerror(errno.ENOSPC)})"
    )
    assert isinstance(info.value, OSError)
    assert checkpoint_steps(directory) == [1]
    assert restore_training_checkpoint(directory, template)[1] == {"step": 1}


def test_orbax_warnings_are_silenced(tmp_path, runners, caplog):
    """Reading a checkpoint back logs nothing (orbax warns about its read-only options on
    every read); the absl logger's level is left as it was."""
    runner, template = runners
    directory = tmp_path / "checkpoints"
    save_training_checkpoint(directory, 1, runner, {"step": 1})
    level = logging.getLogger("absl").level
    with caplog.at_level(logging.DEBUG):
        restore_training_checkpoint(directory, template)
        latest_checkpoint_step(directory)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text
    assert logging.getLogger("absl").level == level


async def _read():
    pass


def test_dropped_reads_are_collected_quietly(recwarn):
    """What a failed orbax read abandons (unawaited coroutines in a reference cycle) goes
    at once and without a "never awaited" warning in whatever code runs next."""

    class Pending:
        pass

    gc.disable()  # the cycle must survive until the collection under test
    try:
        pending = Pending()
        pending.cycle, pending.read = pending, _read()
        del pending
        checkpoint._drop_failed_reads()
    finally:
        gc.enable()
    assert not [w for w in recwarn if "never awaited" in str(w.message)]
    assert not [o for o in gc.get_objects() if isinstance(o, Pending)]
