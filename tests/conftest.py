"""Shared test configuration: a hypothesis profile, a hand-built-scene helper and work
done once per test session however many pytest-xdist workers ask for it.

The default hypothesis profile keeps the suite fast on a small CPU machine (JAX work
per example dominates); set ``HYPOTHESIS_PROFILE=thorough`` for a longer fuzzing run.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

# The suite is compile-bound: XLA's cheap mode (most optimisation passes off) makes it
# about 15 % faster on a 2-core CPU; its programs run slower, but most tests run them
# for milliseconds. Set before JAX reads it, so that subprocesses the tests start
# inherit it. Results agree with the optimised programs' to float rounding, and every
# comparison of two runs compares programs compiled the same way. Modules whose
# programs run long turn it off for themselves (``optimized_compiles``);
# JAX_DISABLE_MOST_OPTIMIZATIONS=0 turns it off for the whole suite.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from rvojax.env import EnvState

# A plugin may have imported JAX before this file: set the mode it read, too.
jax.config.update(
    "jax_disable_most_optimizations", os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "1"
)

settings.register_profile(
    "rvojax",
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "thorough",
    max_examples=500,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "rvojax"))


# Under pytest-xdist (``--dist loadgroup``) each test file is one unit of work, run whole
# on one worker, so that its module fixtures (most of them training or compiling) are
# built once. The training CLI and driver tests are one unit: they run the same smoke
# configuration in-process, and on one worker the second reuses the first's compiled
# programs and smoke run. The costliest units (minutes each on a 2-core machine) are
# handed out first (``--no-loadscope-reorder`` in pyproject.toml keeps this order), so
# the two workers finish together instead of one idling while the other runs a long
# file that happened to come last.
SHARED_UNITS = {
    "tests/training/test_cli.py": "training-smoke",
    "tests/training/test_driver.py": "training-smoke",
}
COSTLIEST_FIRST = (
    "tests/training/test_cli.py",
    "tests/training/test_driver.py",
    "tests/test_notebooks.py",
    "tests/test_ppo.py",
    "tests/test_parallel.py",
    "tests/training/test_sweep.py",
    "tests/baselines/test_orca.py",
    "tests/test_env.py",
    "tests/evaluation/test_cli.py",
    "tests/test_networks.py",
    "tests/evaluation/test_runner.py",
)


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(COSTLIEST_FIRST)}
    root = Path(str(config.rootpath))
    path = lambda item: Path(str(item.path)).relative_to(root).as_posix()
    items.sort(key=lambda item: rank.get(path(item), len(rank)))  # stable: the rest after
    for item in items:
        item.add_marker(pytest.mark.xdist_group(SHARED_UNITS.get(path(item), path(item))))


@pytest.fixture(scope="module")
def optimized_compiles():
    """XLA's full optimisation for this module's programs (and the subprocesses it
    starts): for modules whose programs run long enough that the cheap mode costs more
    than it saves."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "0")
        yield
    jax.config.update("jax_disable_most_optimizations", before)


