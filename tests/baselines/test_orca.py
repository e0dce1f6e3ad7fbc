"""ORCA / NH-ORCA baselines: parity with the real RVO2 (pyrvo), robustness, controllers.

RVO2 computes in float32 without fused multiply-adds; XLA's CPU backend fuses ``a*b - c*d``
into FMAs, which changes results by an ulp, and RVO2's ``linearProgram3`` amplifies ulps
into visible jumps in ill-conditioned crowds. The parity tests therefore check (1) exact
agreement when XLA is kept from emitting FMAs (a subprocess with
``--xla_cpu_max_isa=AVX``), and (2) in this process, agreement within 1e-4 m/s wherever
RVO2's own output is stable under 1-ulp input perturbations.
"""

from __future__ import annotations

import functools
import itertools
import os
import platform
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pyrvo = pytest.importorskip("pyrvo", reason="pyrvo (RVO2 2.0.3 binding) is the parity reference")

from rvojax import CircleScenario, ConfigError, CorridorScenario, EnvParams, NavigationEnv  # noqa: E402
from rvojax import kinematics as kin  # noqa: E402
from rvojax.baselines import NHOrcaController, OrcaController, OrcaParams, orca_velocities  # noqa: E402
from rvojax.baselines.nh_orca import speed_polygon, trackable_speed, tracking_error_factor  # noqa: E402
from rvojax.baselines.orca import Lines, orca_lines  # noqa: E402
from rvojax.rollout import run_episodes  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _optimized(optimized_compiles):
    """The parity tests compile as the library runs (below): the suite's cheap compile
    mode off for this module and its no-FMA subprocess."""


def test_parity_compiles_with_full_optimisation():
    assert not jax.config.read("jax_disable_most_optimizations")
    assert os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] == "0"  # the subprocess's


# The parity tests compile as the library runs (XLA's FMAs matter there, and the
# float64 trajectories run long enough for optimised code to pay); the other programs
# run for milliseconds: compiled without LLVM's optimisation passes (the same XLA graph,
# about half the compile time).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

N_MAX, S_MAX = 20, 3
NUM_CONFIGS = 1000
PARAMS = OrcaParams(radius_margin=0.0)  # radii are given to both sides as ORCA radii
PARK = 1.0e4


# ------------------------------------------------------------------- configurations


def _crossing(segments: np.ndarray) -> bool:
    """True if some segment straddles another's supporting line (RVO2 would split it)."""
    for i, (a, b) in enumerate(segments):
        for j, (c, d) in enumerate(segments):
            if i == j:
                continue
            side_c = (a[0] - c[0]) * (b[1] - a[1]) - (a[1] - c[1]) * (b[0] - a[0])
            side_d = (a[0] - d[0]) * (b[1] - a[1]) - (a[1] - d[1]) * (b[0] - a[0])
            if side_c * side_d < 0 and min(abs(side_c), abs(side_d)) > 1e-5:
                return True
    return False


def _make_configs(count: int, seed: int) -> list[tuple[np.ndarray, ...]]:
    """Random single-step configurations: 2-20 agents, sparse to heavily overlapping,
    some with zero velocities or coincident centres, 40 % with 1-3 segments."""
    rng = np.random.default_rng(seed)
    configs = []
    for _ in range(count):
        n = int(rng.integers(2, N_MAX + 1))
        box = float(rng.choice([0.5, 1.5, 3.0, 5.0, 8.0], p=[0.1, 0.2, 0.3, 0.2, 0.2]))
        position = rng.uniform(-box, box, (n, 2))
        velocity = rng.uniform(-1, 1, (n, 2)) * rng.uniform(0, 1.5, (n, 1))
        pref = rng.uniform(-1, 1, (n, 2)) * rng.uniform(0, 2.0, (n, 1))
        kind = rng.random()
        if kind < 0.05:
            velocity[:] = 0.0
        elif kind > 0.95:
            position[1] = position[0]  # coincident centres (different velocities)
        radius = rng.uniform(0.15, 0.5, n)
        segments = np.zeros((0, 2, 2))
        if rng.random() < 0.4:
            k = int(rng.integers(1, S_MAX + 1))
            segments = rng.uniform(-box - 1, box + 1, (k, 2, 2))
            while _crossing(segments):
                segments = rng.uniform(-box - 1, box + 1, (k, 2, 2))
        configs.append(
            tuple(np.asarray(x, np.float32) for x in (position, velocity, pref, radius, segments))
        )
    return configs


