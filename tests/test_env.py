"""NavigationEnv: gymnax contract, episode rules (docs/method.md sections 1-4), auto-reset,
inactive slots, determinism, batching, fuzzing and parameter validation."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.experimental import checkify

from rvojax import (
    CircleScenario,
    ConfigError,
    CorridorScenario,
    EnvParams,
    LayoutScenario,
    MixtureScenario,
    NavigationEnv,
    RandomScenario,
)
from rvojax.env import (
    conditions_batch,
    contacts,
    per_environment,
    stack_params,
    vmap_envs,
)

# These programs run for milliseconds: compile them without LLVM's optimisation passes
# (the same XLA graph, about half the compile time).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

SLOTS, SEGS, DISCS = 4, 2, 1
FAR_WALLS = [[[50.0, 50.0], [60.0, 50.0]], [[50.0, -50.0], [60.0, -50.0]]]
_SCENARIO = LayoutScenario(
    [[-3.0, -3.0], [3.0, -3.0]],
    [[3.0, 3.0], [-3.0, 3.0]],
    heading=[0.0, 0.0],
    slots=SLOTS,
    segments=FAR_WALLS,
    discs=[[80.0, 80.0, 0.5]],
)
ENV = NavigationEnv(_SCENARIO)
TRAIN = EnvParams.train(reset_on_collision=False)
EVAL = EnvParams.evaluation(reset_on_collision=False)
KEY = jax.random.key(0)

_reset = quick_jit(ENV.reset)
_step_env = quick_jit(ENV.step_env)
_step = quick_jit(ENV.step)
_contacts = quick_jit(contacts)


@pytest.fixture(scope="module")
def scene(make_state):
    def build(position, **kwargs):
        return make_state(position, slots=SLOTS, num_segments=SEGS, num_discs=DISCS, **kwargs)

    return build


def act(*rows):
    a = np.zeros((SLOTS, 2), np.float32)
    if rows:
        a[: len(rows)] = rows
    return jnp.asarray(a)


def to_np(tree):
    return jax.tree.map(np.asarray, tree)


def step_env(state, action=None, params=TRAIN):
    out = _step_env(KEY, state, act() if action is None else action, params)
    return to_np(out)


def assert_trees_equal(a, b):
    """Bit for bit: for the same program run twice only."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def assert_trees_close(a, b):
    """Floats to float32 round-off, everything else exactly: for the same computation in
    two compiled programs (XLA may fuse and reorder them differently)."""
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------------------
# Contract
# ---------------------------------------------------------------------------------------
def test_gymnax_contract():
    obs, state = _reset(KEY, TRAIN)
    shapes = ENV.observation_shapes
    assert obs.proprio.shape == shapes["proprio"] == (SLOTS, 6)
    assert obs.neighbours.shape == shapes["neighbours"] == (SLOTS, 5, 8)
    assert obs.neighbour_mask.shape == shapes["neighbour_mask"] == (SLOTS, 5)
    assert ENV.action_shape == (SLOTS, 2) and ENV.num_agents == ENV.num_slots == SLOTS
    assert int(state.step) == 0 and not np.asarray(state.velocity).any()
    np.testing.assert_allclose(state.position[:2], [[-3, -3], [3, -3]])
    out = _step(jax.random.key(1), state, act([1.0, 0.0]), TRAIN)
    assert len(out) == 6
    obs2, state2, reward, terminated, truncated, info = out
    assert reward.shape == terminated.shape == truncated.shape == (SLOTS,)
    assert reward.dtype == jnp.float32
    assert terminated.dtype == truncated.dtype == jnp.bool_
    assert {
        "arrived",
        "collided",
        "arrived_now",
        "collided_now",
        "acting",
        "episode_done",
        "episode_success",
        "episode_length",
        "final_observation",
        "speed",
    } <= set(info)
    assert int(state2.step) == 1 and isinstance(obs2, type(obs))
    assert isinstance(ENV.default_params, EnvParams)
    assert "NavigationEnv" in repr(ENV)


def test_reset_observation_by_hand():
    env = NavigationEnv(
        LayoutScenario([[0.0, 0.0], [1.0, 0.0]], [[0.0, 3.0], [1.0, -3.0]], heading=[0.5, -2.0])
    )
    obs, _ = to_np(quick_jit(env.reset)(KEY, TRAIN))
    np.testing.assert_allclose(
        obs.proprio, [[0, 0, 0, 1.5, 0.5, 0.3], [0, 0, 0, -1.5, -2.0, 0.3]], atol=1e-6
    )
    alpha = math.pi / 6  # asin(0.5 / 1.0)
    row = obs.neighbours[0, -1]
    np.testing.assert_allclose(
        row,
        [0, 0, math.cos(alpha), math.sin(alpha), math.cos(alpha), -math.sin(alpha), 0.8, 0.0],
        atol=1e-6,
    )
    np.testing.assert_array_equal(obs.neighbour_mask, [[False] * 4 + [True]] * 2)