@pytest.fixture(scope="session")
def once_per_session(tmp_path_factory) -> Callable[[str, Callable[[Path], Any]], tuple]:
    """``once(name, make) -> (directory, outcome)``: ``make(directory)`` runs for the
    first caller of the test session, in a directory every pytest-xdist worker sees; the
    others wait for it (a file lock) and get the same directory and its JSON outcome."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers

    def once(name: str, make: Callable[[Path], Any]) -> tuple[Path, Any]:
        directory, outcome = root / name, root / f"{name}.json"
        with (root / f"{name}.lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not outcome.exists():
                outcome.write_text(json.dumps(make(directory)))
        return directory, json.loads(outcome.read_text())

    return once


def build_state(
    position,
    goal=None,
    *,
    heading=None,
    velocity=None,
    command=None,
    radius=0.2,
    active=None,
    arrived=None,
    collided=None,
    segments=None,
    discs=None,
    step=0,
    start=None,
    robot_step=0,
    slots=None,
    num_segments=None,
    num_discs=None,
) -> EnvState:
    """An :class:`EnvState` from plain lists: ``segments (S, 2, 2)``, ``discs (M, 3)``
    rows ``[x, y, r]``. Unset fields are zero / False; the goal defaults far away, the
    respawn point (``start``) to ``position``.

    ``slots``, ``num_segments`` and ``num_discs`` pad the state with inactive robots
    (parked far apart, far away) and masked obstacles, so scenes of different sizes share
    one compiled program."""
    position = np.asarray(position, np.float32).reshape(-1, 2)
    n = position.shape[0]
    if slots is not None and slots > n:
        state = build_state(
            position,
            goal,
            heading=heading,
            velocity=velocity,
            command=command,
            radius=radius,
            active=active,
            arrived=arrived,
            collided=collided,
            segments=segments,
            discs=discs,
            step=step,
            start=start,
            robot_step=robot_step,
            num_segments=num_segments,
            num_discs=num_discs,
        )
        extra = slots - n
        park = 1e4 + 10.0 * np.stack([np.arange(extra), np.zeros(extra)], -1)
        pad = lambda x, fill: jnp.concatenate([x, jnp.asarray(fill, x.dtype)])
        return state.replace(
            position=pad(state.position, park),
            goal=pad(state.goal, park),
            heading=pad(state.heading, np.zeros(extra)),
            velocity=pad(state.velocity, np.zeros((extra, 2))),
            command=pad(state.command, np.zeros((extra, 2))),
            radius=pad(state.radius, np.full(extra, 0.2)),
            active=pad(state.active, np.zeros(extra, bool)),
            arrived=pad(state.arrived, np.zeros(extra, bool)),
            collided=pad(state.collided, np.zeros(extra, bool)),
            start=pad(state.start, park),
            start_heading=pad(state.start_heading, np.zeros(extra)),
            slot=pad(state.slot, np.zeros(extra, bool)),
            robot_step=pad(state.robot_step, np.zeros(extra, np.int32)),
        )
    f32 = lambda x, shape: np.broadcast_to(np.asarray(x, np.float32), shape).copy()
    b = lambda x: np.zeros(n, bool) if x is None else np.asarray(x, bool).reshape(n)
    goal = f32([100.0, 100.0] if goal is None else goal, (n, 2))
    segments = np.zeros((0, 2, 2), np.float32) if segments is None else segments
    segments = np.asarray(segments, np.float32).reshape(-1, 2, 2)
    discs = np.zeros((0, 3), np.float32) if discs is None else discs
    discs = np.asarray(discs, np.float32).reshape(-1, 3)
    seg_mask = np.ones(len(segments), bool)
    disc_mask = np.ones(len(discs), bool)
    if num_segments is not None and num_segments > len(segments):
        extra = num_segments - len(segments)
        segments = np.concatenate([segments, np.zeros((extra, 2, 2), np.float32)])
        seg_mask = np.concatenate([seg_mask, np.zeros(extra, bool)])
    if num_discs is not None and num_discs > len(discs):
        extra = num_discs - len(discs)
        discs = np.concatenate([discs, np.zeros((extra, 3), np.float32)])
        disc_mask = np.concatenate([disc_mask, np.zeros(extra, bool)])
    return EnvState(
        position=jnp.asarray(position),
        heading=jnp.asarray(f32(0.0 if heading is None else heading, (n,))),
        velocity=jnp.asarray(f32(0.0 if velocity is None else velocity, (n, 2))),
        command=jnp.asarray(f32(0.0 if command is None else command, (n, 2))),
        goal=jnp.asarray(goal),
        radius=jnp.asarray(f32(radius, (n,))),
        active=jnp.asarray(np.ones(n, bool) if active is None else b(active)),
        arrived=jnp.asarray(b(arrived)),
        collided=jnp.asarray(b(collided)),
        segment=jnp.asarray(segments),
        segment_mask=jnp.asarray(seg_mask),
        disc_position=jnp.asarray(discs[:, :2]),
        disc_radius=jnp.asarray(discs[:, 2]),
        disc_mask=jnp.asarray(disc_mask),
        step=jnp.asarray(step, jnp.int32),
        start=jnp.asarray(position if start is None else f32(start, (n, 2))),
        start_heading=jnp.asarray(f32(0.0 if heading is None else heading, (n,))),
        slot=jnp.asarray(np.ones(n, bool) if active is None else b(active)),
        robot_step=jnp.asarray(np.broadcast_to(np.asarray(robot_step, np.int32), (n,)).copy()),
    )


@pytest.fixture(scope="session")
def make_state():
    """The :func:`build_state` helper (test modules cannot import each other under
    ``--import-mode=importlib``)."""
    return build_state


def _flat_leaves(tree) -> dict:
    """``{path: numpy array}`` with PRNG keys as their raw data."""
    import jax
    import jax.numpy as jnp

    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out[jax.tree_util.keystr(path)] = np.asarray(leaf)
    return out


def _assert_bitwise_equal(a, b) -> None:
    fa, fb = _flat_leaves(a), _flat_leaves(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k].dtype == fb[k].dtype and fa[k].shape == fb[k].shape, k
        assert fa[k].tobytes() == fb[k].tobytes(), k


@pytest.fixture(scope="session")
def assert_bitwise_equal():
    """``assert_bitwise_equal(a, b)``: same tree, dtypes, shapes and bytes (PRNG keys by
    their data). For the same program run twice (resume, determinism) only."""
    return _assert_bitwise_equal


def _perturbed_params(network, kappa: int, seed: int = 0):
    import jax

    from rvojax.networks import init_params

    @jax.jit
    def perturbed(key):
        # Off the initial values (which hold many exact zeros and ones).
        leaves, tree = jax.tree.flatten(init_params(network, key, kappa))
        keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
        noisy = [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
        return jax.tree.unflatten(tree, noisy)

    return perturbed(jax.random.key(seed))


@pytest.fixture(scope="session")
def make_perturbed_params():
    """``make_perturbed_params(network_config, kappa, seed=0)``: network parameters off
    their initial values, so round trips cannot pass on zeros and ones."""
    return _perturbed_params


@pytest.fixture(scope="module")
def persistent_compilation_cache(tmp_path_factory):
    """A persistent XLA cache for one test module (opt in with
    ``pytestmark = pytest.mark.usefixtures("persistent_compilation_cache")``): programs
    rebuilt from scratch (determinism and resume checks) compile once. The previous
    settings are restored afterwards."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    old = {name: getattr(jax.config, name) for name in names}
    jax.config.update(names[0], str(tmp_path_factory.getbasetemp() / "xla-cache"))
    jax.config.update(names[1], 0.0)
    jax.config.update(names[2], -1)
    compilation_cache.reset_cache()
    yield
    for name, value in old.items():
        jax.config.update(name, value)
    compilation_cache.reset_cache()


def _ramp_speeds(distance, tolerance, mu=0.5, speed=1.5, dt=0.1) -> list[float]:
    """Forward speeds (m/s), one per step, of a lone robot aimed at its goal that
    accelerates by ``mu`` per step (increment clipped to 1) up to ``speed`` until within
    ``tolerance`` of a goal ``distance`` away: a plain 1-d count, independent of the
    simulator. Its length is the arrival step."""
    travelled, velocity, speeds = 0.0, 0.0, []
    while distance - travelled > tolerance:
        velocity = min(speed, velocity + mu)
        travelled += velocity * dt
        speeds.append(velocity)
    return speeds


@pytest.fixture(scope="session")
def ramp_speeds():
    """:func:`_ramp_speeds`, the hand count shared by the rollout and evaluation tests."""
    return _ramp_speeds
