"""The RVO reward (paper eq. 5, docs/method.md section 4): the three cases with the paper's
constants, judged on the pre-step state, the minimum over all in-range neighbours, and
the configurable extras."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import ConfigError, EnvParams, LayoutScenario, NavigationEnv, RewardParams
from rvojax.reward import rvo_reward

# These programs run for milliseconds: compile them without LLVM's optimisation passes
# (the same XLA graph, about half the compile time).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

SLOTS, SEGS, DISCS = 5, 1, 2
PAPER = RewardParams()

_ENV = NavigationEnv(LayoutScenario([[0.0, 0.0]], [[1.0, 0.0]], slots=SLOTS), kappa=1)
_step = quick_jit(_ENV.step_env)
_reward = quick_jit(rvo_reward)


def f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


def reward_of(command, desired, xi, arrived=False, collided=False, params=PAPER):
    return float(
        _reward(
            f32(command), f32(desired), f32(xi), jnp.asarray(arrived), jnp.asarray(collided), params
        )
    )


# ---------------------------------------------------------------------------------------
# rvo_reward: the three cases
# ---------------------------------------------------------------------------------------
def test_paper_constants():
    assert (
        PAPER.free_base,
        PAPER.velocity_weight,
        PAPER.risk_base,
        PAPER.risk_weight,
        PAPER.danger_weight,
        PAPER.time_offset,
    ) == (0.3, 1.0, 0.3, 1.2, 3.6, 0.2)
    assert PAPER.danger_time == 0.1
    assert PAPER.danger_base == PAPER.collision_penalty == PAPER.arrival_bonus == 0.0


@pytest.mark.parametrize(
    ("command", "desired", "xi", "expected"),
    [
        ([1.0, 0.0], [1.5, 0.0], math.inf, 0.3 - 0.5),  # outside every RVO: a - b diff_v
        ([0.0, 1.0], [1.5, 0.0], math.inf, 0.3 - math.hypot(1.5, 1.0)),
        ([1.5, 0.0], [1.5, 0.0], math.inf, 0.3),
        ([1.0, 0.0], [1.5, 0.0], 1.0, 0.3 - 1.2 / 1.2),  # in RVO, xi > 0.1: c - d/(xi+f)
        ([1.0, 0.0], [1.5, 0.0], 4.8, 0.3 - 1.2 / 5.0),
        ([1.0, 0.0], [1.5, 0.0], 0.11, 0.3 - 1.2 / 0.31),
        ([1.0, 0.0], [1.5, 0.0], 0.1, -3.6 / 0.3),  # xi <= 0.1: -e/(xi+f)
        ([1.0, 0.0], [1.5, 0.0], 0.05, -3.6 / 0.25),
        ([1.0, 0.0], [1.5, 0.0], 0.0, -3.6 / 0.2),
    ],
)
def test_three_cases(command, desired, xi, expected):
    assert reward_of(command, desired, xi) == pytest.approx(expected, rel=1e-5)


def test_configurable_constants_and_extras():
    custom = RewardParams(
        free_base=1.0,
        velocity_weight=2.0,
        risk_base=0.5,
        risk_weight=1.0,
        danger_weight=2.0,
        time_offset=0.5,
        danger_time=0.3,
        danger_base=0.3,
        collision_penalty=-10.0,
        arrival_bonus=4.0,
    )
    assert reward_of([1.0, 0.0], [1.5, 0.0], math.inf, params=custom) == pytest.approx(0.0)
    assert reward_of([1.0, 0.0], [1.5, 0.0], 1.5, params=custom) == pytest.approx(0.5 - 0.5)
    assert reward_of([1.0, 0.0], [1.5, 0.0], 0.3, params=custom) == pytest.approx(0.3 - 2.5)
    assert reward_of([1.0, 0.0], [1.5, 0.0], 0.35, params=custom) == pytest.approx(0.5 - 1.0 / 0.85)
    danger = RewardParams(danger_base=0.3)  # the authors' code adds c in the last case
    assert reward_of([1, 0], [1.5, 0], 0.05, params=danger) == pytest.approx(0.3 - 14.4)
    assert reward_of([1, 0], [1.5, 0], math.inf, collided=True, params=custom) == pytest.approx(-10)
    assert reward_of([1, 0], [1.5, 0], math.inf, arrived=True, params=custom) == pytest.approx(4.0)
    # A robot that collides and reaches its goal at once gets only the penalty.
    assert reward_of(
        [1, 0], [1.5, 0], math.inf, arrived=True, collided=True, params=custom
    ) == pytest.approx(-10.0)
    # With the defaults the extras are 0.
    assert reward_of([1, 0], [1.5, 0], math.inf, arrived=True, collided=True) == pytest.approx(-0.2)


def test_reward_params_validation():
    with pytest.raises(ConfigError, match=r"RewardParams\.time_offset"):
        RewardParams(time_offset=0.0)
    with pytest.raises(ConfigError, match=r"RewardParams\.danger_weight.*range"):
        RewardParams(danger_weight=-1.0)
    with pytest.raises(ConfigError, match=r"RewardParams\.danger_time"):
        RewardParams(danger_time=-0.1)


REWARD_FIELDS = [f.name for f in dataclasses.fields(RewardParams)]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("field", REWARD_FIELDS)
def test_reward_params_reject_non_finite(field, value):
    with pytest.raises(ConfigError, match=rf"RewardParams\.{field} = .*allowed range"):
        RewardParams(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("free_base", 1e4),
        ("risk_base", -1e4),
        ("danger_base", 2e3),
        ("velocity_weight", 1e4),
        ("risk_weight", 1e4),
        ("danger_weight", 1e4),
        ("time_offset", 100.0),
        ("danger_time", 100.0),
        ("collision_penalty", 1.0),  # a penalty is <= 0
        ("collision_penalty", -1e4),
        ("arrival_bonus", -1.0),  # a bonus is >= 0
        ("arrival_bonus", 1e4),
    ],
)
def test_reward_params_reject_out_of_range(field, value):
    with pytest.raises(ConfigError, match=rf"RewardParams\.{field} = .*allowed range"):
        RewardParams(**{field: value})


def test_reward_params_bounds_accept_the_presets():
    RewardParams(danger_base=0.3, collision_penalty=-10.0, arrival_bonus=4.0)
    RewardParams(free_base=-1.0, risk_base=0.0, collision_penalty=0.0)


def _invalid_reward(command, desired, xi, params, valid, arrived=False, collided=False):
    return float(
        quick_jit(rvo_reward)(
            f32(command),
            f32(desired),
            f32(xi),
            jnp.asarray(arrived),
            jnp.asarray(collided),
            params,
            jnp.asarray(valid),
        )
    )


@pytest.mark.parametrize(
    ("xi", "expected"),
    [
        (math.inf, -1.5),  # free: 0 - 1 * |0 - v_des|, no +0.3
        (0.5, -1.2 / 0.7),  # inside, xi > 0.1: 0 - 1.2 / (xi + 0.2), no +0.3
        (0.05, -3.6 / 0.25),  # danger: no danger_base (the authors' 0.3 here)
    ],
)
def test_invalid_command_earns_no_bonus(xi, expected):
    """``valid_command`` False (a non-finite action): every positive constant is dropped,
    so the reward is never above 0; penalties stay."""
    authors = RewardParams(danger_base=0.3, arrival_bonus=4.0, collision_penalty=-10.0)
    assert _invalid_reward([0, 0], [1.5, 0], xi, authors, False) == pytest.approx(expected)
    assert _invalid_reward([0, 0], [0, 0], math.inf, authors, False, arrived=True) == 0.0
    hit = _invalid_reward([0, 0], [1.5, 0], math.inf, authors, False, collided=True)
    assert hit == pytest.approx(-11.5)
    # valid_command True is the plain reward (a second compiled program: round-off).
    for arrived in (False, True):
        plain = reward_of([0, 0], [1.5, 0], xi, arrived=arrived, params=authors)
        kept = _invalid_reward([0, 0], [1.5, 0], xi, authors, True, arrived=arrived)
        assert kept == pytest.approx(plain, rel=1e-6, abs=1e-7)


def test_reward_batched_shapes():
    r = _reward(
        f32(np.zeros((3, 4, 2))),
        f32(np.ones((3, 4, 2))),
        f32(np.full((3, 4), np.inf)),
        jnp.zeros((3, 4), bool),
        jnp.zeros((3, 4), bool),
        PAPER,
    )
    assert r.shape == (3, 4)
    np.testing.assert_allclose(r, 0.3 - math.sqrt(2), rtol=1e-6)


# ---------------------------------------------------------------------------------------
# Through the environment: pre-step state, v_cmd, min over all in-range neighbours
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene(make_state):
    def build(position, **kwargs):
        return make_state(position, slots=SLOTS, num_segments=SEGS, num_discs=DISCS, **kwargs)

    return build


def env_reward(state, action=None, params=None):
    params = EnvParams.train(reset_on_collision=False) if params is None else params
    action = jnp.zeros((SLOTS, 2)) if action is None else jnp.asarray(action, jnp.float32)
    out = _step(jax.random.key(0), state, action, params)
    return np.asarray(out[2]), out


def ref_first_contact(p_rel, v_rel, radius, horizon=6.0, dt=1e-4):
    """Brute-force stepping: first t with |p + v t| <= radius, or inf."""
    t = np.arange(0.0, horizon, dt)
    d = np.hypot(p_rel[0] + v_rel[0] * t, p_rel[1] + v_rel[1] * t)
    hit = np.nonzero(d <= radius)[0]
    return t[hit[0]] if hit.size else math.inf


def test_reward_uses_pre_step_state_and_command(scene):
    """Ego at the origin moving at 1 m/s toward a static disc 2 m ahead: the command (its
    velocity, zero action) is inside the VO; xi = (2 - 0.3 - 0.2) / 1 = 1.5 s."""
    state = scene([[0.0, 0.0]], goal=[[5.0, 0.0]], velocity=[[1.0, 0.0]], discs=[[2.0, 0.0, 0.2]])
    reward, _ = env_reward(state)
    xi = ref_first_contact(np.array([-2.0, 0.0]), np.array([1.0, 0.0]), 0.5)
    assert xi == pytest.approx(1.5, abs=2e-4)
    assert reward[0] == pytest.approx(0.3 - 1.2 / (1.5 + 0.2), rel=1e-4)
    np.testing.assert_array_equal(reward[1:], 0.0)  # inactive slots earn nothing
    # The action changes v_cmd: mu = 0.5, action (0, 2) -> v_cmd = (1, 1), outside the VO.
    reward, _ = env_reward(state, np.array([[0.0, 2.0]] + [[0.0, 0.0]] * (SLOTS - 1)))
    assert reward[0] == pytest.approx(0.3 - math.hypot(1.5 - 1.0, 0.0 - 1.0), rel=1e-5)


def test_reward_danger_case_in_env(scene):
    state = scene(
        [[0.0, 0.0]], goal=[[5.0, 0.0]], velocity=[[1.5, 0.0]], discs=[[0.62, 0.0, 0.2]]
    )  # gap 0.12 m at 1.5 m/s: xi = 0.08 s
    reward, _ = env_reward(state)
    assert reward[0] == pytest.approx(-3.6 / (0.08 + 0.2), rel=1e-3)


def test_reward_min_over_all_neighbours_not_only_kappa(scene):
    """kappa = 1 feeds one neighbour, yet the reward takes xi over all of them: a slow
    moving robot pair ahead, a static disc nearer on a different bearing inside the same
    command's cone, and a robot beyond sensing range that does not count."""
    state = scene(
        [[0.0, 0.0], [3.0, 0.1], [4.5, 0.0]],
        goal=[[5.0, 0.0], [-5, 0], [-5, 0]],
        velocity=[[1.0, 0.0], [0.0, 0.0], [-1.5, 0.0]],
        arrived=[False, True, False],
        discs=[[1.5, -0.15, 0.2]],
    )
    reward, (obs, *_rest) = env_reward(state)
    t_robot = ref_first_contact(np.array([-3.0, -0.1]), np.array([1.0, 0.0]), 0.5)
    t_disc = ref_first_contact(np.array([-1.5, 0.15]), np.array([1.0, 0.0]), 0.5)
    xi = min(t_robot, t_disc)
    assert t_disc < t_robot < 5
    assert reward[0] == pytest.approx(0.3 - 1.2 / (xi + 0.2), rel=1e-3)
    assert obs.neighbour_mask[0].sum() == 1  # kappa = 1