def test_robot_placed_on_its_goal_has_arrived_at_reset():
    """A parked start (``RandomScenario.parked``) is an arrived robot: stopped from the
    first step, seen by the others as a static neighbour, and no part of the reward."""
    env = NavigationEnv(LayoutScenario([[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [1.0, -3.0]]))
    obs, state = quick_jit(env.reset)(KEY, TRAIN)
    np.testing.assert_array_equal(state.arrived, [True, False])
    np.testing.assert_allclose(obs.proprio[0, 2:4], 0.0)  # no desired velocity
    action = jnp.array([[2.0, 2.0], [0.0, -2.0]])
    _, new, reward, terminated, truncated, _ = quick_jit(env.step_env)(KEY, state, action, TRAIN)
    np.testing.assert_array_equal(new.position[0], [0.0, 0.0])
    np.testing.assert_array_equal([terminated[0], truncated[0], reward[0]], [False, False, 0.0])
    assert not bool(new.arrived[1])


def test_action_to_motion(scene):
    """docs/method.md section 2 through the environment: v_cmd = v + 0.5 a, then eq. 4, then the
    exact arc; the new velocity is v (cos theta, sin theta)."""
    state = scene([[0.0, 0.0], [-2.0, 0.0]], heading=[0.0, 0.0])
    obs, new, *_ = step_env(state, act([2.0, 0.0], [0.0, 2.0]))
    np.testing.assert_allclose(new.position[0], [0.1, 0.0], atol=1e-6)  # v = 1, straight
    np.testing.assert_allclose(new.velocity[0], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(new.command[0], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs.proprio[0, :2], [1.0, 0.0], atol=1e-6)
    # Command (0, 1) at heading 0: delta = -pi/2, turn on the spot at omega_max.
    np.testing.assert_allclose(new.position[1], [-2.0, 0.0], atol=1e-6)
    assert new.heading[1] == pytest.approx(0.15, abs=1e-6)
    # The velocity box and speed clip apply to the command: a = (1e6, 1e6) -> 1.5 m/s.
    _, new, *_ = step_env(state, act([1e6, 1e6]))
    np.testing.assert_allclose(np.hypot(*new.command[0]), 1.5, rtol=1e-6)


def test_observation_judges_the_command_or_the_velocity(scene):
    """``r_e`` of a parked neighbour 2 m ahead (VO cone, contact at R_c + r_j = 0.5 m), by
    hand: the previous command (0, 1) lies outside its cone, so ``r_e = 0``; the velocity
    (1, 0) closes at 1 m/s and touches after 1.5 s, so under
    ``observation_judges_velocity`` ``r_e = 1 / (1.5 + 0.2)``. The reward judges the
    step's own command either way."""
    state = scene(
        [[0.0, 0.0], [2.0, 0.0]],
        heading=[0.0, 0.0],
        velocity=[[1.0, 0.0], [0.0, 0.0]],
        command=[[0.0, 1.0], [0.0, 0.0]],
        arrived=[False, True],
    )
    observe = quick_jit(ENV.observe)
    judged = TRAIN.replace(observation_judges_velocity=True)
    assert to_np(observe(state, TRAIN)).neighbours[0, -1, 7] == 0.0
    r_e = to_np(observe(state, judged)).neighbours[0, -1, 7]
    assert r_e == pytest.approx(1.0 / 1.7, rel=1e-5)
    np.testing.assert_array_equal(state.observed_command(TRAIN), state.command)
    np.testing.assert_array_equal(state.observed_command(judged), state.velocity)
    action = act([0.0, 2.0])  # the same command both times, into no cone
    assert step_env(state, action, TRAIN)[2][0] == step_env(state, action, judged)[2][0]


# ---------------------------------------------------------------------------------------
# Episode rules
# ---------------------------------------------------------------------------------------
def test_time_limit_truncates(scene):
    params = EnvParams.train(max_steps=5)
    state = scene([[0.0, 0.0], [2.0, 0.0]], goal=[[5.0, 5.0], [-5.0, 5.0]], step=4)
    *_, terminated, truncated, info = step_env(state, params=params)
    assert bool(info["episode_done"]) and int(info["episode_length"]) == 5
    np.testing.assert_array_equal(terminated, False)
    np.testing.assert_array_equal(truncated, [True, True, False, False])  # moving robots only
    assert not bool(info["episode_success"])
    # One step earlier nothing ends.
    *_, terminated, truncated, info = step_env(state.replace(step=jnp.int32(3)), params=params)
    assert not bool(info["episode_done"]) and not truncated.any() and not terminated.any()


def test_arrival_terminates_stops_and_stays_as_static_obstacle(scene):
    state = scene(
        [[0.0, 0.0], [1.2, 0.5]], goal=[[0.2, 0.0], [5.0, 5.0]], velocity=[[1.5, 0.0], [0.0, 0.0]]
    )
    obs, new, reward, terminated, truncated, info = step_env(state)
    np.testing.assert_allclose(new.position[0], [0.15, 0.0], atol=1e-6)
    np.testing.assert_array_equal(terminated, [True, False, False, False])
    np.testing.assert_array_equal(truncated, False)
    assert new.arrived[0] and not bool(info["episode_done"])
    np.testing.assert_array_equal(new.velocity[0], 0.0)  # stopped at once
    assert info["speed"][0] == pytest.approx(1.5)  # ... after driving this step at 1.5 m/s
    np.testing.assert_array_equal(obs.proprio[0, :4], 0.0)  # no velocity, no v_des
    # Robot 1 now sees a static obstacle: VO apex 0, and standing still means no threat.
    row = obs.neighbours[1, -1]
    np.testing.assert_allclose(row[:2], 0.0, atol=1e-7)
    assert row[7] == 0.0 and row[6] == pytest.approx(math.hypot(1.05, 0.5) - 0.2, abs=1e-5)
    # Later steps: it never moves, acts or earns reward, and does not terminate again.
    for _ in range(3):
        obs, nxt, reward, terminated, truncated, info = step_env(new, act([1.0, 1.0], [0.0, 0.0]))
        np.testing.assert_allclose(nxt.position[0], new.position[0])
        assert reward[0] == 0.0 and not terminated[0] and not info["acting"][0]
        new = jax.tree.map(jnp.asarray, nxt)
    # Driving into the arrived robot is a collision for the mover only.
    crash = scene(
        [[0.0, 0.0], [0.55, 0.0]],
        goal=[[0.0, 0.0], [-5.0, 0.0]],
        velocity=[[0.0, 0.0], [-1.0, 0.0]],
        heading=[0.0, math.pi],
        arrived=[True, False],
    )
    _, after, _, terminated, _, info = step_env(crash)
    np.testing.assert_array_equal(info["collided_now"], [False, True, False, False])
    assert after.arrived[0] and not after.collided[0]


@pytest.mark.parametrize(
    ("position", "discs", "segments", "train_hit", "eval_hit"),
    [
        ([[0.0, 0.0], [0.45, 0.0]], None, None, True, False),  # robots: 0.45 <= 0.5, > 0.4
        ([[0.0, 0.0], [0.39, 0.0]], None, None, True, True),
        ([[0.0, 0.0], [0.51, 0.0]], None, None, False, False),
        ([[0.0, 0.0]], [[0.55, 0.0, 0.3]], None, True, False),  # disc: 0.6 vs 0.5
        ([[0.0, 0.0]], [[0.61, 0.0, 0.3]], None, False, False),
        ([[0.0, 0.0]], None, [[[-1.0, 0.25], [1.0, 0.25]]], True, False),  # wall: 0.3 vs 0.2
        ([[0.0, 0.0]], None, [[[-1.0, 0.19], [1.0, 0.19]]], True, True),
        ([[0.0, 0.0]], None, [[[0.2, 0.1], [0.2, 0.1]]], True, False),  # point wall
        ([[0.0, 0.0]], None, [[[0.1, 0.25], [0.1, 0.25]]], True, False),  # zero-length wall
    ],
)
def test_collision_rules_train_vs_evaluation(scene, position, discs, segments, train_hit, eval_hit):
    state = scene(position, goal=[[0.0, -5.0]] * len(position), discs=discs, segments=segments)
    for params, hit in ((TRAIN, train_hit), (EVAL, eval_hit)):
        *_, terminated, truncated, info = step_env(state, params=params)
        assert bool(info["collided_now"][0]) == hit
        assert bool(terminated[0]) == hit and not truncated[0]
        margin = params.collision_margin
        robots, obstacles = _contacts(state, margin, state.active)
        assert bool(np.any(robots[0]) | obstacles[0]) == hit


def test_reset_on_collision_truncates_the_others(scene):
    state = scene([[0.0, 0.0], [0.45, 0.0], [3.0, 3.0]], goal=[[0, -5], [0, -5], [0, 5]])
    params = EnvParams.train(reset_on_collision=True)
    *_, terminated, truncated, info = step_env(state, params=params)
    np.testing.assert_array_equal(terminated, [True, True, False, False])
    np.testing.assert_array_equal(truncated, [False, False, True, False])
    assert bool(info["episode_done"]) and not bool(info["episode_success"])
    *_, terminated, truncated, info = step_env(state, params=TRAIN)  # keep going instead
    np.testing.assert_array_equal(terminated, [True, True, False, False])
    assert not truncated.any() and not bool(info["episode_done"])


def test_all_arrived_ends_with_success(scene):
    state = scene(
        [[0.0, 0.0], [3.0, 0.0]], goal=[[0.15, 0.0], [3.15, 0.0]], velocity=[[1.0, 0.0], [1.0, 0.0]]
    )
    *_, terminated, truncated, info = step_env(state)
    np.testing.assert_array_equal(terminated, [True, True, False, False])
    assert not truncated.any()
    assert bool(info["episode_done"]) and bool(info["episode_success"])


def test_collided_robot_stays_put(scene):
    state = scene(
        [[0.0, 0.0], [0.6, 0.0]],
        goal=[[5, 0], [-5, 0]],
        velocity=[[1.0, 0.0], [-1.0, 0.0]],
        heading=[0.0, math.pi],
    )
    _, new, *_ = step_env(state)
    assert new.collided[:2].all()
    np.testing.assert_array_equal(new.velocity[:2], 0.0)
    _, nxt, reward, terminated, *_ = step_env(jax.tree.map(jnp.asarray, new), act([2, 0], [2, 0]))
    np.testing.assert_array_equal(nxt.position, new.position)
    assert not reward.any() and not terminated.any()


def test_auto_reset_and_final_observation(scene):
    params = EnvParams.train(max_steps=3)
    state = scene([[0.0, 0.0], [2.0, 0.0]], goal=[[5.0, 5.0], [-5.0, 5.0]], step=2)
    key = jax.random.key(7)
    raw = to_np(_step_env(jax.random.split(key)[0], state, act([1, 0]), params))
    out = to_np(_step(key, state, act([1, 0]), params))
    obs, new, reward, _terminated, truncated, info = out
    assert bool(info["episode_done"])
    # step, step_env and reset are separately compiled programs: equal to round-off.
    assert_trees_close(info["final_observation"], raw[0])
    np.testing.assert_allclose(reward, raw[2], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(truncated, raw[4])
    reset_obs, reset_state = to_np(_reset(jax.random.split(key)[1], params))
    assert_trees_close(new, reset_state)
    assert_trees_close(obs, reset_obs)
    assert int(new.step) == 0
    # Not done: step equals step_env.
    state = state.replace(step=jnp.int32(0))
    raw = to_np(_step_env(jax.random.split(key)[0], state, act([1, 0]), params))
    out = to_np(_step(key, state, act([1, 0]), params))
    assert_trees_close(out[:5], raw[:5])
    assert_trees_close(out[5]["final_observation"], raw[0])


# ---------------------------------------------------------------------------------------
# Inactive slots, determinism, vmap
# ---------------------------------------------------------------------------------------
_CIRCLE = NavigationEnv(CircleScenario(num_robots=3, slots=5, radius=1.5))


def _rollout(env, params, key, steps):
    obs, state = env.reset(key, params)

    def body(carry, k):
        obs, state = carry
        k_act, k_step = jax.random.split(k)
        action = 3.0 * jax.random.normal(k_act, env.action_shape)
        obs, state, reward, terminated, truncated, info = env.step(k_step, state, action, params)
        return (obs, state), (state.position, reward, terminated, truncated, obs, info["acting"])

    return jax.lax.scan(body, (obs, state), jax.random.split(key, steps))[1]


_circle_rollout = quick_jit(lambda key: _rollout(_CIRCLE, EnvParams.train(max_steps=12), key, 30))


def test_inactive_slots_are_inert():
    position, reward, terminated, truncated, obs, acting = to_np(_circle_rollout(KEY))
    parked = np.asarray(quick_jit(CircleScenario(num_robots=3, slots=5))(KEY).start)[3:]
    # Never moved within the rollout (bit for bit), and parked where the scenario (a
    # separate program) puts them.
    np.testing.assert_array_equal(position[:, 3:], np.broadcast_to(position[:1, 3:], (30, 2, 2)))
    np.testing.assert_allclose(position[0, 3:], parked, rtol=1e-6)
    assert not reward[:, 3:].any() and not terminated[:, 3:].any() and not truncated[:, 3:].any()
    assert not acting[:, 3:].any()
    assert not obs.proprio[:, 3:].any() and not obs.neighbour_mask[:, 3:].any()
    # Active robots never see the inactive slots: at most 2 neighbours each.
    assert obs.neighbour_mask[:, :3].sum(-1).max() <= 2
    assert reward[:, :3].any() and acting[:, :3].any()  # the active robots do play


def test_determinism():
    first, second = to_np(_circle_rollout(KEY)), to_np(_circle_rollout(KEY))
    assert_trees_equal(first, second)
    other = to_np(_circle_rollout(jax.random.key(1)))
    assert not np.array_equal(first[0], other[0])


def test_vmap_over_environments():
    keys = jax.random.split(jax.random.key(3), 3)
    actions = np.random.default_rng(4).normal(size=(3, SLOTS, 2)).astype(np.float32)

    @quick_jit
    @jax.vmap
    def reset_and_step(key, action):
        obs, state = ENV.reset(key, TRAIN)
        return obs, state, ENV.step(key, state, action, TRAIN)

    obs, state, batched = to_np(reset_and_step(keys, actions))
    assert obs.proprio.shape == (3, SLOTS, 6) and batched[2].shape == (3, SLOTS)
    for b, key in enumerate(keys):
        single_obs, single_state = _reset(key, TRAIN)
        single = _step(key, single_state, actions[b], TRAIN)
        pairs = zip(
            jax.tree.leaves(jax.tree.map(lambda x, b=b: x[b], (obs, state, batched))),
            jax.tree.leaves((single_obs, single_state, single)),
            strict=True,
        )
        for got, want in pairs:
            np.testing.assert_allclose(got, np.asarray(want), rtol=1e-6, atol=1e-7)
    assert not np.allclose(batched[1].position[0], batched[1].position[1])


_RING = NavigationEnv(CircleScenario(num_robots=4, random_rotation=True))


@functools.partial(quick_jit, static_argnames="resets")
def _ring_step_batch(key, state, action, params, resets):
    return _RING.step_batch(key, state, action, params, resets)


def _ring_batch(batch, ended):
    """``batch`` ring environments, ``ended`` of them (evenly spread) on their last step."""
    keys = jax.random.split(jax.random.key(5), batch)
    _, state = jax.vmap(_RING.reset, in_axes=(0, None))(keys, TRAIN)
    last = np.zeros(batch, bool)
    last[np.linspace(0, batch - 1, ended).astype(int)] = ended > 0
    state = state.replace(step=jnp.where(last, TRAIN.max_steps - 1, 3))
    action = jnp.asarray(np.random.default_rng(6).uniform(-1, 1, (batch, 4, 2)), jnp.float32)
    return state, action, last


def test_step_batch_without_shared_resets_is_vmapped_step():
    state, action, _ = _ring_batch(6, 3)
    key = jax.random.key(9)
    got = _ring_step_batch(key, state, action, TRAIN, 0)
    want = quick_jit(jax.vmap(_RING.step, in_axes=(0, 0, 0, None)))(
        jax.random.split(key, 6), state, action, TRAIN
    )
    assert_trees_close(got, want)


@pytest.mark.parametrize(("ended", "resets"), [(4, 4), (7, 3)])
def test_step_batch_shares_reset_draws(ended, resets):
    batch = 8
    state, action, last = _ring_batch(batch, ended)
    obs, new_state, reward, terminated, truncated, info = to_np(
        _ring_step_batch(jax.random.key(9), state, action, TRAIN, resets)
    )
    stepped = to_np(
        quick_jit(jax.vmap(_RING.step_env, in_axes=(0, 0, 0, None)))(
            jax.random.split(KEY, batch), state, action, TRAIN
        )
    )
    np.testing.assert_array_equal(info["episode_done"], last)
    # The step itself is step_env's; so is the observation before any reset.
    for got, want in zip((reward, terminated, truncated), stepped[2:5], strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert_trees_close(info["final_observation"], stepped[0])
    # Unfinished episodes go on; finished ones restart on a fresh ring.
    assert_trees_close(
        jax.tree.map(lambda x: x[~last], new_state), jax.tree.map(lambda x: x[~last], stepped[1])
    )
    assert_trees_close(
        jax.tree.map(lambda x: x[~last], obs), jax.tree.map(lambda x: x[~last], stepped[0])
    )
    fresh = new_state.position[last]
    assert np.all(new_state.step[last] == 0)
    np.testing.assert_allclose(np.linalg.norm(fresh, axis=-1), 4.0, atol=1e-5)
    np.testing.assert_allclose(new_state.goal[last], -fresh, atol=1e-5)
    # The k-th finished environment takes draw k mod resets: distinct while they suffice.
    for i in range(ended):
        for j in range(i + 1, ended):
            same = np.allclose(fresh[i], fresh[j])
            assert same == (i % resets == j % resets), (i, j)
    # Each new episode's observation is its own state's.
    observed = quick_jit(jax.vmap(_RING.observe, in_axes=(0, None)))(new_state, TRAIN)
    assert_trees_close(obs, observed)


def test_step_batch_with_per_environment_params_is_each_environments_own_step():
    """Environments 0-2 of a batch under ``conditions_batch(TRAIN, 6, 3)`` step as the
    whole batch does under TRAIN, and environments 3-5 as under TRAIN with the authors'
    rules (one-sided turn clip, rounding, ..., mu = 1.0): the same floats up to an ulp
    of the traced rule selects. Both resets and steps, one of them ending the episode."""
    state, action, _ = _ring_batch(6, 3)
    key = jax.random.key(9)
    mixed = conditions_batch(TRAIN, 6, 3)
    assert per_environment(mixed) and not per_environment(TRAIN)
    np.testing.assert_array_equal(mixed.action_scale, [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
    got = _ring_step_batch(key, state, action, mixed, 0)
    physical = _ring_step_batch(key, state, action, TRAIN, 0)
    authors = _ring_step_batch(key, state, action, TRAIN.under_authors_rules(), 0)
    first, last = (lambda x: x[:3]), (lambda x: x[3:])
    assert_trees_close(jax.tree.map(first, got), jax.tree.map(first, physical))
    assert_trees_close(jax.tree.map(last, got), jax.tree.map(last, authors))
    # The two conditions really differ on these environments (mu alone doubles a step).
    assert not np.allclose(last(physical[1].position), last(authors[1].position))
    reset = quick_jit(lambda keys, p: vmap_envs(_RING.reset, p)(keys))
    keys = jax.random.split(key, 6)
    assert_trees_close(
        jax.tree.map(last, reset(keys, mixed)),
        jax.tree.map(last, reset(keys, TRAIN.under_authors_rules())),
    )
    with pytest.raises(ConfigError, match="resets = 0"):
        _RING.step_batch(key, state, action, mixed, 2)


def test_stack_params_keeps_shared_fields_as_they_are():
    evaluation = EnvParams.evaluation()
    assert stack_params([TRAIN, TRAIN]) == TRAIN
    assert conditions_batch(TRAIN, 4, 0) is TRAIN
    stacked = stack_params([TRAIN, evaluation, TRAIN])
    # Only the differing fields become arrays, with the env axis and a JAX dtype.
    np.testing.assert_allclose(stacked.goal_tolerance, [0.1, 0.2, 0.1])
    assert stacked.goal_tolerance.dtype == np.float32 and stacked.max_steps.dtype == np.int32
    np.testing.assert_array_equal(stacked.max_steps, [150, 300, 150])
    assert stacked.dt == TRAIN.dt and stacked.round_controls is False
    # under_authors_rules is what EnvParams.authors adds to the evaluation setting.
    assert evaluation.under_authors_rules() == EnvParams.authors()
    with pytest.raises(ConfigError, match="non-empty"):
        stack_params([])
    with pytest.raises(ConfigError, match="authors_envs"):
        conditions_batch(TRAIN, 4, 5)


def test_params_are_vmappable_leaves(scene):
    state = scene([[0.0, 0.0], [1.0, 0.0]])
    stacked = jax.tree.map(
        lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)]),
        EnvParams.train(),
        EnvParams.evaluation(),
    )
    obs = quick_jit(jax.vmap(ENV.observe, in_axes=(None, 0)))(state, stacked)
    np.testing.assert_allclose(obs.proprio[:, 0, 5], [0.3, 0.4], atol=1e-6)


# ---------------------------------------------------------------------------------------
# Fuzzing: no NaN / Inf anywhere
# ---------------------------------------------------------------------------------------
_SPOTS = [
    (0.0, 0.0),
    (0.0, 0.0),
    (0.1, 0.0),
    (0.3, 0.2),
    (1.0, -1.0),
    (-2.0, 1.5),
    (3.9, 0.0),
    (0.0, 4.0),
]
coords = st.one_of(st.sampled_from(_SPOTS), st.tuples(st.floats(-5, 5), st.floats(-5, 5)))
vel = st.one_of(st.just((0.0, 0.0)), st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)))
huge = st.one_of(st.floats(-1e9, 1e9), st.sampled_from([0.0, 1e30, -1e30, 1e-30]))


@settings(max_examples=50)
@given(
    position=st.lists(coords, min_size=SLOTS, max_size=SLOTS),
    goal=st.lists(coords, min_size=SLOTS, max_size=SLOTS),
    velocity=st.lists(vel, min_size=SLOTS, max_size=SLOTS),
    heading=st.lists(st.floats(-math.pi, math.pi), min_size=SLOTS, max_size=SLOTS),
    action=st.lists(st.tuples(huge, huge), min_size=SLOTS, max_size=SLOTS),
    flags=st.lists(
        st.sampled_from(["moving", "arrived", "collided", "inactive"]),
        min_size=SLOTS,
        max_size=SLOTS,
    ),
    segments=st.lists(st.tuples(coords, coords), min_size=SEGS, max_size=SEGS),
    zero_length=st.booleans(),
    disc=st.tuples(coords, st.floats(0.05, 1.0)),
    step=st.integers(0, 149),
)
def test_fuzz_no_nan_or_inf(
    make_state, position, goal, velocity, heading, action, flags, segments, zero_length, disc, step
):
    segments = np.asarray(segments, np.float32)
    if zero_length:
        segments[0, 1] = segments[0, 0]
    flags = np.asarray(flags)
    velocity = np.asarray(velocity, np.float32)
    velocity[flags != "moving"] = 0.0
    state = make_state(
        position,
        goal,
        heading=heading,
        velocity=velocity,
        active=flags != "inactive",
        arrived=flags == "arrived",
        collided=flags == "collided",
        segments=segments,
        discs=[[disc[0][0], disc[0][1], disc[1]]],
        step=step,
    )
    action = jnp.asarray(np.asarray(action, np.float32))
    for params in (TRAIN, EnvParams.train()):
        out = to_np(_step(KEY, state, action, params))
        for leaf in jax.tree.leaves(out):
            if np.issubdtype(leaf.dtype, np.floating):
                assert np.all(np.isfinite(leaf))
        obs, new, reward = out[0], out[1], out[2]
        assert np.all(np.abs(reward) <= 20.0)  # bounded by e / f = 18 plus the free term
        assert np.all(np.abs(new.heading) <= np.pi + 1e-6)
        assert np.all(np.hypot(*np.moveaxis(new.velocity, -1, 0)) <= 1.5 + 1e-5)
        assert np.all(np.abs(obs.neighbours[..., 2:6]) <= 1.0 + 1e-5)  # unit rays
        # Stopped and inactive robots do not move (on a step without auto-reset).
        if not bool(out[5]["episode_done"]):
            frozen = flags != "moving"
            np.testing.assert_array_equal(new.position[frozen], np.asarray(state.position)[frozen])


# ---------------------------------------------------------------------------------------
# Every scenario type
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "scenario",
    [
        CircleScenario(num_robots=4),
        RandomScenario(num_robots=4),
        LayoutScenario(
            [[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]],
            [[2.0, 2.0], [0.0, 2.0], [2.0, 0.0], [0.0, 0.0]],
            discs=[[1.0, 1.0, 0.2]],
            segments=[[[-1, -1], [3, -1]]],
        ),
        # Both members from one program: the corridor between its walls (the corridor
        # path, with no padding) and the circle padded with masked walls.
        MixtureScenario((CircleScenario(num_robots=4), CorridorScenario(num_robots=4))),
    ],
    ids=["circle", "random", "layout", "mixture+corridor"],
)
def test_every_scenario_resets_and_steps(scenario):
    env = NavigationEnv(scenario)
    params = EnvParams.train(reset_on_collision=False)

    @quick_jit
    def run(key):
        obs, state = env.reset(key, params)

        def body(carry, k):
            obs, state = carry
            to_goal = state.goal - state.position
            action = (
                2.0 * to_goal / jnp.maximum(jnp.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-6)
            )
            obs, state, reward, _, _, info = env.step(k, state, action, params)
            return (obs, state), (reward, state.position, info["episode_done"])

        # The scenario's own layout of the same key, for comparison.
        return (
            scenario(key),
            obs,
            state,
            jax.lax.scan(body, (obs, state), jax.random.split(key, 20)),
        )

    members = set()
    for i in range(8):
        key = jax.random.key(11 + i)
        layout, obs, state, ((last_obs, last_state), (reward, position, done)) = to_np(run(key))
        np.testing.assert_allclose(state.position, layout.start)
        np.testing.assert_allclose(state.goal, layout.goal)
        np.testing.assert_allclose(state.segment, layout.segment)
        assert not done.any() and int(last_state.step) == 20
        for leaf in jax.tree.leaves((obs, last_obs, reward, position)):
            if np.issubdtype(leaf.dtype, np.floating):
                assert np.all(np.isfinite(leaf))
        # Driving toward the goals (after turning in) brings every robot closer to its goal.
        before = np.linalg.norm(layout.goal - layout.start, axis=-1)
        after = np.linalg.norm(layout.goal - position[-1], axis=-1)
        assert np.all(after < before - 0.05)
        members.add(bool(layout.segment_mask.any()))
        if not isinstance(scenario, MixtureScenario) or len(members) == 2:
            break
    assert len(members) == 1 + isinstance(scenario, MixtureScenario)  # mixture: both drawn


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------
def test_presets():
    train, ev = EnvParams.train(), EnvParams.evaluation()
    assert (
        train.dt,
        train.safety_margin,
        train.collision_margin,
        train.goal_tolerance,
        train.max_steps,
        train.action_scale,
        train.sensing_range,
    ) == (0.1, 0.1, 0.1, 0.1, 150, 0.5, 4.0)
    assert (ev.collision_margin, ev.goal_tolerance, ev.max_steps, ev.safety_margin) == (
        0.0,
        0.2,
        300,
        0.2,
    )
    assert ev.action_scale == 0.5  # evaluation keeps the policy's training mu
    assert EnvParams.evaluation(max_steps=50).max_steps == 50
    assert (train.max_speed, train.max_velocity_component, train.max_angular_speed) == (1.5,) * 3
    assert (train.disc_horizon, train.segment_horizon, train.inverse_time_offset) == (5.0, 1.0, 0.2)


