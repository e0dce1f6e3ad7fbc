"""The NumPy runtime (rvojax/runtime.py) against the simulator and the JAX policy.

Robots of simulated episodes (circle, random, and a circle through static discs and
walls) are driven one by one through their own NumPy :class:`~rvojax.runtime.Controller`
while the batched simulator steps them: every controller's observation must equal the
simulator's, its command and ``(v, omega)`` the simulator's conversion, the network's
actions the JAX policy's, the StableHLO artifact's and the ONNX model's, and the
circle episode must
retrace the batched rollout. Then the runtime alone: it imports with JAX and flax
blocked (the exported copy, and ``rvojax.runtime`` through the package), and every
damaged export directory or bad argument raises one error naming it.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import runtime
from rvojax.config import smoke_config
from rvojax.env import EnvParams, NavigationEnv
from rvojax.export import ONNX_FILE, export_policy, load_stablehlo, onnx_session, run_onnx
from rvojax.observation import Observation
from rvojax.policy import load_policy, policy_from_params
from rvojax.scenarios import CircleScenario

ROBOTS, SEGMENTS, DISCS = 10, 2, 2
# float32 round-off of features up to ~5 (r_e) and of actions in [-1, 1].
OBS_TOL = 2e-5
ACTION_TOL = 1e-5


def _circle(rotation: float) -> tuple[np.ndarray, np.ndarray]:
    """Starts on a circle of radius 4 m (rotated), goals antipodal: ``(N, 2)`` each."""
    angle = 2.0 * np.pi * np.arange(ROBOTS) / ROBOTS + rotation
    start = 4.0 * np.stack([np.cos(angle), np.sin(angle)], -1)
    return start, -start


def _random(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals uniform in a 10 m square, all 2N points at least 1 m apart."""
    points = []
    while len(points) < 2 * ROBOTS:
        p = rng.uniform(-5.0, 5.0, 2)
        if all(np.hypot(*(p - q)) >= 1.0 for q in points):
            points.append(p)
    points = np.array(points)
    return points[:ROBOTS], points[ROBOTS:]


SCENES = ("circle", "random", "obstacles")
# Two short walls and two discs in the middle of the obstacle scene's circle.
WALLS = [[[-1.5, 1.2], [-0.3, 1.8]], [[0.5, -1.6], [1.7, -0.9]]]
DISCS_XYR = [[0.8, 0.3, 0.3], [-0.6, -0.7, 0.25]]


@pytest.fixture(scope="module")
def starts(make_state):
    """Each scene's initial state, all of one padded shape (10 robots, 2 segments, 2
    discs), so one compiled ``step_env`` serves them all. Built with NumPy: no scenario
    generator needs compiling."""
    rng = np.random.default_rng(3)
    layouts = {
        "circle": (*_circle(rng.uniform(0, 2 * np.pi)), {}),
        "random": (*_random(rng), {}),
        "obstacles": (*_circle(0.1), dict(segments=WALLS, discs=DISCS_XYR)),
    }
    return {
        name: make_state(
            start,
            goal,
            heading=rng.uniform(-np.pi, np.pi, ROBOTS),
            num_segments=SEGMENTS,
            num_discs=DISCS,
            **extra,
        )
        for name, (start, goal, extra) in layouts.items()
    }


@pytest.fixture(scope="module")
def policy():
    return load_policy("default")


@pytest.fixture(scope="module")
def params(policy):
    return policy.evaluation_params()


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory, policy):
    out = tmp_path_factory.mktemp("runtime") / "export"
    return export_policy(policy, out, check=False, onnx=True)


@pytest.fixture(scope="module")
def exported(export_dir):
    return runtime.load(export_dir)


@pytest.fixture(scope="module")
def simulator():
    """Jitted ``observe`` and ``step_env`` (they depend on kappa and shapes only)."""
    env = NavigationEnv(CircleScenario(num_robots=ROBOTS))
    return env, jax.jit(env.observe), jax.jit(env.step_env)