def _rvo_step(config: tuple[np.ndarray, ...], params: OrcaParams = PARAMS) -> np.ndarray:
    """RVO2's new velocities: one ``do_step`` of a fresh simulator."""
    position, velocity, pref, radius, segments = config
    p = params
    sim = pyrvo.RVOSimulator(
        p.time_step,
        p.neighbor_distance,
        64,
        p.time_horizon,
        p.time_horizon_obstacle,
        0.3,
        p.max_speed,
    )
    for i in range(len(position)):
        sim.add_agent(
            position[i].tolist(),
            p.neighbor_distance,
            64,
            p.time_horizon,
            p.time_horizon_obstacle,
            float(radius[i]),
            p.max_speed,
            velocity[i].tolist(),
        )
        sim.set_agent_pref_velocity(i, pref[i].tolist())
    for segment in segments:
        sim.add_obstacle(segment.tolist())
    sim.process_obstacles()
    sim.do_step()
    return np.array([sim.get_agent_velocity(i).to_tuple() for i in range(len(position))])


def _pad(configs: list[tuple[np.ndarray, ...]]) -> dict[str, np.ndarray]:
    """Stack configurations into ``(C, N_MAX, ...)`` arrays with active/segment masks;
    unused slots are parked far away (and masked)."""
    c = len(configs)
    out = {
        "position": np.zeros((c, N_MAX, 2), np.float32),
        "velocity": np.zeros((c, N_MAX, 2), np.float32),
        "pref_velocity": np.zeros((c, N_MAX, 2), np.float32),
        "radius": np.full((c, N_MAX), 0.3, np.float32),
        "active": np.zeros((c, N_MAX), bool),
        "static": np.zeros((c, N_MAX), bool),
        "segment": np.zeros((c, S_MAX, 2, 2), np.float32),
        "segment_mask": np.zeros((c, S_MAX), bool),
    }
    for k, (position, velocity, pref, radius, segments) in enumerate(configs):
        n, s = len(position), len(segments)
        out["position"][k, :n] = position
        out["position"][k, n:] = PARK + 10.0 * np.arange(N_MAX - n)[:, None]
        out["velocity"][k, :n] = velocity
        out["pref_velocity"][k, :n] = pref
        out["radius"][k, :n] = radius
        out["active"][k, :n] = True
        out["segment"][k, :s] = segments
        out["segment_mask"][k, :s] = True
    return out


_ARG_ORDER = (
    "position",
    "velocity",
    "pref_velocity",
    "radius",
    "active",
    "static",
    "segment",
    "segment_mask",
)


def _batched_orca(params: OrcaParams):
    return jax.jit(jax.vmap(lambda *a: orca_velocities(*a, params)))


@pytest.fixture(scope="module")
def parity_data():
    configs = _make_configs(NUM_CONFIGS, seed=0)
    reference = [_rvo_step(c) for c in configs]
    padded = _pad(configs)
    ours = np.asarray(_batched_orca(PARAMS)(*(padded[k] for k in _ARG_ORDER)))
    return configs, reference, padded, ours


def _errors(ours: np.ndarray, reference: list[np.ndarray]) -> list[np.ndarray]:
    return [np.abs(ours[k, : len(r)] - r).max(axis=1) for k, r in enumerate(reference)]