@pytest.mark.parametrize(
    ("field", "value", "words"),
    [
        ("dt", 0.0, "range"),
        ("dt", 2.0, "range"),
        ("dt", float("nan"), "range"),
        ("safety_margin", -0.1, "range"),
        ("collision_margin", -1.0, "range"),
        ("sensing_range", 0.0, "range"),
        ("max_speed", -1.5, "range"),
        ("turn_time_constant", 0.0, "range"),
        ("heading_deadband", 4.0, "range"),
        ("goal_tolerance", 0.0, "range"),
        ("disc_horizon", float("inf"), "range"),
        ("max_steps", 0, "range"),
        ("max_steps", 2.5, "integer"),
    ],
)
def test_bad_params_raise(field, value, words):
    with pytest.raises(ConfigError, match=rf"EnvParams\.{field}.*{words}"):
        EnvParams(**{field: value})
    with pytest.raises(ConfigError, match=rf"EnvParams\.{field}"):
        EnvParams.train().replace(**{field: value})
    with pytest.raises(ConfigError, match=rf"EnvParams\.{field}"):
        EnvParams.evaluation(**{field: value})


def test_bad_env_construction():
    with pytest.raises(ConfigError, match=r"NavigationEnv\.kappa"):
        NavigationEnv(CircleScenario(num_robots=2), kappa=0)
    with pytest.raises(ConfigError, match=r"NavigationEnv\.check_actions"):
        NavigationEnv(CircleScenario(num_robots=2), check_actions=1)
    with pytest.raises(ConfigError, match="EnvParams"):
        ENV.check_params({"dt": 0.1})
    ENV.check_params(TRAIN)