def _robot_inputs(s, i: int, present: np.ndarray) -> dict:
    """Robot ``i``'s :meth:`Controller.step` arguments from a NumPy state ``s``."""
    others = np.flatnonzero(present & (np.arange(len(present)) != i))
    return dict(
        position=s.position[i],
        heading=s.heading[i],
        velocity=s.velocity[i],
        goal=s.goal[i],
        neighbour_position=s.position[others],
        neighbour_velocity=s.velocity[others],
        neighbour_radius=s.radius[others],
        neighbour_static=(s.arrived | s.collided)[others],
        disc_position=s.disc_position[s.disc_mask],
        disc_radius=s.disc_radius[s.disc_mask],
        segments=s.segment[s.segment_mask],
    )


def _drive(exported, simulator, params, start, max_steps: int) -> dict:
    """Step one episode with every moving robot acting through its own NumPy controller.

    Returns the positions ``(T + 1, N, 2)``, the final state, the simulator's
    observations of the moving robots and the controllers' ones, and the largest gaps
    between each controller's command and ``(v, omega)`` and the simulator's."""
    _, observe, step = simulator
    state, key = start, jax.random.key(0)
    obs = observe(state, params)
    controllers = [runtime.Controller(exported, radius=0.2) for _ in range(ROBOTS)]
    positions = [np.asarray(state.position)]
    seen, built = [], []
    gaps = {"command": 0.0, "linear": 0.0, "angular": 0.0}
    for _ in range(max_steps):
        s, o = jax.device_get((state, obs))
        present = s.active & ~(s.collided & params.remove_collided)
        moving = s.active & ~s.arrived & ~s.collided
        action = np.zeros((ROBOTS, 2), np.float32)
        for i in np.flatnonzero(moving):
            controllers[i].step(**_robot_inputs(s, i, present))
            last = controllers[i].last
            action[i] = last.action
            built.append(last.observation)
            seen.append((o.proprio[i], o.neighbours[i], o.neighbour_mask[i]))
        obs, state, _, _, _, info = step(key, state, action, params)
        new, info = jax.device_get((state, info))
        for i in np.flatnonzero(moving):
            last = controllers[i].last
            gaps["command"] = max(gaps["command"], np.abs(new.command[i] - last.command).max())
            gaps["linear"] = max(gaps["linear"], abs(float(info["speed"][i]) - last.linear))
            turned = runtime.wrap_angle(new.heading[i] - s.heading[i] - last.angular * params.dt)
            gaps["angular"] = max(gaps["angular"], abs(float(turned)) / params.dt)
        positions.append(new.position)
        if bool(info["episode_done"]):
            break
    return dict(positions=np.stack(positions), state=new, seen=seen, built=built, gaps=gaps)


@pytest.fixture(scope="module")
def driven(exported, simulator, params, starts):
    """Each scene's episode, driven robot by robot (the circle to its end)."""
    steps = {"circle": params.max_steps, "random": 80, "obstacles": 90}
    return {name: _drive(exported, simulator, params, starts[name], steps[name]) for name in SCENES}


def _near_tie_swaps(built: np.ndarray, seen: np.ndarray) -> int:
    """Slots of ``built`` that hold another slot's neighbour of ``seen``; assert each
    such pair is a near-tie (``d`` and ``r_e`` equal within float32 round-off), the one
    case where the two computations may order neighbours differently."""
    close = lambda a, b: np.abs(a - b).max() <= OBS_TOL
    swaps = 0
    for k in range(len(seen)):
        if close(built[k], seen[k]):
            continue
        twins = [j for j in range(len(seen)) if close(built[k], seen[j])]
        assert twins and close(seen[twins[0], 6:], seen[k, 6:]), (built, seen)
        swaps += 1
    return swaps


