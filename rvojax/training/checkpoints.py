"""Training checkpoints (orbax, ``RUN/checkpoints/<iteration>/``).

A checkpoint is the whole :class:`~rvojax.ppo.Runner` (parameters, both optimiser states,
environments, PRNG key, counters) plus a JSON record of the config and progress, so
``--resume`` continues bit-exactly. Orbax writes each step to a temporary directory and
renames it, so an interrupted save never damages an existing checkpoint. Policies (the
``policy.npz`` files) are :mod:`rvojax.policy`'s.

Every failure to read (missing, corrupt, incompatible) raises :class:`CheckpointError`
with the path and the reason; a damaged one raises its subclass
:class:`CorruptCheckpointError`, which :func:`restore_newest_good` steps past to an older
checkpoint. A failure to write raises :class:`CheckpointWriteError` (an ``OSError``).
Orbax's log warnings about its own options are silenced: none is something a user can act
on.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.policy import CheckpointError

# Version of the training-checkpoint layout (the runner's leaves). 2: the learning-rate
# anneal moved out of the optax state (rvojax.ppo.learning_rate_factor). Checkpoints
# without the field are version 1.
TRAINING_STATE_FORMAT = 2


class CorruptCheckpointError(CheckpointError):
    """A checkpoint whose files cannot be read back (damaged, cut short)."""


class CheckpointWriteError(OSError):
    """A checkpoint that could not be written (disk full, read-only directory, ...)."""


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Orbax logs warnings through absl on every read-only manager ("Given directory is
    read only", option adjustments): nothing a user can act on, so they are dropped
    while orbax works. Errors still show."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _checkpoint_manager(directory: Path, keep: int | None = 2, read_only: bool = False):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=not read_only,
        read_only=read_only,
        enable_async_checkpointing=False,
        **_multiprocessing(read_only),
    )
    return ocp.CheckpointManager(directory.absolute(), options=options)


def _multiprocessing(read_only: bool) -> dict[str, Any]:
    """Orbax's process options in a multi-process run (none with one process).

    Every process calls each save (orbax's default: process 0 writes the metadata, each
    process its own shards, with barriers between). Reads are each process's own: a
    reader whose only participant is this process passes orbax's barriers at once, so
    process 0 can read (and list checkpoints) while the others wait for it elsewhere."""
    import orbax.checkpoint as ocp

    if not read_only or jax.process_count() == 1:
        return {}
    me = jax.process_index()
    return {
        "multiprocessing_options": ocp.options.MultiprocessingOptions(
            primary_host=me, active_processes={me}
        )
    }


@contextlib.contextmanager
def _manager(directory: Path, keep: int | None = 2, read_only: bool = False) -> Iterator[Any]:
    with _quiet():
        manager = _checkpoint_manager(directory, keep=keep, read_only=read_only)
        try:
            yield manager
        finally:
            manager.close()


def _to_storable(runner: Any) -> dict[str, Any]:
    """The runner's leaves as a flat ``{index: array}`` dict: PRNG keys as raw data, and
    zero-size arrays (absent obstacles) left out, since orbax cannot store them."""
    storable = {}
    for index, leaf in enumerate(jax.tree.leaves(runner)):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        if leaf.size > 0:
            storable[f"{index:05d}"] = leaf
    return storable


def _from_storable(template: Any, storable: dict[str, Any]) -> Any:
    leaves, treedef = jax.tree.flatten(template)
    restored = []
    for index, leaf in enumerate(leaves):
        value = storable.get(f"{index:05d}")
        if value is None:
            restored.append(leaf)
            continue
        # Through NumPy: orbax returns arrays committed to a device, and committed inputs
        # change jit's cache key and lowering, so the resumed run would recompile every
        # program (twice per stage) instead of reusing the fresh run's.
        value = jnp.asarray(np.asarray(value))
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            value = jax.random.wrap_key_data(value, impl=jax.random.key_impl(leaf))
        restored.append(value)
    return jax.tree.unflatten(treedef, restored)


def save_training_checkpoint(
    directory: str | os.PathLike,
    step: int,
    runner: Any,
    record: dict[str, Any],
    keep: int | None = 2,
) -> None:
    """Save the full training state at ``step`` under ``directory``, keeping the latest
    ``keep`` steps (None: all of them).

    Raises:
      CheckpointWriteError: the files could not be written; the checkpoints saved before
        are untouched (orbax removes old steps only after the new one is committed).
    """
    import orbax.checkpoint as ocp

    path = Path(directory)
    args = ocp.args.Composite(
        state=ocp.args.StandardSave(_to_storable(runner)),
        record=ocp.args.JsonSave({**record, "state_format": TRAINING_STATE_FORMAT}),
    )
    try:
        with _manager(path, keep=keep) as manager:
            manager.save(int(step), args=args, force=True)
            manager.wait_until_finished()
    except Exception as error:  # orbax wraps OS errors in its own types
        raise CheckpointWriteError(
            f"cannot write checkpoint {step} to {path} ({_reason(error)})"
        ) from error


def _reason(error: BaseException) -> str:
    """The innermost OS error's text (orbax and TensorStore wrap it), else the error's."""
    cause: BaseException | None = error
    while cause is not None:
        if isinstance(cause, OSError) and cause.strerror:
            return cause.strerror
        cause = cause.__cause__ or cause.__context__
    return str(error).splitlines()[0] if str(error) else type(error).__name__


def checkpoint_steps(directory: str | os.PathLike) -> list[int]:
    """The committed checkpoint steps in ``directory``, oldest first ([] if none)."""
    path = Path(directory)
    if not path.is_dir():
        return []
    with _manager(path, read_only=True) as manager:
        return sorted(manager.all_steps())


def latest_checkpoint_step(directory: str | os.PathLike) -> int | None:
    """The newest committed step in ``directory`` (None if none)."""
    steps = checkpoint_steps(directory)
    return steps[-1] if steps else None


def read_checkpoint_record(
    directory: str | os.PathLike, step: int | None = None
) -> tuple[int, dict[str, Any]]:
    """``(step, record)`` of the training checkpoint ``step`` (None: the latest)."""
    import orbax.checkpoint as ocp

    path = Path(directory)
    if step is None:
        step = latest_checkpoint_step(path)
        if step is None:
            raise CheckpointError(f"{path}: no training checkpoint found")
    elif not (path / str(step)).is_dir():
        raise CheckpointError(f"{path}: no training checkpoint {step}")
    try:
        with _manager(path, read_only=True) as manager:
            restored = manager.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))
        record = dict(restored["record"])
    except Exception as error:
        failure = f"{path}/{step}: corrupt checkpoint record ({_first_line(error)})"
    else:
        failure = None
    if failure is not None:
        _drop_failed_reads()
        raise CorruptCheckpointError(failure)
    found = record.pop("state_format", 1)
    if found != TRAINING_STATE_FORMAT:
        raise CheckpointError(
            f"{path}/{step}: training-state format {found}, this rvojax resumes format "
            f"{TRAINING_STATE_FORMAT} only (the optimiser state's layout changed); start a new "
            "run, or resume it with the rvojax version that wrote it"
        )
    return step, record


def restore_training_checkpoint(
    directory: str | os.PathLike, template: Any, step: int | None = None
) -> tuple[Any, dict]:
    """Restore the training state of checkpoint ``step`` (None: the latest) into the
    structure of ``template`` (a Runner built from the same config, or whatever pytree
    was saved). Returns ``(state, record)``."""
    path = Path(directory)
    step, record = read_checkpoint_record(path, step)
    return _restore_state(path, step, template), record


def _restore_state(path: Path, step: int, template: Any) -> Any:
    import orbax.checkpoint as ocp

    storable = _to_storable(template)
    # Onto this process's first device, whatever layout the checkpoint was written
    # with (one device, or split over a mesh: a run may resume on another device
    # count); a data-parallel run lays the runner out again afterwards.
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), storable
    )
    try:
        with _manager(path, read_only=True) as manager:
            restored = manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
            )["state"]
    except Exception as error:
        failure = (
            f"{path}/{step}: cannot restore the training state, corrupt or written by an "
            f"incompatible config ({_first_line(error)})"
        )
    else:
        return _from_storable(template, restored)
    _drop_failed_reads()
    raise CorruptCheckpointError(failure)


def _drop_failed_reads() -> None:
    """Collect what a failed orbax read left behind, quietly.

    Orbax reads arrays in coroutines; when one read fails, the others are abandoned
    unawaited and raise again whenever they are garbage collected ("Exception ignored
    in: <coroutine ...>" on stderr, or a "coroutine ... was never awaited" warning, later,
    in whatever code runs then). Called once the failure's traceback (which holds them)
    is gone, so they go now, with their noise."""
    hook = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "coroutine .* was never awaited", RuntimeWarning)
            gc.collect()
    finally:
        sys.unraisablehook = hook


def restore_newest_good(
    directory: str | os.PathLike,
    template_of: Callable[[dict[str, Any]], Any],
    log: Callable[[str], None],
) -> tuple[int, Any, dict[str, Any]]:
    """``(step, state, record)`` of the newest checkpoint that reads back whole.

    ``template_of(record)`` gives the structure to restore a checkpoint's state into (and
    may refuse the record, e.g. another config's, by raising :class:`CheckpointError`).
    Damaged newer checkpoints are moved aside (:func:`set_aside`), each with one line to
    ``log``, so the resumed run can write those steps again.

    Raises:
      CheckpointError: no checkpoint at all, or every one is damaged (nothing is moved
        then; the message says what to do).
    """
    path = Path(directory)
    steps = checkpoint_steps(path)
    if not steps:
        raise CheckpointError(f"{path}: no training checkpoint found")
    damaged: list[tuple[int, CorruptCheckpointError]] = []
    for step in reversed(steps):
        try:
            _, record = read_checkpoint_record(path, step)
            state = _restore_state(path, step, template_of(record))
        except CorruptCheckpointError as error:
            damaged.append((step, error))
            continue
        for bad, error in damaged:
            aside = set_aside(path, bad)
            log(f"checkpoint {bad} is damaged ({_first_line(error)}); moved to {aside}")
        if damaged:
            log(f"resuming from checkpoint {step}, the newest that reads back whole")
        return step, state, record
    names = ", ".join(str(step) for step, _ in damaged)
    raise CheckpointError(
        f"{path}: every training checkpoint is damaged ({names}); move {path} aside to "
        f"start the run over from iteration 0 with --resume (newest: {_first_line(damaged[0][1])})"
    )


def _first_line(error: BaseException) -> str:
    text = str(error)
    return text.splitlines()[0][:300] if text else type(error).__name__


def set_aside(directory: str | os.PathLike, step: int) -> Path:
    """Move checkpoint ``step`` to ``<directory>-damaged/<step>`` (``<step>.1``, ... if
    taken), out of orbax's sight; returns the new path."""
    path = Path(directory)
    target = path.with_name(path.name + "-damaged") / str(step)
    suffix = 0
    while target.exists():
        suffix += 1
        target = target.with_name(f"{step}.{suffix}")
    target.parent.mkdir(parents=True, exist_ok=True)
    (path / str(step)).rename(target)
    return target