def test_remove_collided_takes_wrecks_out_of_the_world(scene):
    # Robots 0 and 1 collide; robot 2 sits 1 m from the wreck, inside sensing range.
    state = scene([[0.0, 0.0], [0.45, 0.0], [0.2, 1.0]], goal=[[0, -5], [0, -5], [5, 5]])
    keep = EnvParams.train(reset_on_collision=False)
    remove = EnvParams.train(reset_on_collision=False, remove_collided=True)
    obs_keep, *_ = step_env(state, params=keep)
    obs_rm, new_rm, *_, info = step_env(state, params=remove)
    assert new_rm.collided[:2].all() and info["collided_now"][:2].all()
    # Kept as static obstacles: robot 2 sees both wrecks; removed: it sees nobody.
    assert obs_keep.neighbour_mask[2].sum() == 2
    assert obs_rm.neighbour_mask[2].sum() == 0
    np.testing.assert_array_equal(np.asarray(new_rm.present(remove)), [False, False, True, False])
    # A robot driven through the removed wreck does not collide with it.
    position = np.array(new_rm.position)
    position[2] = [0.0, 0.3]  # overlapping wreck 0
    wreck = jax.tree.map(jnp.asarray, new_rm).replace(position=jnp.asarray(position))
    *_, info = step_env(wreck, params=remove)
    assert not info["collided_now"][2]
    *_, info = step_env(wreck, params=keep)
    assert info["collided_now"][2]