def _assert_observations_match(run):
    """The runtime's observations of a :func:`_drive` run equal the simulator's, up to
    near-tie slot swaps; rare: e.g. two walls at the same distance to within a rounding
    step."""
    swaps = 0
    for built, (proprio, neighbours, mask) in zip(run["built"], run["seen"], strict=True):
        np.testing.assert_array_equal(built.neighbour_mask, mask)
        np.testing.assert_allclose(built.proprio, proprio, rtol=0, atol=OBS_TOL)
        swaps += _near_tie_swaps(built.neighbours, neighbours)
    assert swaps <= 0.01 * len(run["built"]), swaps


def _assert_commands_match(run):
    """The runtime's commands and ``(v, omega)`` of a :func:`_drive` run equal the
    simulator's."""
    gaps = run["gaps"]
    assert gaps["command"] <= 1e-6 and gaps["linear"] <= 1e-5 and gaps["angular"] <= 1e-4, gaps


@pytest.mark.parametrize("name", SCENES)
def test_observation_builder_equals_the_simulators(driven, name):
    run = driven[name]
    assert len(run["built"]) > 200
    _assert_observations_match(run)


@pytest.mark.parametrize("name", SCENES)
def test_controller_commands_and_conversion_equal_the_simulators(driven, name):
    _assert_commands_match(driven[name])


def test_a_policy_observing_its_velocity_is_deployed_so(tmp_path, simulator, policy, starts):
    """A policy trained with ``env.observation_judges_velocity`` exports the switch, and
    its controllers judge ``r_e`` on the robot's velocity: the obstacle scene driven robot
    by robot gives the simulator's observations and commands under the switch."""
    judging = smoke_config(env=EnvParams(observation_judges_velocity=True))
    judging = dataclasses.replace(judging, network=policy.config.network, kappa=policy.config.kappa)
    trained = policy_from_params(judging, policy.params, "judging")
    exported = runtime.load(export_policy(trained, tmp_path / "export", check=False))
    assert exported.constants.observation_judges_velocity
    params = trained.evaluation_params()
    assert params.observation_judges_velocity
    run = _drive(exported, simulator, params, starts["obstacles"], 60)
    seen = np.array([neighbours[..., 7] for _, neighbours, _ in run["seen"]])
    assert (seen > 0).mean() > 0.05  # collision times were judged, not all zero
    _assert_observations_match(run)
    _assert_commands_match(run)


def test_controller_retraces_the_batched_rollout(driven, simulator, params, policy, starts):
    """A 10-robot circle episode driven robot by robot through the NumPy controllers
    follows the batched simulator stepped with the JAX policy (every robot's action in
    one call, as ``rvojax.rollout`` does) within 1e-4 m, to the same outcome."""
    _, observe, step = simulator
    state, key = starts["circle"], jax.random.key(0)
    obs = observe(state, params)
    positions = [np.asarray(state.position)]
    for _ in range(params.max_steps):
        obs, state, _, _, _, info = step(key, state, policy.act(obs), params)
        positions.append(np.asarray(state.position))
        if bool(info["episode_done"]):
            break
    run, final = driven["circle"], jax.device_get(state)
    assert len(run["positions"]) == len(positions)
    gap = np.abs(run["positions"] - np.stack(positions)).max()
    assert gap <= 1e-4, gap
    assert final.arrived.all() and not final.collided.any()  # the episode succeeds
    np.testing.assert_array_equal(run["state"].arrived, final.arrived)
    np.testing.assert_array_equal(run["state"].collided, final.collided)


