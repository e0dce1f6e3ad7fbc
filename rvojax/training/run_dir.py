"""The run directory: its files, the lock, and whether it is fresh, resumable or
restartable.

A directory is always one of:

- **free** (missing, empty, or holding only the files of an attempt that stopped before
  its first checkpoint: ``config.json``, ``metrics.jsonl``, ``best/``, ``final/``,
  ``candidates/``): a fresh run may use it (an earlier attempt's files are replaced,
  with one line saying so); ``--resume`` of an attempt starts its stored config over
  from iteration 0, since there is nothing else to continue from. Files by those names
  without a readable ``config.json`` are not taken for an attempt: a fresh run refuses
  them (they may be something else's) and says which to remove;
- **a run** (it holds a committed training checkpoint): ``--resume`` continues it from
  its newest checkpoint that reads back whole; a fresh run is refused, so nothing is
  overwritten.

A training process holds ``.lock`` (its PID) while it works on the directory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

from rvojax.config import TrainConfig
from rvojax.policy import CheckpointError
from rvojax.serialization import from_dict, to_dict
from rvojax.training.checkpoints import (
    CheckpointWriteError,
    CorruptCheckpointError,
    checkpoint_steps,
    read_checkpoint_record,
)
from rvojax.validation import ConfigError

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
LOCK_FILE = ".lock"
# What an attempt writes before its first checkpoint (and a restart replaces).
ATTEMPT_FILES = (CONFIG_FILE, METRICS_FILE, "best", "final", "candidates")


class RunWriteError(RuntimeError):
    """The run directory refused a write (disk full, read-only, removed): training stops,
    and what was committed before (the last checkpoint) is kept."""


@contextlib.contextmanager
def writing(path: Path) -> Iterator[None]:
    """Turn an ``OSError`` while writing ``path`` into a :class:`RunWriteError`."""
    try:
        yield
    except CheckpointWriteError as error:  # names its path and reason already
        raise RunWriteError(str(error)) from error
    except OSError as error:
        reason = error.strerror or str(error)
        raise RunWriteError(f"cannot write {path} ({reason})") from error


@dataclasses.dataclass(frozen=True)
class RunDirectory:
    """The paths of one run directory (see :mod:`rvojax.training`)."""

    path: Path

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def candidates(self) -> Path:
        return self.path / "candidates"

    @property
    def metrics(self) -> Path:
        return self.path / METRICS_FILE

    @property
    def config_file(self) -> Path:
        return self.path / CONFIG_FILE

    def checkpoint_steps(self) -> list[int]:
        return checkpoint_steps(self.checkpoints)

    def holds_attempt(self) -> bool:
        """Whether any file of an earlier attempt is here."""
        return any((self.path / name).exists() for name in ATTEMPT_FILES)

    def create(self) -> None:
        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"{self.path} is a file, not a run directory; choose another --out")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise ConfigError(
                f"cannot create the run directory {self.path} ({error.strerror or error})"
            ) from error

    def read_config(self) -> TrainConfig:
        """The config in ``config.json`` (CheckpointError if unreadable)."""
        try:
            data = json.loads(self.config_file.read_text())
        except (OSError, ValueError) as error:
            raise CheckpointError(f"{self.config_file}: unreadable ({error})") from error
        return config_from_record({"config": data}, str(self.config_file))

    def kept_policy(self) -> Path:
        """The directory of the policy the run hands over: ``best/`` when its config
        keeps the best-validated one (``validation.keep``), else ``final/``."""
        return self.path / ("best" if self.read_config().validation.keeps_best else "final")

    def write_config(self, config: TrainConfig) -> None:
        """Write ``config.json`` through a temporary file (a kill leaves none or all)."""
        tmp = self.config_file.with_name(CONFIG_FILE + ".tmp")
        with writing(self.config_file):
            tmp.write_text(json.dumps(to_dict(config), indent=2))
            tmp.replace(self.config_file)

    def clear_attempt(self, keep_config: bool = False) -> None:
        """Remove an earlier attempt's files (the metrics log, policies, candidates)."""
        for name in ATTEMPT_FILES:
            if keep_config and name == CONFIG_FILE:
                continue
            target = self.path / name
            with writing(target):
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold ``.lock`` while the block runs (see :func:`lock_run`)."""
        lock_run(self.path)
        try:
            yield
        finally:
            unlock_run(self.path)


def config_from_record(record: dict, where: str) -> TrainConfig:
    """The ``config`` of a checkpoint record (or of ``config.json``), CheckpointError if
    this rvojax cannot read it."""
    try:
        return from_dict(TrainConfig, record["config"])
    except (ConfigError, KeyError, TypeError) as error:
        raise CheckpointError(f"{where}: incompatible stored config ({error})") from error


def require_directory(path: Path) -> None:
    """CheckpointError unless ``path`` is a directory (that may hold a run to resume)."""
    if not path.is_dir():
        what = "not a directory" if path.exists() else "no such directory"
        raise CheckpointError(f"{path}: no run to resume (no training checkpoint, {what})")


def stored_config(path: Path) -> TrainConfig:
    """The config of the run in ``path``, for ``--resume``: the newest readable
    checkpoint's, else ``config.json``'s (a run stopped before its first checkpoint).

    Raises:
      CheckpointError: no run there, or its config cannot be read.
    """
    require_directory(path)
    run = RunDirectory(path)
    steps = run.checkpoint_steps()
    for step in reversed(steps):
        try:
            _, record = read_checkpoint_record(run.checkpoints, step)
        except CorruptCheckpointError:
            continue
        return config_from_record(record, f"{run.checkpoints}/{step}")
    if run.config_file.exists():
        try:
            return run.read_config()
        except CheckpointError as error:
            if steps:
                raise
            raise CheckpointError(
                f"{error}; {path} holds no training checkpoint: delete {run.config_file} to "
                f"start a new run in it"
            ) from error
    if steps:
        raise CheckpointError(
            f"{run.checkpoints}: every training checkpoint is damaged and there is no "
            f"{CONFIG_FILE}; move {run.checkpoints} aside and start a new run in {path}"
        )
    raise CheckpointError(f"{path}: no run to resume (no training checkpoint, no {CONFIG_FILE})")


def open_fresh(run: RunDirectory, config: TrainConfig, log: Callable[[str], None]) -> None:
    """Claim ``run`` for a new run of ``config`` (locked by the caller)."""
    if run.checkpoint_steps():
        raise ConfigError(
            f"{run.path} already holds a run; use --resume {run.path} to continue it or "
            "--out to choose another directory"
        )
    if run.config_file.exists():
        try:
            run.read_config()
        except CheckpointError as error:  # not a run's config: not ours to replace
            raise ConfigError(
                f"{error}; delete {run.config_file} to start a new run in {run.path}, or "
                "choose another --out"
            ) from error
        log(
            f"{run.path} holds a run stopped before its first checkpoint (nothing to resume): "
            "starting over in it"
        )
        run.clear_attempt()
    elif run.holds_attempt():
        found = [name for name in ATTEMPT_FILES if (run.path / name).exists()]
        raise ConfigError(
            f"{run.path} holds {', '.join(found)} but no {CONFIG_FILE}: not a run's files "
            "to replace; move them aside or choose another --out"
        )
    run.write_config(config)


def open_restart(run: RunDirectory, config: TrainConfig, log: Callable[[str], None]) -> None:
    """``--resume`` of a run without a checkpoint: start its config over (locked)."""
    if not run.config_file.exists():
        raise CheckpointError(
            f"{run.path}: no run to resume (no training checkpoint, no {CONFIG_FILE})"
        )
    if run.read_config() != config:
        raise CheckpointError(
            f"{run.config_file} holds a different config; resume with the stored config "
            "(python train.py --resume DIR, without other options)"
        )
    log(
        f"{run.path} has no training checkpoint (the run stopped before its first): "
        "starting its stored config over from iteration 0"
    )
    run.clear_attempt(keep_config=True)


def continue_hint(path: Path) -> str:
    """What a stopped run in ``path`` can do next, in one sentence."""
    run = RunDirectory(path)
    try:
        steps = run.checkpoint_steps()
    except Exception:  # an unreadable directory: say nothing that may be false
        return f"see {path}"
    if steps:
        return (
            f"its checkpoint of iteration {steps[-1]} is kept: continue with "
            f"python train.py --resume {path}"
        )
    if run.config_file.exists():
        return (
            f"no checkpoint was written yet: python train.py --resume {path} starts it over "
            "from iteration 0"
        )
    return f"nothing was written to {path}"


# ------------------------------------------------------------------------- locking


def lock_run(run_dir: Path) -> None:
    """Claim ``run_dir`` for this process (its PID in ``run_dir/.lock``): a second
    process training the same directory would interleave its log with this one's and
    race it for checkpoint steps. A lock whose process is gone (killed) is taken over."""
    path = run_dir / LOCK_FILE
    while True:
        try:
            with writing(path):
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except RunWriteError as error:
            if not isinstance(error.__cause__, FileExistsError):
                raise
            _break_stale_lock(run_dir, path)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return


def _break_stale_lock(run_dir: Path, path: Path) -> None:
    try:
        owner = int(path.read_text().strip() or 0)
    except (OSError, ValueError):
        owner = 0
    if owner and owner != os.getpid() and _process_alive(owner):
        raise ConfigError(
            f"{run_dir} is being trained by process {owner}; wait for it or stop it "
            f"(if no such run is going on, delete {path})"
        ) from None
    with writing(path):
        path.unlink(missing_ok=True)


def unlock_run(run_dir: Path) -> None:
    path = run_dir / LOCK_FILE
    try:
        if int(path.read_text().strip()) == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, owned by another user
        pass
    return True