# ---------------------------------------------------------------------------------------
# Respawn (the authors' training episodes)
# ---------------------------------------------------------------------------------------
RESPAWN = EnvParams.train(reset_on_collision=False, respawn=True, max_steps=5, respawn_horizon=12)
# Robots 0 and 1 collide at once; robot 2, 2.2 m away, sees them; their starts are beyond
# its 4 m sensing range.
CRASH = dict(
    position=[[0.0, 0.0], [0.45, 0.0], [0.2, 2.2]],
    goal=[[0, -5], [0, -5], [5, 5]],
    start=[[-3.0, -3.0], [3.0, -3.0], [0.2, 2.2]],
    robot_step=[2, 2, 2],
)


def test_respawn_sends_collided_robots_back_while_the_others_go_on(scene):
    state = scene(**CRASH)
    obs, new, reward, terminated, truncated, info = step_env(state, params=RESPAWN)
    np.testing.assert_array_equal(info["collided_now"], [True, True, False, False])
    np.testing.assert_array_equal(info["respawned"], [True, True, False, False])
    np.testing.assert_array_equal(terminated, [True, True, False, False])
    assert not truncated.any() and not bool(info["episode_done"])
    assert (reward[:2] < -1.0).all()  # the collision penalty is paid before the respawn
    np.testing.assert_allclose(new.position[:2], [[-3.0, -3.0], [3.0, -3.0]])
    np.testing.assert_array_equal(new.velocity[:2], 0.0)
    np.testing.assert_array_equal(new.command[:2], 0.0)
    assert new.active[:3].all() and not new.collided.any() and not new.arrived.any()
    np.testing.assert_array_equal(new.robot_step[:3], [0, 0, 3])
    # The observation before the respawn (bootstrapping) shows the wrecks to robot 2; the
    # next one does not, and the respawned robots act again.
    assert info["final_observation"].neighbour_mask[2].sum() == 2
    assert obs.neighbour_mask[2].sum() == 0
    plain = step_env(state, params=RESPAWN.replace(respawn=False))
    assert_trees_close(info["final_observation"], plain[0])
    np.testing.assert_allclose(reward, plain[2], rtol=1e-6, atol=1e-6)
    _, _, _, _, _, info = step_env(jax.tree.map(jnp.asarray, new), params=RESPAWN)
    assert info["acting"][:3].all()