def test_actions_equal_the_jax_policy_and_the_compiled_artifacts(
    driven, exported, export_dir, policy
):
    """The network on every observation of the driven episodes: NumPy runtime, JAX
    policy, StableHLO artifact and ONNX model (ONNX Runtime) agree within 1e-5."""
    seen = [x for run in driven.values() for x in run["seen"]]
    proprio, neighbours, mask = (np.stack(column) for column in zip(*seen, strict=True))
    assert len(proprio) >= 1800 and len(set(mask.sum(1).tolist())) >= 3
    reference = np.asarray(policy.act(Observation(*map(jnp.asarray, (proprio, neighbours, mask)))))
    numpy_actions = exported.act(proprio, neighbours, mask)
    stablehlo_actions = np.asarray(load_stablehlo(export_dir).call(proprio, neighbours, mask))
    assert np.abs(numpy_actions - reference).max() <= ACTION_TOL
    assert np.abs(stablehlo_actions - reference).max() <= ACTION_TOL
    onnx_actions = run_onnx(onnx_session(export_dir / ONNX_FILE), proprio, neighbours, mask)
    assert np.abs(onnx_actions - reference).max() <= ACTION_TOL
    # Batched rows and one robot at a time take different paths through the GRU (the
    # single-robot layout of runtime.SingleRobotLayout): every count of neighbours.
    rows = [int(np.flatnonzero(mask.sum(1) == count)[0]) for count in np.unique(mask.sum(1))]
    rows += list(range(0, len(proprio), 37))
    one_at_a_time = np.concatenate(
        [exported.act(proprio[[i]], neighbours[[i]], mask[[i]]) for i in rows]
    )
    np.testing.assert_allclose(one_at_a_time, numpy_actions[rows], rtol=0, atol=1e-6)


def test_any_mask_pattern_and_batch_shape(exported, export_dir, policy):
    """Masks with gaps (not only padding first): the JAX masked GRU's results, from the
    NumPy runtime and the ONNX model; extra batch axes and an empty batch keep their
    shapes."""
    rng = np.random.default_rng(1)
    k = exported.kappa
    mask = rng.random((ROBOTS, k)) < 0.5  # the (10, ...) shape the JAX policy compiled
    proprio = rng.normal(size=(ROBOTS, 6)).astype(np.float32)
    neighbours = (rng.normal(size=(ROBOTS, k, 8)) * mask[..., None]).astype(np.float32)
    reference = policy.act(Observation(*map(jnp.asarray, (proprio, neighbours, mask))))
    got = exported.act(proprio, neighbours, mask.astype(np.int8))
    assert np.abs(got - np.asarray(reference)).max() <= ACTION_TOL
    onnx_actions = run_onnx(onnx_session(export_dir / ONNX_FILE), proprio, neighbours, mask)
    assert np.abs(onnx_actions - np.asarray(reference)).max() <= ACTION_TOL
    for i in range(ROBOTS):  # one observation at a time: the single-robot path
        single = exported.act(proprio[i], neighbours[i], mask[i])
        np.testing.assert_allclose(single, got[i], rtol=0, atol=1e-6)
    shaped = exported.act(
        proprio.reshape(2, 5, 6), neighbours.reshape(2, 5, k, 8), mask.reshape(2, 5, k)
    )
    np.testing.assert_array_equal(shaped.reshape(ROBOTS, 2), got)
    assert exported.act(proprio[:0], neighbours[:0], mask[:0]).shape == (0, 2)


# ----------------------------------------------------------------- runtime alone


BLOCKED_IMPORT = """
import importlib.abc, json, sys

BLOCKED = ("jax", "jaxlib", "flax", "optax", "orbax")

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked")

sys.meta_path.insert(0, Blocker())
export_dir, repository = sys.argv[1], sys.argv[2]
sys.path[:0] = [export_dir, repository]
import rvojax_runtime as copied  # the export's own copy
import rvojax.runtime as packaged  # through the package and its __init__
out = []
for rt in (copied, packaged):
    controller = rt.Controller(rt.load(export_dir))
    out.append(controller.step([0.0, 0.0], 0.3, [0.5, 0.2], [4.0, 4.0],
                               neighbour_position=[[1.0, 1.0], [2.0, -1.0]],
                               neighbour_velocity=[[-0.5, -0.5], [0.0, 0.0]],
                               neighbour_static=[False, True]))
loaded = sorted(m for m in sys.modules if m.split(".")[0] in (*BLOCKED, "rvojax"))
print(json.dumps({"out": out, "loaded": loaded, "file": packaged.__file__}))
"""


