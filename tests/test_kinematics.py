"""Unicycle kinematics against closed-form arcs, ODE sub-stepping and hand-computed
cases of docs/method.md section 2."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rvojax import kinematics as kin

TAU, OMEGA_MAX, DEADBAND, STOP = 0.2, 1.5, 0.1, 0.02

_integrate = jax.jit(kin.integrate_unicycle)
_omni = jax.jit(lambda c, h: kin.omni_to_unicycle(c, h, TAU, OMEGA_MAX, DEADBAND, STOP))
_command = jax.jit(lambda v, a: kin.command_velocity(v, a, 0.5, 1.5, 1.5))


def f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


def substep_ode(p, theta, v, w, dt, substeps=20000):
    """RK4 on ``x' = v cos th, y' = v sin th, th' = w`` (float64)."""
    h = dt / substeps
    state = np.array([p[0], p[1], theta], np.float64)

    def f(s):
        return np.array([v * math.cos(s[2]), v * math.sin(s[2]), w])

    for _ in range(substeps):
        k1 = f(state)
        k2 = f(state + 0.5 * h * k1)
        k3 = f(state + 0.5 * h * k2)
        k4 = f(state + h * k3)
        state = state + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return state[:2], state[2]


# ---------------------------------------------------------------------------------------
# integrate_unicycle
# ---------------------------------------------------------------------------------------
@given(
    st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    st.floats(-math.pi, math.pi),
    st.floats(0.0, 1.5),
    st.one_of(st.floats(-3.0, -0.01), st.floats(0.01, 3.0)),
)
def test_arc_lies_on_circle_of_radius_v_over_w(p, theta, v, w):
    """Constant (v, w) motion is a circle of radius v/|w| about the centre of rotation
    ``p + (v/w) n`` (n the left normal); the swept angle about it is ``w dt``."""
    dt = 0.1
    new_p, new_theta = _integrate(f32(p), f32(theta), f32(v), f32(w), 0.1)
    new_p, new_theta = np.asarray(new_p, np.float64), float(new_theta)
    radius = v / w
    centre = np.asarray(p) + radius * np.array([-math.sin(theta), math.cos(theta)])
    assert np.hypot(*(new_p - centre)) == pytest.approx(abs(radius), abs=2e-5 + 2e-6 * abs(radius))
    if v > 1e-3:
        start_angle = math.atan2(*(np.asarray(p) - centre)[::-1])
        end_angle = math.atan2(*(new_p - centre)[::-1])
        swept = (end_angle - start_angle + math.pi) % (2 * math.pi) - math.pi
        assert swept == pytest.approx(w * dt, abs=2e-4 / max(abs(radius), 1e-3) + 1e-5)
    expected_heading = (theta + w * dt + math.pi) % (2 * math.pi) - math.pi
    assert math.cos(new_theta - expected_heading) == pytest.approx(1.0, abs=1e-8)
    assert -math.pi < new_theta <= math.pi + 1e-6


@pytest.mark.parametrize(
    ("theta", "v", "w", "dt"),
    [(0.3, 1.5, 1.5, 0.1), (-2.0, 0.7, -1.2, 0.1), (3.1, 1.0, 0.5, 0.3), (1.0, 1.5, -0.02, 0.1)],
)
def test_arc_matches_substepped_ode(theta, v, w, dt):
    p = np.array([0.4, -1.2])
    new_p, new_theta = _integrate(f32(p), f32(theta), f32(v), f32(w), dt)
    ref_p, ref_theta = substep_ode(p, theta, v, w, dt, substeps=2000)
    np.testing.assert_allclose(new_p, ref_p, atol=2e-6 + 1e-5 * v * dt)
    assert math.cos(float(new_theta) - ref_theta) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("w", [0.0, 0.005, -0.0099])
def test_straight_step_below_arc_threshold(w):
    p, theta, v = np.array([1.0, 2.0]), 0.7, 1.2
    new_p, new_theta = kin.integrate_unicycle(f32(p), f32(theta), f32(v), f32(w), 0.1)
    np.testing.assert_allclose(
        new_p, p + v * 0.1 * np.array([math.cos(0.7), math.sin(0.7)]), atol=1e-6
    )
    assert float(new_theta) == pytest.approx(theta + w * 0.1, abs=1e-6)


def test_heading_wraps_across_pi():
    _, new_theta = kin.integrate_unicycle(f32([0.0, 0.0]), f32(3.1), f32(1.0), f32(1.5), 0.1)
    assert float(new_theta) == pytest.approx(3.1 + 0.15 - 2 * math.pi, abs=1e-5)


def test_integrate_batched():
    p = f32(np.zeros((3, 2)))
    new_p, new_theta = kin.integrate_unicycle(
        p, f32([0.0, 0.5, 1.0]), f32([1.0, 1.0, 0.0]), f32([0.0, 1.0, 1.0]), 0.1
    )
    assert new_p.shape == (3, 2) and new_theta.shape == (3,)
    np.testing.assert_allclose(new_p[0], [0.1, 0.0], atol=1e-7)
    np.testing.assert_allclose(new_p[2], [0.0, 0.0], atol=1e-7)  # v = 0 turns on the spot