def _ulp_perturbed(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    step = rng.integers(-1, 2, x.shape)
    up = np.nextafter(x, np.float32(np.inf))
    down = np.nextafter(x, np.float32(-np.inf))
    return np.where(step > 0, up, np.where(step < 0, down, x)).astype(np.float32)


# ---------------------------------------------------------------------- parity tests


def test_parity_single_step_with_rvo2(parity_data):
    """1,000 random configurations in one jitted vmapped call against RVO2's do_step."""
    configs, reference, _, ours = parity_data
    assert all(np.all(np.isfinite(r)) for r in reference)
    assert np.all(np.isfinite(ours))
    errors = _errors(ours, reference)
    flat = np.concatenate(errors)
    assert np.median(flat) < 1e-6
    # Agents beyond 1e-4: RVO2 itself must be ill-conditioned there, i.e. move by a
    # comparable amount when its float32 inputs move by one ulp (XLA's FMAs do less).
    rng = np.random.default_rng(1)
    unexplained = []
    for k, err in enumerate(errors):
        bad = err > 1e-4
        if not np.any(bad):
            continue
        position, velocity, pref, radius, segments = configs[k]
        sensitivity = np.zeros(len(position))
        for _ in range(16):
            moved = _rvo_step(
                (
                    _ulp_perturbed(position, rng),
                    _ulp_perturbed(velocity, rng),
                    pref,
                    radius,
                    segments,
                )
            )
            sensitivity = np.maximum(sensitivity, np.abs(moved - reference[k]).max(axis=1))
        for i in np.flatnonzero(bad & (sensitivity < 0.25 * err)):
            unexplained.append((k, int(i), float(err[i]), float(sensitivity[i])))
    assert not unexplained, f"deviations not explained by RVO2's ulp sensitivity: {unexplained}"
    assert np.mean(flat > 1e-4) < 0.01, f"{np.sum(flat > 1e-4)} of {flat.size} agents > 1e-4"


_EXACT_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    import jax
    from rvojax.baselines.orca import OrcaParams, orca_velocities
    data = np.load(sys.argv[1])
    order = %r
    f = jax.jit(jax.vmap(lambda *a: orca_velocities(*a, OrcaParams(radius_margin=0.0))))
    np.save(sys.argv[2], np.asarray(f(*(data[k] for k in order))))
    """
) % (_ARG_ORDER,)


@pytest.mark.skipif(
    platform.machine().lower() not in ("x86_64", "amd64"),
    reason="--xla_cpu_max_isa=AVX (no FMA) is an x86 flag",
)
def test_parity_exact_without_fma(parity_data, tmp_path):
    """Without fused multiply-adds, rvojax reproduces RVO2's float32 arithmetic: the same
    1,000 configurations agree to 1e-6 m/s (bitwise when measured)."""
    _, reference, padded, _ = parity_data
    inputs, output = tmp_path / "inputs.npz", tmp_path / "out.npy"
    np.savez(inputs, **padded)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_max_isa=AVX").strip()
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("JAX_ENABLE_X64", None)
    done = subprocess.run(
        [sys.executable, "-c", _EXACT_SCRIPT, str(inputs), str(output)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if done.returncode != 0 and "xla_cpu_max_isa" in done.stderr:
        pytest.skip("this XLA build does not know --xla_cpu_max_isa")
    assert done.returncode == 0, done.stderr[-2000:]
    errors = np.concatenate(_errors(np.load(output), reference))
    assert errors.max() <= 1e-6, f"max error {errors.max()}"


def _trajectory_scenario(rng: np.random.Generator, n: int, segments: int):
    points: list[np.ndarray] = []
    while len(points) < 2 * n:
        q = rng.uniform(-5.0, 5.0, 2)
        if all(np.linalg.norm(q - p) > 0.8 for p in points):
            points.append(q)
    pts = np.array(points)
    walls = np.zeros((0, 2, 2))
    while segments:
        walls = rng.uniform(-5.0, 5.0, (segments, 2, 2))
        gaps = []
        for a, b in walls:
            ab = b - a
            t = np.clip((pts - a) @ ab / (ab @ ab), 0.0, 1.0)
            gaps.append(np.linalg.norm(pts - (a + t[:, None] * ab), axis=1).min())
        if not _crossing(walls) and min(gaps) > 0.5:
            break
    radius = rng.uniform(0.2, 0.35, n)
    return (
        pts[:n].astype(np.float32),
        pts[n:].astype(np.float32),
        radius.astype(np.float32),
        walls.astype(np.float32),
    )


def _clip_to_speed(vector: np.ndarray, speed: float) -> np.ndarray:
    length = np.linalg.norm(vector, axis=-1, keepdims=True)
    return np.where(length > speed, vector / np.maximum(length, 1e-12) * speed, vector)


def test_trajectories_match_rvo2_in_float64():
    """20 holonomic agents, 50 steps, pref = goal - p clipped to max speed (RVO2
    examples); positions match step by step within 1e-3 m (float64 here, float32 RVO2)."""
    n, steps, num_segments, count = 20, 50, 2, 6
    rng = np.random.default_rng(7)
    scenarios = [_trajectory_scenario(rng, n, num_segments * (k % 2)) for k in range(count)]
    p = PARAMS
    reference = []
    for start, goal, radius, walls in scenarios:
        sim = pyrvo.RVOSimulator(
            p.time_step,
            p.neighbor_distance,
            64,
            p.time_horizon,
            p.time_horizon_obstacle,
            0.3,
            p.max_speed,
        )
        for i in range(n):
            sim.add_agent(
                start[i].tolist(),
                p.neighbor_distance,
                64,
                p.time_horizon,
                p.time_horizon_obstacle,
                float(radius[i]),
                p.max_speed,
                [0.0, 0.0],
            )
        for wall in walls:
            sim.add_obstacle(wall.tolist())
        sim.process_obstacles()
        track = []
        for _ in range(steps):
            pos = np.array([sim.get_agent_position(i).to_tuple() for i in range(n)], np.float32)
            pref = _clip_to_speed(goal - pos, p.max_speed).astype(np.float32)
            for i in range(n):
                sim.set_agent_pref_velocity(i, pref[i].tolist())
            sim.do_step()
            track.append([sim.get_agent_position(i).to_tuple() for i in range(n)])
        reference.append(np.array(track))

    segment = np.zeros((count, num_segments, 2, 2))
    mask = np.zeros((count, num_segments), bool)
    for k, (_, _, _, walls) in enumerate(scenarios):
        segment[k, : len(walls)] = walls
        mask[k, : len(walls)] = True
    with jax.enable_x64(True):

        def trajectory(start, goal, radius, segment, mask):
            def step(carry, _):
                position, velocity = carry
                to_goal = goal - position
                length = jnp.linalg.norm(to_goal, axis=-1, keepdims=True)
                pref = jnp.where(
                    length > p.max_speed,
                    to_goal / jnp.maximum(length, 1e-12) * p.max_speed,
                    to_goal,
                )
                velocity = orca_velocities(
                    position,
                    velocity,
                    pref,
                    radius,
                    jnp.ones(n, bool),
                    jnp.zeros(n, bool),
                    segment,
                    mask,
                    p,
                )
                position = position + velocity * p.time_step  # RVO2's Agent::update
                return (position, velocity), position

            init = (start, jnp.zeros_like(start))
            return jax.lax.scan(step, init, None, length=steps)[1]

        arrays = [np.stack([s[i] for s in scenarios]).astype(np.float64) for i in range(3)]
        ours = np.asarray(jax.jit(jax.vmap(trajectory))(*arrays, segment, mask))
        assert ours.dtype == np.float64
    error = max(np.abs(ours[k] - reference[k]).max() for k in range(count))
    assert error <= 1e-3, f"max trajectory deviation {error} m"


# ------------------------------------------------------------------ robustness tests


def test_degenerate_inputs_are_finite():
    """Coincident agents with equal velocities, zero velocities, deep overlap, agents on
    segment vertices and on segments, zero-length and masked segments: no NaN/Inf."""
    f = quick_jit(lambda *a: orca_velocities(*a, OrcaParams()))
    n = 6
    position = np.array([[0, 0], [0, 0], [0, 0], [0.1, 0], [1, 1], [2, 0]], np.float32)
    segment = np.array([[[1, 1], [3, 1]], [[2, 0], [2, -2]], [[5, 5], [5, 5]]], np.float32)
    cases = {
        "zero velocity": np.zeros((n, 2), np.float32),
        "equal velocity": np.ones((n, 2), np.float32),
        "random": np.random.default_rng(0).normal(size=(n, 2)).astype(np.float32),
    }
    for name, velocity in cases.items():
        for pref in (np.zeros((n, 2), np.float32), velocity, -velocity):
            for mask in (np.ones(3, bool), np.zeros(3, bool)):
                out = np.asarray(
                    f(
                        position,
                        velocity,
                        pref,
                        np.full(n, 0.3, np.float32),
                        np.ones(n, bool),
                        np.zeros(n, bool),
                        segment,
                        mask,
                    )
                )
                assert np.all(np.isfinite(out)), name
                assert np.all(np.linalg.norm(out, axis=1) <= 1.5 * (1 + 1e-5)), name
    # Lines of masked slots are clean too.
    lines = quick_jit(lambda *a: orca_lines(*a, OrcaParams()))(
        position,
        cases["equal velocity"],
        np.full(n, 0.3, np.float32),
        np.ones(n, bool),
        np.zeros(n, bool),
        segment,
        np.ones(3, bool),
    )
    assert all(np.all(np.isfinite(np.asarray(x))) for x in (lines.point, lines.direction))


def test_inactive_agents_and_masked_segments_do_not_influence():
    """Inactive agents sitting on top of active ones and masked segments through them
    change nothing: the result equals the one with them parked far away."""
    rng = np.random.default_rng(3)
    n, active_n = 12, 8
    position = rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    position[active_n:] = position[: n - active_n] + 0.05  # overlapping ghosts
    velocity = rng.normal(size=(n, 2)).astype(np.float32)
    pref = rng.normal(size=(n, 2)).astype(np.float32)
    radius = np.full(n, 0.3, np.float32)
    active = np.arange(n) < active_n
    segment = np.array([[[-3, -3], [3, 3]], [[-3, 3], [3, -3]]], np.float32)
    f = quick_jit(lambda *a: orca_velocities(*a, OrcaParams()))
    static = np.zeros(n, bool)
    ghosts = np.asarray(
        f(position, velocity, pref, radius, active, static, segment, np.zeros(2, bool))
    )
    parked = position.copy()
    parked[active_n:] = PARK + 10.0 * np.arange(n - active_n)[:, None]
    clean = np.asarray(
        f(
            parked,
            np.where(active[:, None], velocity, 0.0),
            pref,
            radius,
            active,
            static,
            segment * 0 + PARK,
            np.zeros(2, bool),
        )
    )
    # Same compiled program; the masked slots never enter the active agents' arithmetic.
    np.testing.assert_array_equal(ghosts[:active_n], clean[:active_n])
    assert np.all(ghosts[active_n:] == 0.0)
    # The same agents in RVO2 without the ghosts and segments.
    ref = _rvo_step(
        (
            position[:active_n],
            velocity[:active_n],
            pref[:active_n],
            radius[:active_n] + OrcaParams().radius_margin,
            np.zeros((0, 2, 2)),
        ),
        OrcaParams(),
    )
    np.testing.assert_allclose(ghosts[:active_n], ref, atol=1e-4)


def test_static_agents_take_full_responsibility():
    """Against a static agent the ORCA line is shifted by the whole ``u``, not ``u / 2``."""
    position = np.array([[0.0, 0.0], [2.0, 0.1]], np.float32)
    velocity = np.array([[1.0, 0.0], [0.0, 0.0]], np.float32)
    args = (position, velocity, np.full(2, 0.3, np.float32), np.ones(2, bool))
    empty = (np.zeros((0, 2, 2), np.float32), np.zeros(0, bool))
    lines = quick_jit(lambda *a: orca_lines(*a, OrcaParams()))
    reciprocal = lines(*args, np.zeros(2, bool), *empty)
    static = lines(*args, np.array([False, True]), *empty)
    u_half = np.asarray(reciprocal.point[0, 0]) - velocity[0]
    u_full = np.asarray(static.point[0, 0]) - velocity[0]
    np.testing.assert_allclose(u_full, 2.0 * u_half, rtol=1e-6, atol=1e-7)
    assert np.linalg.norm(u_half) > 1e-3
    # Same compiled program, and the direction does not read the static flag: exact.
    np.testing.assert_array_equal(reciprocal.direction[0, 0], static.direction[0, 0])


def test_params_validation():
    with pytest.raises(ConfigError, match="time_horizon"):
        OrcaParams(time_horizon=0.0)
    with pytest.raises(ConfigError, match="max_speed"):
        OrcaParams(max_speed=-1.0)
    with pytest.raises(ConfigError, match="radius_margin"):
        OrcaParams(radius_margin=-0.1)
    with pytest.raises(ConfigError, match="time_step"):
        OrcaParams(time_step=float("nan"))
    with pytest.raises(ConfigError, match="tracking_error"):
        NHOrcaController(tracking_error=0.0)
    with pytest.raises(ConfigError, match="polygon_vertices"):
        NHOrcaController(polygon_vertices=0)
    with pytest.raises(ConfigError, match="arrival_time"):
        NHOrcaController(arrival_time=-1.0)


# ------------------------------------------------------------------ NH-ORCA bound


def test_tracking_bound_holds_for_the_simulated_robot():
    """Holding ``v_H`` fixed, the simulator's unicycle stays within ``|v_H| G(phi)`` of
    the holonomic trajectory until its heading error is inside the deadband."""
    env = EnvParams.evaluation()
    angles = np.linspace(0.12, np.pi, 40)
    bound = np.asarray(tracking_error_factor(angles, env.turn_time_constant, env.max_angular_speed))
    speed = 1.5
    target = speed * np.stack([np.cos(angles), np.sin(angles)], -1)
    position, heading = np.zeros((len(angles), 2)), np.zeros(len(angles))
    turning = np.ones(len(angles), bool)
    worst = np.zeros(len(angles))
    to_unicycle, integrate = quick_jit(kin.omni_to_unicycle), quick_jit(kin.integrate_unicycle)
    for k in range(1, 80):
        linear, angular = (
            np.asarray(x)
            for x in to_unicycle(
                jnp.asarray(target),
                jnp.asarray(heading),
                env.turn_time_constant,
                env.max_angular_speed,
                env.heading_deadband,
                env.stop_speed,
            )
        )
        turning &= angular != 0.0  # inside the deadband the transient is over
        new_position, new_heading = (
            np.asarray(x)
            for x in integrate(
                jnp.asarray(position),
                jnp.asarray(heading),
                jnp.asarray(linear),
                jnp.asarray(angular),
                env.dt,
                env.arc_threshold,
            )
        )
        position = np.where(turning[:, None], new_position, position)
        heading = np.where(turning, new_heading, heading)
        gap = np.linalg.norm(target * k * env.dt - position, axis=1)
        worst = np.where(turning, np.maximum(worst, gap), worst)
    assert not np.any(turning)
    assert np.all(worst <= speed * bound), np.max(worst / (speed * bound))


def test_speed_polygon_is_inside_the_trackable_set():
    env = EnvParams.evaluation()
    tau, omega = env.turn_time_constant, env.max_angular_speed
    polygon = quick_jit(speed_polygon, static_argnums=4)  # one program for every error
    speeds = quick_jit(trackable_speed)
    for error in (0.05, 0.1, 0.2):
        chain, valid = polygon(error, 1.5, tau, omega, 4)
        assert bool(valid)
        chain = np.asarray(chain)
        grid = np.stack(
            np.meshgrid(np.linspace(-1.6, 1.6, 321), np.linspace(-1.6, 1.6, 321)), -1
        ).reshape(-1, 2)
        inside = np.linalg.norm(grid, axis=1) <= 1.5
        for a, b in itertools.pairwise(chain):
            inside &= (b - a)[0] * (grid[:, 1] - a[1]) - (b - a)[1] * (grid[:, 0] - a[0]) >= 0
        assert inside.sum() > 100
        angle = np.arctan2(grid[:, 1], grid[:, 0])
        limit = np.asarray(speeds(angle, error, 1.5, tau, omega))
        assert np.all(np.linalg.norm(grid[inside], axis=1) <= limit[inside] + 1e-6)
    # A large tracking error makes the whole disc trackable: no polygon.
    assert not bool(polygon(10.0, 1.5, tau, omega, 4)[1])


def test_nh_orca_velocities_respect_the_polygon():
    controller = NHOrcaController()
    env = EnvParams.evaluation()
    rng = np.random.default_rng(4)
    n = 10
    heading = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    lines = quick_jit(controller.speed_lines)(jnp.asarray(heading), env)
    position = rng.uniform(-2, 2, (n, 2)).astype(np.float32)
    velocity = rng.normal(size=(n, 2)).astype(np.float32) * 0.5
    pref = rng.normal(size=(n, 2)).astype(np.float32)
    velocities = quick_jit(
        lambda *a, lines: orca_velocities(*a, controller.params, extra_lines=lines)
    )
    out = np.asarray(
        velocities(
            position,
            velocity,
            pref,
            np.full(n, 0.3, np.float32),
            np.ones(n, bool),
            np.zeros(n, bool),
            np.zeros((0, 2, 2), np.float32),
            np.zeros(0, bool),
            lines=lines,
        )
    )
    violation = np.asarray(lines.direction)[..., 0] * (
        np.asarray(lines.point)[..., 1] - out[:, None, 1]
    ) - np.asarray(lines.direction)[..., 1] * (np.asarray(lines.point)[..., 0] - out[:, None, 0])
    assert np.all(np.where(np.asarray(lines.valid), violation, 0.0) <= 1e-5)
    assert isinstance(lines, Lines)


# ------------------------------------------------------------------ controllers


@pytest.mark.parametrize("controller", [OrcaController(), NHOrcaController()], ids=lambda c: c.name)
def test_controllers_solve_the_six_robot_circle(controller):
    env = NavigationEnv(CircleScenario(num_robots=6))
    params = EnvParams.evaluation()
    episodes = quick_jit(lambda keys: run_episodes(env, params, controller, keys)[0])
    stats = episodes(jax.random.split(jax.random.PRNGKey(0), 20))
    success = float(np.mean(stats.success))
    # Measured: 1.0 for both over these 20 episodes.
    assert success >= 0.9, f"{controller.name} success {success}"
    assert not np.any(np.asarray(stats.collision))


@pytest.mark.parametrize("controller", [OrcaController(), NHOrcaController()], ids=lambda c: c.name)
def test_controllers_batched_in_the_corridor(controller):
    """Whole episodes, vmapped over environments inside jit, between segment walls."""
    env = NavigationEnv(CorridorScenario(num_robots=6))
    params = EnvParams.evaluation()
    episodes = quick_jit(lambda keys: run_episodes(env, params, controller, keys)[0])
    stats = episodes(jax.random.split(jax.random.PRNGKey(1), 2))
    # Measured: both succeed (orca in 89 steps, nh-orca in 68).
    assert np.all(np.asarray(stats.success)), controller.name
    assert np.all(np.isfinite(np.asarray(stats.mean_speed)))