def test_runtime_runs_with_jax_and_flax_blocked(export_dir, exported):
    """The exported copy and ``rvojax.runtime`` imported through the package both
    import and act with only NumPy: a meta-path finder refuses jax, jaxlib, flax, optax
    and orbax, and the package loads nothing but its lazy ``__init__`` and the runtime."""
    repository = Path(runtime.__file__).parents[1]
    result = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(BLOCKED_IMPORT), str(export_dir), str(repository)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    got = json.loads(result.stdout)
    assert got["loaded"] == ["rvojax", "rvojax.runtime"]
    assert Path(got["file"]) == Path(runtime.__file__)
    controller = runtime.Controller(exported)
    expected = controller.step(
        [0.0, 0.0],
        0.3,
        [0.5, 0.2],
        [4.0, 4.0],
        neighbour_position=[[1.0, 1.0], [2.0, -1.0]],
        neighbour_velocity=[[-0.5, -0.5], [0.0, 0.0]],
        neighbour_static=[False, True],
    )
    assert got["out"] == [list(expected)] * 2


LAZY_PACKAGE = """
import json, sys
import rvojax
before = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "flax", "rvojax"))
from rvojax import NavigationEnv
print(json.dumps({"before": before, "dir": dir(rvojax), "all": rvojax.__all__,
                  "env": rvojax.env.NavigationEnv is NavigationEnv, "jax": "jax" in sys.modules}))
"""


def test_the_package_loads_its_names_on_first_use():
    """``import rvojax`` loads nothing else (PEP 562); its public names, listed in
    ``__all__`` and ``dir()``, and the simulator's submodules load when asked for."""
    repository = Path(runtime.__file__).parents[1]
    result = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(LAZY_PACKAGE)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=repository,
    )
    assert result.returncode == 0, result.stderr
    got = json.loads(result.stdout)
    assert got["before"] == ["rvojax"]
    assert set(got["all"]) <= set(got["dir"]) and "load_policy" in got["all"]
    assert got["env"] and got["jax"]


def test_an_exported_policy_pickles(exported):
    """A loaded policy goes to another process whole (its per-thread GRU buffers are
    made anew there)."""
    copy = pickle.loads(pickle.dumps(exported))
    args = ([0.0, 0.0], 0.3, [0.5, 0.2], [4.0, 4.0])
    ahead = dict(neighbour_position=[[1.0, 1.0]], neighbour_velocity=[[-0.5, -0.5]])
    assert runtime.Controller(copy).step(*args, **ahead) == runtime.Controller(exported).step(
        *args, **ahead
    )


def _crowd(rng: np.random.Generator, robots: int):
    """A robot among ``robots`` others (some static, one nearly on top of it, some out
    of range), two static discs and a wall: ``(RobotState, Surroundings)``."""
    position = rng.uniform(-5.0, 5.0, (robots, 2))
    position[0] = [0.05, -0.02]
    velocity = rng.uniform(-1.0, 1.0, (robots, 2)) * (rng.random((robots, 1)) < 0.8)
    robot = runtime.RobotState.make(
        rng.uniform(-0.1, 0.1, 2),
        rng.uniform(-3, 3),
        rng.uniform(-1, 1, 2),
        [3.0, 2.0],
        0.2,
        rng.uniform(-1.5, 1.5, 2),
    )
    surroundings = runtime.Surroundings.make(
        position,
        velocity,
        rng.uniform(0.1, 0.3, robots),
        rng.random(robots) < 0.3,
        rng.uniform(-3.0, 3.0, (2, 2)),
        [0.3, 0.4],
        [[[-2.0, 1.5], [1.0, 2.5]]],
    )
    return robot, surroundings


