"""Differential-drive (unicycle) robot kinematics (docs/method.md section 2).

The policy commands an omnidirectional velocity; a differential-drive robot tracks it
by turning toward it (paper eq. 4) and driving along its heading. Pure functions over
arrays with any leading batch axes. Units: m, s, m/s, rad, rad/s.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rvojax import rules
from rvojax.geometry import norm, wrap_angle

Array = jax.Array


def command_velocity(
    velocity: Array,
    action: Array,
    action_scale: float | Array,
    max_component: float | Array,
    max_speed: float | Array,
) -> Array:
    """``v_cmd = v + mu * a``, clipped to the box ``[-max_component, max_component]^2``
    and then to the disc of radius ``max_speed``. Shapes ``(..., 2)``."""
    command = velocity + action_scale * action
    command = jnp.clip(command, -max_component, max_component)
    speed = norm(command)
    scale = jnp.where(speed > max_speed, max_speed / jnp.maximum(speed, 1e-6), 1.0)
    return command * scale[..., None]


def omni_to_unicycle(
    command: Array,
    heading: Array,
    turn_time_constant: float | Array,
    max_angular_speed: float | Array,
    heading_deadband: float | Array,
    stop_speed: float | Array,
    upper_only: bool | Array = False,
) -> tuple[Array, Array]:
    """Paper eq. 4: omnidirectional command ``(..., 2)`` -> ``(v, omega)``, each ``(...)``.

    ``delta = wrap(heading - atan2(v_y, v_x))``, ``omega = clip(-delta / tau, +-omega_max)``,
    ``omega = 0`` inside the heading deadband, ``v = max(0, |v_cmd| cos delta)``, and both
    zero below ``stop_speed``.

    ``upper_only``: bound ``omega`` from above only, as the authors' simulator does
    (``mobile_robot.omni2diff``: ``if w > w_max: w = w_max``), so clockwise turns are
    unbounded (up to ``pi / tau`` = 15.7 rad/s). Physically wrong; the authors'-conditions
    rule of :meth:`rvojax.env.EnvParams.authors`.
    """
    speed = norm(command)
    moving = speed > stop_speed
    # atan2 at the origin has an undefined gradient; the result is masked there anyway.
    safe_command = jnp.where(moving[..., None], command, jnp.array([1.0, 0.0], command.dtype))
    target = jnp.arctan2(safe_command[..., 1], safe_command[..., 0])
    delta = wrap_angle(heading - target)
    omega = jnp.minimum(-delta / turn_time_constant, max_angular_speed)
    omega = rules.unless(upper_only, lambda w: jnp.maximum(w, -max_angular_speed), omega)
    omega = jnp.where(jnp.abs(delta) < heading_deadband, 0.0, omega)
    linear = jnp.maximum(0.0, speed * jnp.cos(delta))
    return jnp.where(moving, linear, 0.0), jnp.where(moving, omega, 0.0)


def integrate_unicycle(
    position: Array,
    heading: Array,
    linear_speed: Array,
    angular_speed: Array,
    dt: float | Array,
    arc_threshold: float | Array = 0.01,
) -> tuple[Array, Array]:
    """Exact constant-(v, omega) motion over ``dt``.

    Follows the circular arc when ``|omega| >= arc_threshold`` and a straight Euler step
    otherwise. Returns the new position ``(..., 2)`` and heading ``(...)`` wrapped to
    ``(-pi, pi]``.
    """
    turning = jnp.abs(angular_speed) >= arc_threshold
    safe_omega = jnp.where(turning, angular_speed, 1.0)
    new_heading = heading + angular_speed * dt
    radius = linear_speed / safe_omega
    arc_dx = radius * (jnp.sin(new_heading) - jnp.sin(heading))
    arc_dy = radius * (jnp.cos(heading) - jnp.cos(new_heading))
    line_dx = linear_speed * jnp.cos(heading) * dt
    line_dy = linear_speed * jnp.sin(heading) * dt
    dx = jnp.where(turning, arc_dx, line_dx)
    dy = jnp.where(turning, arc_dy, line_dy)
    return position + jnp.stack([dx, dy], axis=-1), wrap_angle(new_heading)


def heading_velocity(linear_speed: Array, heading: Array) -> Array:
    """World-frame velocity ``v (cos theta, sin theta)`` of a unicycle, ``(..., 2)``."""
    return linear_speed[..., None] * jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