def test_respawn_when_a_robots_own_steps_run_out(scene):
    # Robot 0 drives on and robot 1 is parked at its goal, both at their 5th step; robot 2
    # has just started.
    state = scene(
        [[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]],
        goal=[[0, 5], [3.0, 0.0], [5, 5]],
        start=[[-2.0, 0.0], [2.0, -2.0], [0.0, 3.0]],
        arrived=[False, True, False],
        robot_step=[4, 4, 0],
    )
    _obs, new, _, terminated, truncated, info = step_env(state, act([1, 0]), RESPAWN)
    np.testing.assert_array_equal(info["respawned"], [True, True, False, False])
    # Robot 0 is cut off like at an episode's end (bootstrapped); robot 1 had stopped.
    np.testing.assert_array_equal(truncated, [True, False, False, False])
    assert not terminated.any() and not bool(info["episode_done"])
    np.testing.assert_allclose(new.position[:2], [[-2.0, 0.0], [2.0, -2.0]])
    assert not new.arrived[1] and new.moving[:3].all()
    np.testing.assert_array_equal(new.robot_step[:3], [0, 0, 1])


def test_respawn_waits_for_a_clear_start(scene):
    # Robot 2 stands parked on robot 0's start: robot 0 waits outside the world.
    crash = dict(CRASH, arrived=[False, False, True])
    crash["position"] = [[0.0, 0.0], [0.45, 0.0], [-3.0, -3.1]]
    crash["goal"] = [[0, -5], [0, -5], [-3.0, -3.1]]
    state = scene(**crash)
    obs, new, *_, info = step_env(state, params=RESPAWN)
    np.testing.assert_array_equal(info["respawned"], [True, True, False, False])
    np.testing.assert_array_equal(new.active[:3], [False, True, True])
    assert not new.moving[0] and not np.asarray(new.present(RESPAWN))[0]
    np.testing.assert_allclose(new.position[1], [3.0, -3.0])
    # Waiting, it is nobody's neighbour and earns nothing; it stays out while blocked.
    assert obs.neighbour_mask[2].sum() == 0
    _, still, reward, *_ = step_env(jax.tree.map(jnp.asarray, new), params=RESPAWN)
    assert not still.active[0] and reward[0] == 0.0
    # Robot 2 moves off: robot 0 comes back at its start.
    position = np.array(still.position)
    position[2] = [5.0, 5.0]
    cleared = jax.tree.map(jnp.asarray, still).replace(position=jnp.asarray(position))
    _, back, *_ = step_env(cleared, params=RESPAWN)
    assert back.active[0] and back.moving[0]
    np.testing.assert_allclose(back.position[0], [-3.0, -3.0])


