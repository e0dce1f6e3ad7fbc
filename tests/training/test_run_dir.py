"""The run directory: which state it is in (free, an attempt stopped before its first
checkpoint, a run), the config it resumes with, what a stopped run can do next, locking,
and write failures turned into RunWriteError."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import pytest

from rvojax.config import smoke_config
from rvojax.policy import CheckpointError
from rvojax.serialization import to_dict
from rvojax.training.run_dir import (
    RunDirectory,
    RunWriteError,
    continue_hint,
    lock_run,
    open_fresh,
    open_restart,
    stored_config,
    unlock_run,
    writing,
)
from rvojax.validation import ConfigError


def test_fresh_run_replaces_an_attempt_without_checkpoint(tmp_path):
    run = RunDirectory(tmp_path / "run")
    run.create()
    messages = []
    open_fresh(run, smoke_config(), messages.append)
    assert messages == [] and run.read_config() == smoke_config()
    for name in ("best", "final", "candidates"):
        (run.path / name).mkdir()
    run.metrics.write_text('{"iteration": 1}\n')
    open_fresh(run, smoke_config(seed=4), messages.append)
    assert len(messages) == 1 and "stopped before its first checkpoint" in messages[0]
    assert sorted(os.listdir(run.path)) == ["config.json"]
    assert run.read_config() == smoke_config(seed=4)


def test_restart_keeps_the_config_and_refuses_another(tmp_path):
    run = RunDirectory(tmp_path / "run")
    run.create()
    open_fresh(run, smoke_config(), print)
    run.metrics.write_text('{"iteration": 1}\n')
    with pytest.raises(CheckpointError, match="different config"):
        open_restart(run, smoke_config(seed=1), print)
    messages = []
    open_restart(run, smoke_config(), messages.append)
    assert "from iteration 0" in messages[0]
    assert sorted(os.listdir(run.path)) == ["config.json"]
    assert stored_config(run.path) == smoke_config()


@pytest.mark.parametrize("keep", ["best", "final"])
def test_the_kept_policy_is_the_one_the_config_hands_over(tmp_path, keep):
    run = RunDirectory(tmp_path / "run")
    run.create()
    config = smoke_config()
    validation = dataclasses.replace(config.validation, keep=keep)
    run.write_config(dataclasses.replace(config, validation=validation))
    assert run.kept_policy() == run.path / keep


def test_stored_config_prefers_the_newest_readable_checkpoint(tmp_path):
    """A damaged newest checkpoint does not hide an older one's config."""
    from rvojax.training.checkpoints import save_training_checkpoint

    run = RunDirectory(tmp_path / "run")
    record = {"config": to_dict(smoke_config())}
    save_training_checkpoint(run.checkpoints, 1, {"x": jnp.ones(2)}, record)
    (run.checkpoints / "2").mkdir()
    run.config_file.write_text(json.dumps(to_dict(smoke_config(seed=7))))
    assert stored_config(run.path) == smoke_config()


def test_continue_hint(tmp_path):
    assert continue_hint(tmp_path / "none") == f"nothing was written to {tmp_path / 'none'}"
    run = RunDirectory(tmp_path)
    run.config_file.write_text("{}")
    assert "no checkpoint was written yet" in continue_hint(tmp_path)
    from rvojax.training.checkpoints import save_training_checkpoint

    save_training_checkpoint(run.checkpoints, 20, {"x": jnp.ones(2)}, {})
    assert continue_hint(tmp_path).startswith("its checkpoint of iteration 20 is kept")


def test_writing_turns_os_errors_into_one_message(tmp_path):
    with pytest.raises(RunWriteError, match=r"cannot write .*x \(No space left on device\)"):
        with writing(tmp_path / "x"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_lock_refuses_a_live_owner_and_takes_over_a_dead_one(tmp_path):
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / ".lock").write_text(str(other.pid))
        with pytest.raises(ConfigError, match=f"being trained by process {other.pid}"):
            lock_run(tmp_path)
    finally:
        other.kill()
        other.wait()
    lock_run(tmp_path)
    assert (tmp_path / ".lock").read_text() == str(os.getpid())
    lock_run(tmp_path)  # this process's own lock is taken again
    unlock_run(tmp_path)
    assert not (tmp_path / ".lock").exists()


def test_a_file_is_not_a_run_directory(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match="is a file, not a run directory"):
        RunDirectory(tmp_path / "file").create()
    with pytest.raises(ConfigError, match="cannot create the run directory"):
        RunDirectory(tmp_path / "file" / "run").create()


def test_fresh_run_refuses_files_it_did_not_write(tmp_path):
    """Names of run files without a readable config.json may be something else's: a
    fresh run neither deletes nor appends to them."""
    run = RunDirectory(tmp_path)
    (tmp_path / "final").mkdir()
    with pytest.raises(ConfigError, match=r"holds final but no config\.json"):
        open_fresh(run, smoke_config(), print)
    run.config_file.write_text("{not json")
    with pytest.raises(ConfigError, match=r"delete .*config\.json to start a new run"):
        open_fresh(run, smoke_config(), print)
    assert run.config_file.read_text() == "{not json" and (tmp_path / "final").is_dir()