def test_crowds_take_the_array_path_to_the_same_observation(exported, monkeypatch):
    """Beyond ``_SCALAR_CANDIDATES`` disc candidates the observation computes them on
    arrays (``_disc_rows``); it must give what the candidate-by-candidate path gives
    (which the episodes above hold to the simulator)."""
    rng = np.random.default_rng(5)
    scenes = [_crowd(rng, robots) for robots in rng.integers(runtime._SCALAR_CANDIDATES, 60, 200)]
    observations = {}
    for name, limit in (("arrays", runtime._SCALAR_CANDIDATES), ("scalars", 10**9)):
        monkeypatch.setattr(runtime, "_SCALAR_CANDIDATES", limit)
        observations[name] = [
            runtime.observe(robot, s, exported.constants, exported.kappa) for robot, s in scenes
        ]
    hits = 0
    for got, want in zip(observations["arrays"], observations["scalars"], strict=True):
        np.testing.assert_array_equal(got.proprio, want.proprio)
        np.testing.assert_array_equal(got.neighbour_mask, want.neighbour_mask)
        np.testing.assert_allclose(got.neighbours, want.neighbours, rtol=0, atol=OBS_TOL)
        hits += int(np.count_nonzero(want.neighbours[:, 7]))
    assert hits > 100  # collision times computed on both paths, not only zeros


def test_controller_carries_its_command_and_stops_at_the_goal(exported):
    controller = runtime.Controller(exported)
    assert controller.radius == np.float32(0.2)  # the export's training radius
    v, omega = controller.step([0.0, 0.0], 0.0, [0.0, 0.0], [3.0, 0.0])
    assert 0.0 < v <= 1.5 and abs(omega) <= 1.5  # it sets off, within the limits
    first = controller.last
    np.testing.assert_array_equal(first.observation.proprio[2:4], [1.5, 0.0])
    assert not first.observation.neighbour_mask.any()
    controller.step([0.1, 0.0], 0.0, [v, 0.0], [3.0, 0.0], neighbour_position=[[1.0, 0.0]])
    # The second observation judges the first call's command.
    robot = runtime.RobotState.make([0.1, 0.0], 0.0, [v, 0.0], [3.0, 0.0], 0.2, first.command)
    ahead = runtime.Surroundings.make([[1.0, 0.0]])
    expected = runtime.observe(robot, ahead, exported.constants, exported.kappa)
    for got, want in zip(controller.last.observation, expected, strict=True):
        np.testing.assert_array_equal(got, want)

    # r_e: a command toward the robot 0.9 m ahead expects a collision, one across not;
    # a policy judging its velocity (moving toward it) sees the collision either way.
    def r_e(command, judges_velocity):
        constants = dataclasses.replace(
            exported.constants, observation_judges_velocity=judges_velocity
        )
        state = runtime.RobotState.make([0.1, 0.0], 0.0, [1.0, 0.0], [3.0, 0.0], 0.2, command)
        return runtime.observe(state, ahead, constants, exported.kappa).neighbours[-1, 7]

    collision = pytest.approx(1.0 / (0.3 / 1.0 + 0.2))
    assert r_e([1.0, 0.0], False) == collision and r_e([0.0, 1.0], False) == 0.0
    assert r_e([1.0, 0.0], True) == collision == r_e([0.0, 1.0], True)
    assert controller.step([2.95, 0.0], 0.0, [0.5, 0.0], [3.0, 0.0]) == (0.0, 0.0)
    assert controller.last.arrived
    controller.reset()
    assert controller.last is None


# ------------------------------------------------------------------- bad inputs


def _rewrite(directory: Path, edit) -> None:
    """Edit policy.json with ``edit(meta)``, keeping it consistent otherwise."""
    file = directory / runtime.POLICY_JSON
    meta = json.loads(file.read_text())
    edit(meta)
    file.write_text(json.dumps(meta))