def test_respawn_episode_ends_when_everyone_is_home_or_at_its_horizon(scene):
    # Every robot collided: without respawn the episode would end (nobody moves).
    *_, info = step_env(
        scene(
            **dict(
                CRASH,
                position=CRASH["position"][:2],
                goal=[[0, -5]] * 2,
                start=CRASH["start"][:2],
                robot_step=2,
            )
        ),
        params=RESPAWN,
    )
    assert not bool(info["episode_done"]) and info["respawned"][:2].all()
    home = scene([[0.0, 0.0], [3.0, 0.0]], goal=[[0.05, 0.0], [3.05, 0.0]], robot_step=4)
    *_, truncated, info = step_env(home, params=RESPAWN)
    assert bool(info["episode_done"]) and bool(info["episode_success"])
    assert not info["respawned"].any() and not truncated.any()
    late = scene(**dict(CRASH, step=11))
    *_, terminated, truncated, info = step_env(late, params=RESPAWN)
    assert bool(info["episode_done"]) and not info["respawned"].any()
    np.testing.assert_array_equal(terminated, [True, True, False, False])
    np.testing.assert_array_equal(truncated, [False, False, True, False])
    # step resets the finished episode instead of respawning in it.
    _obs, new, *_ = to_np(_step(KEY, jax.tree.map(jnp.asarray, late), act(), RESPAWN))
    assert int(new.step) == 0