# ---------------------------------------------------------------------------------------
# omni_to_unicycle (paper eq. 4, both-sided clip)
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("command", "heading", "v", "w"),
    [
        ([1.0, 0.0], 0.0, 1.0, 0.0),  # aligned
        ([0.0, 1.0], 0.0, 0.0, 1.5),  # 90 deg left: -delta/tau = 7.85 -> clipped at +1.5
        ([0.0, -1.0], 0.0, 0.0, -1.5),  # 90 deg right: clipped at -1.5 (both sides)
        ([-1.0, 0.0], 0.0, 0.0, -1.5),  # behind: delta = pi (wrapped), v = max(0, -1) = 0
        ([math.cos(0.05), math.sin(0.05)], 0.0, math.cos(0.05), 0.0),  # inside deadband
        ([math.cos(0.15), math.sin(0.15)], 0.0, math.cos(0.15), 0.75),  # -(-0.15)/0.2
        ([0.8 * math.cos(-0.2), 0.8 * math.sin(-0.2)], 0.0, 0.8 * math.cos(0.2), -1.0),
        # heading 3.0, target -3.0: delta = wrap(6.0) = 6 - 2 pi: turn left across pi
        (
            [math.cos(-3.0), math.sin(-3.0)],
            3.0,
            math.cos(6.0 - 2 * math.pi),
            -(6.0 - 2 * math.pi) / 0.2,
        ),
        ([0.02, 0.0], 0.0, 0.0, 0.0),  # |v_cmd| <= 0.02 stops
        ([0.0, 0.0199], 1.0, 0.0, 0.0),
        ([0.0, 0.0], -2.0, 0.0, 0.0),
        ([0.021, 0.0], 0.0, 0.021, 0.0),  # just above the stop speed
        ([1.5, 0.0], 0.5, 1.5 * math.cos(0.5), -1.5),  # -0.5/0.2 = -2.5 -> -1.5
        ([1.5, 0.0], -0.101, 1.5 * math.cos(0.101), 0.505),  # just outside the deadband
    ],
)
def test_omni_to_unicycle_hand_cases(command, heading, v, w):
    linear, angular = _omni(f32(command), f32(heading))
    assert float(linear) == pytest.approx(v, abs=2e-6)
    assert float(angular) == pytest.approx(w, abs=2e-5)


@given(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), st.floats(-math.pi, math.pi))
def test_omni_to_unicycle_invariants(command, heading):
    linear, angular = (float(x) for x in _omni(f32(command), f32(heading)))
    speed = math.hypot(*command)
    assert -OMEGA_MAX - 1e-6 <= angular <= OMEGA_MAX + 1e-6
    assert 0.0 <= linear <= speed * (1 + 1e-6) + 1e-7
    if speed <= STOP * 0.999:
        assert linear == angular == 0.0
    elif speed > STOP * 1.001:
        delta = (heading - math.atan2(command[1], command[0]) + math.pi) % (2 * math.pi) - math.pi
        assert linear == pytest.approx(max(0.0, speed * math.cos(delta)), abs=1e-4)
        if abs(delta) < DEADBAND - 1e-4:
            assert angular == 0.0
        elif DEADBAND + 1e-4 < abs(delta) < math.pi - 1e-4:
            # Turns toward the command, never away from it.
            assert angular * delta < 0


def test_omni_to_unicycle_gradient_finite_at_zero_command():
    g = jax.grad(
        lambda c, h: sum(kin.omni_to_unicycle(c, h, TAU, OMEGA_MAX, DEADBAND, STOP)), argnums=(0, 1)
    )(f32([0.0, 0.0]), f32(0.3))
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in g)


# ---------------------------------------------------------------------------------------
# command_velocity: box, then speed clip
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("velocity", "action", "expected"),
    [
        ([0.0, 0.0], [1.0, 1.0], [0.5, 0.5]),
        ([1.0, 0.0], [-1.0, 0.5], [0.5, 0.25]),
        # (5, 0.5) -> box (1.5, 0.5) -> speed 1.5811 -> scaled to 1.5
        (
            [0.0, 0.0],
            [10.0, 1.0],
            [1.5 * 1.5 / math.hypot(1.5, 0.5), 1.5 * 0.5 / math.hypot(1.5, 0.5)],
        ),
        ([0.0, 0.0], [-10.0, -10.0], [-1.5 / math.sqrt(2), -1.5 / math.sqrt(2)]),
        ([1.2, 0.9], [0.0, 0.0], [1.2, 0.9]),  # speed exactly 1.5: unchanged
        ([0.0, 0.0], [1e9, -1e9], [1.5 / math.sqrt(2), -1.5 / math.sqrt(2)]),
    ],
)
def test_command_velocity_hand_cases(velocity, action, expected):
    np.testing.assert_allclose(_command(f32(velocity), f32(action)), expected, atol=1e-6)


@given(
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
    st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
)
def test_command_velocity_box_then_disc(velocity, action):
    got = np.asarray(_command(f32(velocity), f32(action)), np.float64)
    raw = np.asarray(velocity, np.float32) + np.float32(0.5) * np.asarray(action, np.float32)
    boxed = np.clip(raw.astype(np.float64), -1.5, 1.5)
    speed = np.hypot(*boxed)
    expected = boxed if speed <= 1.5 else boxed * 1.5 / speed
    np.testing.assert_allclose(got, expected, atol=2e-6)
    assert np.hypot(*got) <= 1.5 + 1e-5


def test_heading_velocity():
    v = kin.heading_velocity(f32([1.5, 0.0, 2.0]), f32([0.0, 1.0, -math.pi / 2]))
    np.testing.assert_allclose(v, [[1.5, 0.0], [0.0, 0.0], [0.0, -2.0]], atol=1e-6)