def _replace_params(directory: Path, edit) -> None:
    """Rewrite params.npz with ``edit(arrays)`` and record its new size and checksum."""
    file = directory / runtime.PARAMS_FILE
    with np.load(file) as archive:
        arrays = dict(archive)
    edit(arrays)
    np.savez(file, **arrays)
    entry = {"bytes": file.stat().st_size, "sha256": runtime.sha256_file(file)}
    _rewrite(directory, lambda meta: meta["files"].update({runtime.PARAMS_FILE: entry}))


def _set_param(name, value):
    return lambda arrays: arrays.update({name: value})


W_HIDDEN = "encoder/forward_gru/w_hidden"
DAMAGE = {
    "missing file": (lambda d: (d / "act.stablehlo").unlink(), "act.stablehlo: missing"),
    "extra file": (lambda d: (d / "notes.txt").write_text("hi"), r"unexpected file.*notes"),
    "edited file": (
        lambda d: (d / "act.stablehlo").write_bytes(b"x" * (d / "act.stablehlo").stat().st_size),
        "SHA-256 does not match",
    ),
    "truncated file": (
        lambda d: (d / "params.npz").write_bytes((d / "params.npz").read_bytes()[:100]),
        "bytes",
    ),
    "not json": (lambda d: (d / "policy.json").write_text("{nope"), "not valid JSON"),
    "format version": (
        lambda d: _rewrite(d, lambda m: m.update(format_version=2)),
        "unknown format_version 2",
    ),
    "network": (
        lambda d: _rewrite(d, lambda m: m["network"].update(activation="swish")),
        "network.activation",
    ),
    "layout": (
        lambda d: _rewrite(d, lambda m: m["observation"]["proprio"].update(shape=["batch", 7])),
        "observation.proprio",
    ),
    "constant range": (
        lambda d: _rewrite(d, lambda m: m["env_params"].update(action_scale=-1.0)),
        r"env_params.action_scale = -1.0 is outside the allowed range \(0.0, 10000.0\]",
    ),
    "unknown option": (
        lambda d: _rewrite(d, lambda m: m["env_params"].update(future_rule=True)),
        "env_params.future_rule = True .* does not implement",
    ),
    "non-finite parameter": (
        lambda d: _replace_params(d, _set_param(W_HIDDEN, np.full((64, 192), np.nan, "f4"))),
        f"parameter {W_HIDDEN} holds NaN",
    ),
    "parameter shape": (
        lambda d: _replace_params(d, _set_param(W_HIDDEN, np.zeros((64, 191), "f4"))),
        rf"parameter {W_HIDDEN} has shape \(64, 191\), .* needs \(64, 192\)",
    ),
    "pickled parameter": (
        lambda d: _replace_params(d, _set_param(W_HIDDEN, np.array([{"a": 1}], dtype=object))),
        rf"parameter {W_HIDDEN} has shape \(1,\)",
    ),
    "missing parameter": (
        lambda d: _replace_params(d, lambda arrays: arrays.pop(W_HIDDEN)),
        rf"missing \['{W_HIDDEN}'\]",
    ),
}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_damaged_export_directories_raise_one_clear_error(export_dir, tmp_path, case):
    directory = shutil.copytree(export_dir, tmp_path / "copy")
    damage, message = DAMAGE[case]
    damage(directory)
    with pytest.raises(runtime.ExportError, match=message):
        runtime.load(directory)


def test_a_pickled_array_is_never_unpickled(export_dir, tmp_path):
    """An object array of the right shape is refused by its dtype, from the header."""
    directory = shutil.copytree(export_dir, tmp_path / "copy")
    pickled = np.empty((64, 192), dtype=object)
    _replace_params(directory, _set_param(W_HIDDEN, pickled))
    with pytest.raises(runtime.ExportError, match="dtype object, expected float32"):
        runtime.load(directory)