def test_respawn_cycle_through_auto_reset_steps():
    """Through ``step`` (what a rollout calls): each robot's own limit cuts it off every
    ``max_steps`` steps, and the step after, it acts again from its start, at rest,
    seeing the episode's first observation again."""
    params = RESPAWN.replace(respawn_horizon=40)
    obs, state = _reset(KEY, params)
    first = to_np(obs)
    for t in range(6):
        obs, state, _, terminated, truncated, info = _step(KEY, state, act([1, 0], [1, 0]), params)
        assert not terminated.any() and not bool(info["episode_done"])
        np.testing.assert_array_equal(truncated[:2], [t == 4] * 2)
        np.testing.assert_array_equal(info["acting"][:2], [True, True])
        if t == 4:
            assert_trees_close(to_np(obs), first)
            moved = to_np(info["final_observation"])
            assert not np.allclose(moved.proprio[:2], first.proprio[:2])
    assert int(state.step) == 6 and np.asarray(state.robot_step)[:2].tolist() == [1, 1]


def test_respawn_needs_episodes_that_survive_a_collision():
    with pytest.raises(ConfigError, match=r"EnvParams\.respawn.*reset_on_collision=False"):
        EnvParams.train(respawn=True)
    with pytest.raises(ConfigError, match=r"EnvParams\.respawn_horizon.*range"):
        EnvParams.train(reset_on_collision=False, respawn=True, respawn_horizon=0)
    with pytest.raises(ConfigError, match=r"EnvParams\.respawn must be true or false"):
        EnvParams(reset_on_collision=False, respawn=1)


# ---------------------------------------------------------------------------------------
# Non-finite actions
# ---------------------------------------------------------------------------------------
NON_FINITE = [
    [math.nan, math.nan],
    [math.nan, 0.0],
    [0.0, math.inf],
    [-math.inf, 1.0],
]


@pytest.mark.parametrize("bad", NON_FINITE, ids=["nan", "nan-x", "inf-y", "-inf-x"])
def test_non_finite_action_is_a_zero_command_without_reward_bonus(scene, bad):
    """Unchecked mode: the robot is commanded zero velocity (it stands still) and its
    reward carries no bonus, here ``-b |v_des|`` in free space, never the +0.3 maximum."""
    state = scene(
        [[0.0, 0.0], [-2.0, 2.0]],
        goal=[[5.0, 0.0], [-2.0, 6.0]],
        velocity=[[0.5, 0.0], [0.0, 0.5]],
        heading=[0.0, math.pi / 2],
    )
    obs, new, reward, terminated, truncated, info = step_env(state, act(bad, [0.0, 1.0]))
    for leaf in jax.tree.leaves((obs, new, reward)):
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf))
    np.testing.assert_array_equal(new.command[0], 0.0)
    np.testing.assert_allclose(new.position[0], [0.0, 0.0], atol=1e-7)  # stood still
    np.testing.assert_array_equal(new.velocity[0], 0.0)
    assert info["speed"][0] == 0.0 and info["acting"][0]
    assert not terminated[0] and not truncated[0]
    assert reward[0] == pytest.approx(-TRAIN.reward.velocity_weight * TRAIN.desired_speed)
    # A finite zero command in the same place keeps its bonus: the penalty is the bonus.
    _, _, finite_reward, *_ = step_env(state, act([-1.0, 0.0], [0.0, 1.0]))
    assert finite_reward[0] == pytest.approx(reward[0] + TRAIN.reward.free_base)
    # The other robot's step is untouched (same program, its inputs unchanged).
    assert reward[1] == finite_reward[1]


def test_non_finite_action_of_idle_robot_is_ignored(scene):
    state = scene([[0.0, 0.0], [2.0, 0.0]], goal=[[5.0, 0.0], [2.0, 0.0]], arrived=[False, True])
    _, new, reward, *_ = step_env(state, act([1.0, 0.0], [math.nan, math.nan]))
    assert reward[1] == 0.0 and np.all(np.isfinite(new.command))


def test_checked_mode_reports_non_finite_actions(scene):
    """Checked mode: a moving robot's non-finite action is a checkify error naming the
    robot, under jit and vmap; finite actions and idle robots' actions pass."""
    checked = NavigationEnv(_SCENARIO, check_actions=True)
    checked_step = quick_jit(checkify.checkify(jax.vmap(checked.step, in_axes=(None, 0, 0, None))))
    state = scene([[0.0, 0.0], [2.0, 0.0]], goal=[[5.0, 0.0], [2.0, 5.0]])
    idle = state.replace(arrived=jnp.asarray([False, True, False, False]))
    states = jax.tree.map(lambda a, b: jnp.stack([a, b]), state, idle)
    nan_1 = act([1.0, 0.0], [math.nan, 0.0])
    ok = jnp.stack([act([1.0, 0.0]), nan_1])  # env 1: the NaN robot has arrived
    error, (_, _, reward, *_) = checked_step(KEY, states, ok, TRAIN)
    assert error.get() is None
    # Same values as the unchecked environment (different programs: round-off).
    _, _, plain, *_ = _step(KEY, state, act([1.0, 0.0]), TRAIN)
    np.testing.assert_allclose(reward[0], plain, rtol=1e-6, atol=1e-6)
    error, _ = checked_step(KEY, states, jnp.stack([nan_1, ok[0]]), TRAIN)
    assert "robot 1 got a non-finite action" in error.get()
    with pytest.raises(Exception, match="non-finite action"):
        error.throw()
    # Called eagerly (no checkify), checked mode raises at once.
    with pytest.raises(Exception, match="robot 1 got a non-finite action"):
        checked.step_env(KEY, state, nan_1, TRAIN)
    assert "check_actions=True" in repr(checked)


def test_condition_params_picks_the_rules():
    from rvojax.env import condition_params

    train = EnvParams.train()
    assert condition_params("physical", train) is train
    assert condition_params("authors", train) == EnvParams.authors(max_steps=train.max_steps)
    # The policy's own observation stays; its mu gives way to the test scripts' 1.0.
    judging = train.replace(observation_judges_velocity=True, action_scale=0.7)
    authors = condition_params("authors", judging)
    assert authors == EnvParams.authors(max_steps=train.max_steps, observation_judges_velocity=True)
    with pytest.raises(ConfigError, match=r"conditions.*paper"):
        condition_params("paper", train)