def test_out_of_range_neighbour_does_not_count(scene):
    state = scene(
        [[0.0, 0.0], [4.05, 0.0]], goal=[[5.0, 0.0], [-5, 0]], velocity=[[1.5, 0.0], [-1.5, 0.0]]
    )
    reward, _ = env_reward(state)
    assert reward[0] == pytest.approx(0.3, abs=1e-5)  # v_cmd = v_des = (1.5, 0)
    near = state.replace(position=state.position.at[1].set([3.95, 0.0]))
    reward, _ = env_reward(near)
    # RVO closing speed 2*1.5 - 1.5 + 1.5 = 3 m/s over 3.45 m.
    assert reward[0] == pytest.approx(0.3 - 1.2 / (3.45 / 3.0 + 0.2), rel=1e-4)


def test_segment_reward_uses_one_second_horizon(scene):
    wall = [[[-3.0, 1.0], [3.0, 1.0]]]
    for y, in_rvo in ((-0.2, True), (-0.5, False)):  # 0.9 s vs 1.2 s to the wall
        state = scene(
            [[0.0, y]], goal=[[0.0, -5.0]], velocity=[[0.0, 1.0]], heading=[1.57], segments=wall
        )
        reward, _ = env_reward(state)
        diff = math.hypot(0.0, 1.0 + 1.5)  # v_des points away, to (0, -5)
        expected = 0.3 - 1.2 / ((1.0 - y - 0.3) + 0.2) if in_rvo else 0.3 - diff
        assert reward[0] == pytest.approx(expected, rel=1e-4)