def test_simulator_options_the_runtime_lacks_are_refused(export_dir, tmp_path):
    """An option of EnvParams at a non-default value (here any boolean the export
    recorded at False, e.g. an authors'-simulator rule) cannot be deployed silently."""
    directory = shutil.copytree(export_dir, tmp_path / "copy")
    meta = json.loads((directory / runtime.POLICY_JSON).read_text())
    flags = [
        name
        for name, value in meta["env_defaults"].items()
        if value is False and name not in (*runtime.SIMULATOR_FIELDS, *runtime.CONTROL_SWITCHES)
    ]
    if not flags:
        pytest.skip("EnvParams has no boolean option beyond the simulator's own")
    _rewrite(directory, lambda m: m["env_params"].update({flags[0]: True}))
    with pytest.raises(runtime.ExportError, match=f"env_params.{flags[0]} = True"):
        runtime.load(directory)


def test_not_a_directory(tmp_path):
    with pytest.raises(runtime.ExportError, match="not a directory"):
        runtime.load(tmp_path / "nothing")


K = 5
BAD_OBSERVATIONS = {
    "proprio shape": ((4, 5), (4, K, 8), (4, K), r"proprio must have shape \(\.\.\., 6\)"),
    "kappa": ((4, 6), (4, K + 1, 8), (4, K + 1), r"neighbours must have shape \(4, 5, 8\)"),
    "batch": ((4, 6), (3, K, 8), (3, K), r"neighbours must have shape \(4, 5, 8\)"),
    "mask": ((4, 6), (4, K, 8), (4, K, 1), r"neighbour_mask must have shape \(4, 5\)"),
}


@pytest.mark.parametrize("case", list(BAD_OBSERVATIONS))
def test_observations_of_the_wrong_shape(exported, case):
    *shapes, message = BAD_OBSERVATIONS[case]
    args = [np.zeros(shape, np.float32) for shape in shapes]
    with pytest.raises(runtime.InputError, match=message):
        exported.act(*args)


def test_non_finite_or_non_boolean_observations(exported):
    good = [np.zeros((2, 6)), np.zeros((2, K, 8)), np.zeros((2, K), bool)]
    with pytest.raises(runtime.InputError, match="neighbours holds NaN"):
        exported.act(good[0], np.full((2, K, 8), np.nan), good[2])
    with pytest.raises(runtime.InputError, match="neighbour_mask must be boolean"):
        exported.act(good[0], good[1], np.full((2, K), 2))


BAD_CONTROLS = {
    "position": (dict(position=[np.nan, 0.0]), "position holds NaN"),
    "goal": (dict(goal=[1.0, 2.0, 3.0]), r"goal must have shape \(2,\)"),
    "heading": (dict(heading=[0.0, 1.0]), "heading must be a number"),
    "neighbour velocity": (
        dict(neighbour_position=[[1.0, 0.0]], neighbour_velocity=[[0.0, 0.0], [1.0, 0.0]]),
        r"neighbour_velocity must have shape \(1, 2\)",
    ),
    "neighbour radius": (
        dict(neighbour_position=[[1.0, 0.0]], neighbour_radius=-0.2),
        "neighbour_radius must be >= 0",
    ),
    "static flags": (
        dict(neighbour_position=[[1.0, 0.0]], neighbour_static=[1]),
        "neighbour_static must be boolean",
    ),
    "segments": (dict(segments=[[0.0, 1.0, 2.0, 3.0]]), r"segments must have shape \(s, 2, 2\)"),
}


@pytest.mark.parametrize("case", list(BAD_CONTROLS))
def test_controller_arguments_are_checked(exported, case):
    changes, message = BAD_CONTROLS[case]
    args = dict(position=[0.0, 0.0], heading=0.0, velocity=[0.0, 0.0], goal=[3.0, 0.0])
    args.update(changes)
    with pytest.raises(runtime.InputError, match=message):
        runtime.Controller(exported).step(**args)
    with pytest.raises(runtime.InputError, match="radius"):
        runtime.Controller(exported, radius=0.0)


def test_the_controller_uses_the_policys_evaluation_constants(exported, params):
    for name in runtime.CONTROL_FIELDS:
        assert getattr(exported.constants, name) == np.float32(getattr(params, name)), name
