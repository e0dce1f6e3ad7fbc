"""NH-ORCA: ORCA for differential-drive robots with a bounded tracking error.

After Alonso-Mora, Breitenmoser, Rufli, Beardsley and Siegwart, "Optimal reciprocal
collision avoidance for multiple non-holonomic robots" (DARS 2010). Each robot picks a
*holonomic* velocity ``v_H`` with ORCA and tracks it with its own controller; if the
robot can follow the straight holonomic trajectory within a distance ``E``, inflating
every moving robot's radius by ``E`` keeps ORCA's collision-avoidance argument valid.
The holonomic velocities a robot may choose are therefore restricted to the set it can
track within ``E``: a maximum speed that falls with the angle between ``v_H`` and the
robot's heading.

Tracking bound for *this* simulator's robot (docs/method.md section 2), derived here
------------------------------------------------------------------------
The paper derives its bound for its own tracking law (a circular arc, then a straight
line). The robots here track with paper eq. 4 of RL-RVO instead: with heading error
``delta`` the angular speed is ``-delta / tau`` clipped to ``omega_max`` and the linear
speed ``|v_H| max(0, cos delta)``. Holding ``v_H`` fixed, in continuous time the error
``e = p_H - p`` grows at ``|de/dt| = |v_H| h(delta)`` with ``h = |sin delta|`` for
``|delta| < pi/2`` and ``h = 1`` beyond (the robot stands while turning), while
``|d delta/dt| = min(|delta| / tau, omega_max)``. Hence, for the initial angle ``phi``,

    |e(t)| <= |v_H| G(phi),   G(phi) = int_0^phi h(x) / min(x / tau, omega_max) dx,

which has the closed form (``x_s = tau omega_max``, ``Si`` the sine integral)

    G = tau [Si(min(a, pi/2)) + ln(max(a, pi/2) / (pi/2))] + F(a, phi) / omega_max,
    a = min(phi, x_s),  F(lo, hi) = cos(min(lo, pi/2)) - cos(min(hi, pi/2))
                                    + max(hi, pi/2) - max(lo, pi/2).

With ``tau = 0.2 s`` and ``omega_max = 1.5 rad/s``, ``G(pi) = 1.74 s``; the discrete
simulator (0.1 s steps, exact arcs) stays below G at every angle (checked in the
tests). The trackable speed is ``V_H(phi) = min(max_speed, E / G(phi))``, giving the
set of trackable holonomic velocities ``{s u(theta + phi): s <= V_H(phi)}``.

What is implemented
-------------------
* ORCA (:func:`rvojax.baselines.orca.orca_velocities`, RVO2's algorithm) on holonomic
  velocities: the current velocity of every robot is its holonomic velocity of the
  previous step (``state.command``, zero after a reset), so reciprocity holds exactly
  between NH-ORCA robots; moving robots' radii are ``body + radius_margin + E``
  (stopped robots and discs do not move, so they are not inflated by ``E``); the
  controller's default ``radius_margin`` is 0, ``E`` being its safety margin.
* The trackable set approximated by a polygon, as in the paper: its vertices lie on the
  boundary ``V_H(phi)`` (``2 * polygon_vertices`` edges, from the angle where ``E / G``
  meets the speed disc round the back of the robot), and its edges enter the linear
  program as hard lines (kept by RVO2's ``linearProgram3`` like obstacle lines),
  intersected with the ``max_speed`` disc. The boundary is convex between vertices, so
  every chord lies inside the trackable set; its one concave corner, straight behind
  the robot (``V_H`` is smallest there), is a vertex, and the intersection of the edge
  half-planes lies inside the polygon: the constraint is conservative.

Simplified
----------
* The bound is the continuous-time one above, not the paper's (it assumes the paper's
  arc-tracking controller); the robot's own wheel-speed limits are not modelled beyond
  ``max_speed`` and ``omega_max``.
* The heading deadband (no turning while ``|delta| < 0.1 rad``) leaves a residual
  heading error that is never corrected for a fixed ``v_H``; its drift (at most
  ``|v_H| sin 0.1``, 0.015 m per 0.1 s step) is not counted in ``E``. NH-ORCA re-plans
  every step from the actual positions.
* Added, not in the paper: the preferred velocity slows down within
  ``arrival_time * desired_speed`` of the goal (see :class:`NHOrcaController`).
* The holonomic velocity is commanded exactly; the environment's velocity box never
  binds because ``|v_H| <= max_speed``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from rvojax.baselines.orca import Lines, OrcaParams, orca_velocities, state_agents
from rvojax.controller import command_to_action
from rvojax.env import EnvParams, EnvState
from rvojax.observation import Observation
from rvojax.validation import check_range

Array = jax.Array

_HALF_PI = 0.5 * jnp.pi


def _sine_integral(x: Array) -> Array:
    """``Si(x)`` for ``0 <= x <= pi/2`` (Taylor series, error below 1e-10)."""
    x2 = x * x
    term = x
    total = x
    for k in range(1, 9):
        term = -term * x2 / ((2 * k) * (2 * k + 1))
        total = total + term / (2 * k + 1)
    return total


def tracking_error_factor(
    angle: Array, turn_time_constant: float | Array, max_angular_speed: float | Array
) -> Array:
    """``G(phi)`` (s): bound on the tracking error per unit holonomic speed.

    A robot of docs/method.md section 2 tracking a fixed holonomic velocity at angle ``phi`` from
    its heading stays within ``|v_H| G(|phi|)`` of the holonomic trajectory (continuous
    time, heading deadband ignored; see the module docstring). Elementwise over
    ``angle`` (rad, any shape).
    """
    phi = jnp.abs(angle)
    tau = turn_time_constant
    saturation = tau * max_angular_speed  # |delta| above which omega is clipped
    a = jnp.minimum(phi, saturation)
    proportional = tau * (
        _sine_integral(jnp.minimum(a, _HALF_PI)) + jnp.log(jnp.maximum(a, _HALF_PI) / _HALF_PI)
    )
    swept = (
        jnp.cos(jnp.minimum(a, _HALF_PI))
        - jnp.cos(jnp.minimum(phi, _HALF_PI))
        + jnp.maximum(phi, _HALF_PI)
        - jnp.maximum(a, _HALF_PI)
    )
    return proportional + swept / max_angular_speed


def trackable_speed(
    angle: Array,
    tracking_error: float | Array,
    max_speed: float | Array,
    turn_time_constant: float | Array,
    max_angular_speed: float | Array,
) -> Array:
    """``V_H(phi) = min(max_speed, E / G(phi))`` (m/s): the largest holonomic speed at
    angle ``phi`` from the heading that the robot tracks within ``tracking_error``."""
    g = tracking_error_factor(angle, turn_time_constant, max_angular_speed)
    return jnp.minimum(max_speed, tracking_error / jnp.maximum(g, 1e-12))


def speed_polygon(
    tracking_error: float | Array,
    max_speed: float | Array,
    turn_time_constant: float | Array,
    max_angular_speed: float | Array,
    vertices: int,
) -> tuple[Array, Array]:
    """Robot-frame vertices of the inscribed trackable-velocity chain.

    Returns ``points (2 * vertices + 1, 2)`` (m/s), counter-clockwise from the angle
    ``phi*`` where ``E / G`` meets the speed disc, round the back (``phi = pi``) to
    ``-phi*``, and ``valid ()``: False when the whole disc is trackable.
    """
    limit = tracking_error / max_speed  # G(phi*) = E / V
    g_back = tracking_error_factor(jnp.pi, turn_time_constant, max_angular_speed)
    valid = g_back > limit

    def bisect(_, bracket):
        low, high = bracket
        mid = 0.5 * (low + high)
        above = tracking_error_factor(mid, turn_time_constant, max_angular_speed) > limit
        return jnp.where(above, low, mid), jnp.where(above, mid, high)

    _, high = jax.lax.fori_loop(0, 60, bisect, (jnp.zeros(()), jnp.full((), jnp.pi)))
    start = jnp.where(valid, high, jnp.pi)
    # Quadratic spacing: the boundary bends fastest just past phi*; with 4 vertices per
    # side the polygon keeps 97 % of the trackable set's area (uniform spacing: 90 %).
    fraction = (jnp.arange(vertices + 1) / vertices) ** 2
    upper = start + (jnp.pi - start) * fraction  # phi* .. pi
    angles = jnp.concatenate([upper, -upper[-2::-1]])  # phi* .. pi .. -phi*
    speed = trackable_speed(
        angles, tracking_error, max_speed, turn_time_constant, max_angular_speed
    )
    points = speed[:, None] * jnp.stack([jnp.cos(angles), jnp.sin(angles)], axis=-1)
    return points, valid


@dataclasses.dataclass(frozen=True)
class NHOrcaController:
    """NH-ORCA (Alonso-Mora et al. 2010) for the simulator's differential-drive robots.

    Holonomic ORCA with radii inflated by the tracking error ``E`` and the holonomic
    velocity restricted, per robot, to the polygon of velocities its unicycle tracks
    within ``E`` (maximum speed reduced with the heading error, bound derived in the
    module docstring from docs/method.md section 2 with the environment's ``tau`` and
    ``omega_max``). What is simplified is listed in the module docstring.

    Attributes:
      params: :class:`~rvojax.baselines.orca.OrcaParams`. The default has
        ``radius_margin = 0``: NH-ORCA's own margin is ``E``, so a moving robot's ORCA
        radius is ``body + E = 0.3 m``, the training collision radius ``R_c`` that
        :class:`~rvojax.baselines.orca.OrcaController` also uses (its 0.1 m margin), and
        stopped robots keep their body radius. Adding the 0.1 m margin on top of ``E``
        traps robots in gaps between arrived robots (random, 20 robots: success 0.60
        instead of 0.97 over 40 episodes).
      tracking_error: ``E`` (m). The default 0.1 m still allows full speed within
        0.33 rad of the heading (0.3 m/s at 1 rad, 0.06 m/s straight behind); 0.05 m
        lets the deadband drift cause collisions, 0.15 m is slower.
      polygon_vertices: polygon vertices per side between ``phi*`` and the back
        (``2 * polygon_vertices`` hard lines per robot).
      arrival_time: the preferred velocity is ``v_des`` scaled by
        ``min(1, distance_to_goal / (arrival_time * desired_speed))`` (s; 0 disables).
        Not part of the paper: with the full-speed ``v_des`` a robot that arrives beside
        its goal is capped to small lateral speeds by the polygon and circles the goal
        just outside the 0.2 m tolerance (random, 10 robots: success 0.78 without,
        0.97 with 0.5 s).
    """

    params: OrcaParams = dataclasses.field(default_factory=lambda: OrcaParams(radius_margin=0.0))
    tracking_error: float = 0.1
    polygon_vertices: int = 4
    arrival_time: float = 0.5
    name: str = "nh-orca"

    def __post_init__(self) -> None:
        check_range(
            "NHOrcaController", "tracking_error", self.tracking_error, 0.0, 10.0, low_open=True
        )
        check_range(
            "NHOrcaController", "polygon_vertices", self.polygon_vertices, 1, 64, integer=True
        )
        check_range("NHOrcaController", "arrival_time", self.arrival_time, 0.0, 1e3)

    def speed_lines(self, heading: Array, env_params: EnvParams) -> Lines:
        """Hard half-planes of every robot's trackable polygon: ``Lines`` ``(N, K, ...)``
        with ``K = 2 * polygon_vertices``, in the world frame."""
        chain, valid = speed_polygon(
            self.tracking_error,
            self.params.max_speed,
            env_params.turn_time_constant,
            env_params.max_angular_speed,
            self.polygon_vertices,
        )
        cos, sin = jnp.cos(heading)[:, None], jnp.sin(heading)[:, None]
        world = jnp.stack(
            [
                cos * chain[None, :, 0] - sin * chain[None, :, 1],
                sin * chain[None, :, 0] + cos * chain[None, :, 1],
            ],
            axis=-1,
        )  # (N, 2K + 1, 2)
        edge = world[:, 1:] - world[:, :-1]
        length = jnp.sqrt(jnp.sum(edge * edge, axis=-1))
        usable = valid & (length > 1e-9)
        direction = edge / jnp.where(usable, length, 1.0)[..., None]
        return Lines(point=world[:, :-1], direction=direction, valid=usable, hard=usable)

    def __call__(self, key: Array, obs: Observation, state: EnvState, params: EnvParams) -> Array:
        """``(N, 2)`` action for one environment (see :class:`rvojax.controller.Controller`)."""
        del key, obs
        n = state.position.shape[0]
        position, velocity, pref, radius, active, static = state_agents(
            state, params, state.command
        )
        if self.arrival_time > 0.0:
            to_goal = jnp.linalg.norm(state.goal - state.position, axis=-1)
            scale = jnp.minimum(1.0, to_goal / (self.arrival_time * params.desired_speed))
            pref = pref.at[:n].multiply(scale[:, None])
        # Only robots that move have a tracking error.
        radius = radius + jnp.where(static, 0.0, self.tracking_error)
        lines = self.speed_lines(state.heading, params)
        d = position.shape[0] - n
        if d > 0:  # discs need no polygon
            pad = lambda x: jnp.concatenate([x, jnp.zeros((d, *x.shape[1:]), x.dtype)])
            lines = Lines(*(pad(x) for x in lines))
        command = orca_velocities(
            position,
            velocity,
            pref,
            radius,
            active,
            static,
            state.segment,
            state.segment_mask,
            self.params,
            extra_lines=lines,
        )[:n]
        return command_to_action(command, state, params)
