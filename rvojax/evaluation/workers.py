"""Compilation and processes: the in-process program cache, JAX's persistent
compilation cache, and spawned worker processes sharing the robot numbers.

Compilation is shared: the rollout program depends only on the array shapes, so one
program per robot number serves every scenario with the same obstacle count (circle and
random have none), and one per network architecture serves every policy with that
architecture.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax

from rvojax.evaluation.protocol import EvaluationError

# LLVM -O1 instead of XLA's default -O2: compiles about 40 % faster here with the same
# speed and bit-identical results measured on the rollout programs (-O0 changes results
# and runs 3x slower). Compilation is a large share of a 5-minute protocol run.
COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}

# Compiled programs of this process, by everything they depend on (policy kind and
# architecture, environment parameters, array shapes, options): evaluating another
# policy of the same architecture, or the same setting again, compiles nothing.
_COMPILED: dict[tuple, Any] = {}


def compiled(key: tuple, build: Callable[[], Any]) -> tuple[Any, float]:
    """``(executable, seconds spent compiling it now)`` from the process cache."""
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    executable = build()
    _COMPILED[key] = executable
    return executable, time.perf_counter() - t0


def default_cache_dir() -> Path:
    """``$RVOJAX_CACHE``, else ``$XDG_CACHE_HOME/rvojax/xla`` (``~/.cache`` by default)."""
    env = os.environ.get("RVOJAX_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rvojax" / "xla"


def enable_compilation_cache(directory: Path) -> None:
    """Use JAX's persistent compilation cache in ``directory`` for this process."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise EvaluationError(f"cannot use --cache-dir {directory}: {error}") from error
    jax.config.update("jax_compilation_cache_dir", str(directory))
    # Only programs worth caching: the rollouts take seconds to compile, tiny
    # helper programs milliseconds.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)


def split_robots(robots: Sequence[int], workers: int) -> list[list[int]]:
    """Robot numbers dealt to ``workers`` bins, largest first to the least loaded bin
    (cost ~ robots^1.5 per setting plus a compilation ~ that of a 10-robot setting)."""
    bins: list[list[int]] = [[] for _ in range(workers)]
    load = [0.0] * workers
    for n in sorted(robots, reverse=True):
        k = load.index(min(load))
        bins[k].append(n)
        load[k] += n**1.5 + 10**1.5
    return [b for b in bins if b]


class _QueueBar:
    """Progress from a worker process: one message per finished setting."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue
        self.sent = 0

    def update(self) -> None:
        self.queue.put(1)
        self.sent += 1


_WORKER_QUEUE: Any = None


def _exit_with_parent() -> None:
    """End this worker the moment its parent process ends.

    A parent killed outright (SIGTERM, SIGKILL) runs no clean-up, and a pool worker only
    notices at its next task: it would finish the current one, minutes of both cores
    for results nobody reads. A daemon thread waits on the parent's sentinel instead.
    """
    import multiprocessing
    import threading
    from multiprocessing.connection import wait

    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _worker_init(queue: Any, cache_dir: str | None) -> None:
    global _WORKER_QUEUE
    _WORKER_QUEUE = queue
    _exit_with_parent()
    if cache_dir is not None:
        enable_compilation_cache(Path(cache_dir))


def _worker_call(task: Callable[..., list], args: tuple) -> tuple[int, list]:
    """``task(*args, bar)`` in a worker, ``bar`` reporting each setting to the parent;
    returns ``(messages sent, result)``."""
    bar = _QueueBar(_WORKER_QUEUE)
    result = task(*args, bar)
    return bar.sent, result


def run_in_workers(
    task: Callable[..., list],
    jobs: Sequence[tuple],
    cache_dir: str | os.PathLike | None,
    bar: Any,
) -> list:
    """``task(*job, progress)`` for every job, each in its own spawned process.

    Args:
      task: a module-level function (picklable by name) returning a list; its last
        argument gets an object whose ``update()`` advances ``bar`` by one.
      jobs: the argument tuples (picklable), one process each.
      cache_dir: persistent compilation cache of the workers (None: none).
      bar: the parent's progress bar (anything with ``update()``).

    Returns:
      The jobs' lists concatenated in job order.
    """
    import multiprocessing
    import queue as queue_module
    from concurrent.futures import ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    # spawn, not fork: a forked JAX runtime is unsafe.
    context = multiprocessing.get_context("spawn")
    messages = context.Queue()
    cache = None if cache_dir is None else str(cache_dir)
    with ProcessPoolExecutor(
        len(jobs), mp_context=context, initializer=_worker_init, initargs=(messages, cache)
    ) as pool:
        futures = [pool.submit(_worker_call, task, job) for job in jobs]
        pending = set(futures)
        received = 0
        while True:
            _, pending = wait(pending, timeout=0.2)
            try:
                while True:
                    messages.get_nowait()
                    bar.update()
                    received += 1
            except queue_module.Empty:
                pass
            if not pending:
                break
        try:
            outputs = [f.result() for f in futures]
        except BrokenProcessPool as error:
            raise EvaluationError(
                f"a worker process died ({error}); rerun with --workers 1 (a script calling "
                "evaluate(workers=...) needs an `if __name__ == '__main__':` guard)"
            ) from error
        # A worker's last messages can still be in its queue's feeder thread when its
        # result arrives: wait for as many as the workers say they sent.
        for _ in range(sum(sent for sent, _ in outputs) - received):
            messages.get(timeout=60)
            bar.update()
        return [r for _, result in outputs for r in result]