def test_collision_penalty_and_arrival_bonus_in_env(scene):
    rewards = RewardParams(collision_penalty=-5.0, arrival_bonus=2.0)
    params = EnvParams.train(reset_on_collision=False, reward=rewards)
    # Robot 0 one step from its goal; robots 1 and 2 closing at 0.6 m/s each from 0.6 m
    # apart, so they end the step 0.48 m apart: a collision with the 0.1 m train margin.
    state = scene(
        [[0.0, 0.0], [3.0, 3.0], [3.6, 3.0]],
        goal=[[0.15, 0.0], [10.0, 3.0], [-10.0, 3.0]],
        velocity=[[1.0, 0.0], [0.6, 0.0], [-0.6, 0.0]],
        heading=[0.0, 0.0, math.pi],
    )
    reward, (_, _, _, terminated, _, info) = env_reward(state, params=params)
    assert bool(info["arrived_now"][0]) and info["collided_now"][1:3].all()
    assert reward[0] == pytest.approx(0.3 - 0.5 + 2.0, rel=1e-5)  # free reward + bonus
    # Pre-step: RVO closing speed 1.2 m/s over a 0.1 m gap, xi = 0.083 s <= 0.1 s.
    np.testing.assert_allclose(reward[1:3], -3.6 / (0.1 / 1.2 + 0.2) - 5.0, rtol=1e-4)
    assert terminated[:3].all()
