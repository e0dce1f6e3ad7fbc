"""The RL-RVO multi-robot navigation environment: gymnax-style and functional.

``env = NavigationEnv(scenario)`` holds only static structure (the scenario generator and
``kappa``); every number lives in :class:`EnvParams`, a pytree passed explicitly::

    env = NavigationEnv(CircleScenario(num_robots=10))
    params = EnvParams.train()
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

One environment has ``N`` robot slots (an axis of every array, with an active mask);
``jax.vmap`` over ``reset``/``step`` batches environments. Each robot is an agent:
``reward``, ``terminated`` and ``truncated`` have shape ``(N,)``.

Episode rules (docs/method.md sections 1-4): a robot *terminates* the step it reaches its goal or
collides, then stops and stays as a static obstacle; one that a layout places on its
goal (``RandomScenario.parked``) has arrived at reset. The episode ends when no robot is
moving, at the first collision when ``reset_on_collision``, or after ``max_steps``; the
robots still moving then are *truncated* (their return should be bootstrapped). With
``EnvParams.respawn`` (the authors' training episodes) a robot that collides or runs out
of its own ``max_steps`` goes back to its start instead and the episode goes on until
every robot has arrived at once or ``respawn_horizon`` steps; a robot cut off by its own
limit is truncated. ``step`` resets finished episodes automatically; ``step_env`` never
resets an episode. Both put the observation before any reset or respawn in
``info["final_observation"]``.

A non-finite action of a moving robot is never rewarded: it is an error in checked mode
(``NavigationEnv(..., check_actions=True)``) and otherwise a zero command with no reward
bonus (see :meth:`NavigationEnv.step_env`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.experimental import checkify

from rvojax import geometry as geo
from rvojax import kinematics as kin
from rvojax import rules
from rvojax.observation import (
    NEIGHBOUR_DIM,
    PROPRIO_DIM,
    NeighbourTerms,
    Observation,
    Scene,
    build_observation,
    desired_velocity,
    neighbour_terms,
)
from rvojax.reward import RewardParams, rvo_reward
from rvojax.scenarios import Scenario
from rvojax.validation import ConfigError, check_choice, check_range

Array = jax.Array

ACTION_DIM = 2
# The EnvParams switches of the authors'-simulator rules, in the order of its docstring.
AUTHORS_RULES = (
    "turn_clip_upper_only",
    "round_controls",
    "round_observation",
    "cones_on_raw_command",
    "zero_velocity_static",
    "empty_neighbour_token",
)
# EnvParams fields a policy is trained for: its evaluations and validations take them
# from its training config (under the authors' rules the test scripts' mu replaces its own).
POLICY_FIELDS = ("action_scale", "observation_judges_velocity")
# The test scripts' action scale (``policy_test.py``: ``acceler_vel=1.0``).
AUTHORS_ACTION_SCALE = 1.0


@struct.dataclass
class EnvParams:
    """Every constant of the simulator (docs/method.md sections 1-4). Units: m, s, m/s, rad.

    The defaults are the authors' training setting; :meth:`train` and :meth:`evaluation`
    are the two presets. All fields are pytree leaves (vmappable), none changes a shape.

    Attributes:
      dt: control period (s).
      safety_margin: added to the body radius to get the virtual collision radius
        ``R_c`` used in the observation and reward (0.1 train, 0.2 authors' tests).
      collision_margin: a collision is counted at ``distance <= r_i + margin + r_j``
        (robot-segment: ``<= r_i + margin``). 0.1 in training, 0 (true contact) in
        evaluation.
      sensing_range: ``d_l``, neighbours' centres within this distance are sensed (m).
      max_velocity_component: the per-axis box on the commanded velocity (m/s).
      max_speed: the speed limit applied after the box (m/s).
      desired_speed: speed of the desired velocity toward the goal (m/s).
      max_angular_speed: ``omega_max`` (rad/s), clipped on both sides.
      turn_time_constant: ``tau`` of paper eq. 4 (s).
      heading_deadband: ``|delta|`` below which ``omega = 0`` (rad).
      stop_speed: commands at or below this speed stop the robot (m/s).
      arc_threshold: ``|omega|`` from which the exact arc is integrated (rad/s).
      action_scale: ``mu`` in ``v_cmd = v + mu * a`` (0.5 in the authors' training).
      goal_tolerance: a robot within this distance of its goal has arrived (m).
      max_steps: episode step limit (150 train, 300 evaluation).
      reset_on_collision: end the episode at the first collision.
      remove_collided: robots that collide leave the world (they vanish from the others'
        observations and collision checks) instead of staying as static obstacles. With
        ``reset_on_collision=False`` this gives each robot its own episode, unaffected by
        other robots' crashes (an rvojax training option; the authors reset instead).
      respawn: the authors' training episodes (``multi_ppo.py``: ``env.reset_one(i)``):
        a robot that collides, or whose own ``max_steps`` have run out (one parked at its
        goal included), goes back to its start, at rest, while the others go on, so
        robots meet others at every stage of their routes and keep meeting the parked
        ones. A robot due back whose start is blocked (another robot's body closer than
        the two radii plus ``safety_margin + collision_margin``) waits outside the world
        (:attr:`EnvState.active` false) until the start is clear. The episode then ends
        when every robot of the layout has arrived at once, or after
        ``respawn_horizon`` steps. Needs ``reset_on_collision=False``.
      respawn_horizon: the step limit of an episode with ``respawn`` (the authors' 450
        steps per robot per PPO epoch, after which they reset every robot).
      disc_horizon: expected collision times at or beyond this count as none, for discs
        and robots (s).
      segment_horizon: the same for line segments (s).
      inverse_time_offset: the 0.2 in ``r_e = 1 / (t_e + 0.2)`` (s).
      observation_judges_velocity: the observation's expected collision times (its
        ``r_e``) judge each robot's actual velocity after the step instead of the command
        of the step that led there (the authors'); the reward still judges the command.
        An rvojax option: the command's ``r_e`` feeds the policy's own previous action
        back into its input, and beside a parked robot a deterministic policy can then
        flip on alternate steps between a command into the cone (seen next as
        ``r_e > 0``) and one out of it (seen as ``r_e = 0``), turning in place. A
        property of the policy: it must be trained and evaluated with the same value.
      reward: :class:`~rvojax.reward.RewardParams`.

    The authors'-simulator rules (all off by default; :meth:`authors` turns them on). Each
    reproduces what the simulator the paper's Table III was measured in computes
    (hanruihua/intelligent-robot-simulator v2.5 driven by rl_rvo_nav's ``gym_env`` and
    ``policy_test/post_train.py``; docs/method.md section 9):

      turn_clip_upper_only: bound the turn rate from above only (``omni2diff``), so
        clockwise turns are unbounded (:func:`~rvojax.kinematics.omni_to_unicycle`).
      round_controls: round the action to 0.01 before ``v + mu a`` (``post_train``:
        ``np.round(action, 2)``) and ``(v, omega)`` to 0.01 before integrating
        (``move_from_omni``: ``np.round(omni2diff(...), 2)``).
      round_observation: round every observation entry to 0.01 (``ir_gym``:
        ``np.round(observation, 2)``).
      cones_on_raw_command: the cones (observation and reward) judge ``v + mu a`` before
        the velocity box and the speed limit (``mrnav.step_ir`` passes the unclipped
        command to ``rvo_inter``; only ``move_forward`` clips it).
      zero_velocity_static: a neighbour whose velocity is exactly zero gets the VO apex of a
        static obstacle even while it navigates (``rvo_inter.config_vo_circle2``: ``if mvx
        == 0 and mvy == 0: mode = 'vo'``), e.g. every robot at the first step.
      empty_neighbour_token: a robot with no neighbour in range is fed one all-zero
        8-vector (``ir_gym``: ``exter_obs = np.zeros(8)``) instead of an empty sequence.
    """

    dt: float = 0.1
    safety_margin: float = 0.1
    collision_margin: float = 0.1
    sensing_range: float = 4.0
    max_velocity_component: float = 1.5
    max_speed: float = 1.5
    desired_speed: float = 1.5
    max_angular_speed: float = 1.5
    turn_time_constant: float = 0.2
    heading_deadband: float = 0.1
    stop_speed: float = 0.02
    arc_threshold: float = 0.01
    action_scale: float = 0.5
    goal_tolerance: float = 0.1
    max_steps: int = 150
    reset_on_collision: bool = True
    remove_collided: bool = False
    respawn: bool = False
    respawn_horizon: int = 450
    disc_horizon: float = 5.0
    segment_horizon: float = 1.0
    inverse_time_offset: float = 0.2
    observation_judges_velocity: bool = False
    reward: RewardParams = RewardParams()
    turn_clip_upper_only: bool = False
    round_controls: bool = False
    round_observation: bool = False
    cones_on_raw_command: bool = False
    zero_velocity_static: bool = False
    empty_neighbour_token: bool = False

    def __post_init__(self) -> None:
        o = "EnvParams"
        check_range(o, "dt", self.dt, 0.0, 1.0, low_open=True)
        for name in ("safety_margin", "collision_margin", "stop_speed", "arc_threshold"):
            check_range(o, name, getattr(self, name), 0.0, 10.0)
        for name in (
            "sensing_range",
            "max_velocity_component",
            "max_speed",
            "desired_speed",
            "max_angular_speed",
            "turn_time_constant",
            "action_scale",
            "goal_tolerance",
            "disc_horizon",
            "segment_horizon",
            "inverse_time_offset",
        ):
            check_range(o, name, getattr(self, name), 0.0, 1e4, low_open=True)
        check_range(o, "heading_deadband", self.heading_deadband, 0.0, 3.14159266)
        check_range(o, "max_steps", self.max_steps, 1, 10**7, integer=True)
        check_range(o, "respawn_horizon", self.respawn_horizon, 1, 10**7, integer=True)
        for name in (
            "reset_on_collision",
            "remove_collided",
            "respawn",
            "observation_judges_velocity",
            *AUTHORS_RULES,
        ):
            value = getattr(self, name)
            # Arrays and tracers are rebuilt leaves inside transformations: not checked.
            if isinstance(value, (str, int, float, np.number)) and not isinstance(
                value, (bool, np.bool_)
            ):
                raise ConfigError(f"EnvParams.{name} must be true or false, got {value!r}")
        if rules.is_static(self.respawn) and rules.is_static(self.reset_on_collision):
            if self.respawn and self.reset_on_collision:
                raise ConfigError(
                    "EnvParams.respawn needs reset_on_collision=False (a collision would "
                    "end the episode before the robot could go back to its start)"
                )

    @classmethod
    def train(cls, **overrides: Any) -> EnvParams:
        """The authors' training setting (docs/method.md sections 1-2): margin 0.1 m counted as a
        collision, goal tolerance 0.1 m, 150-step episodes, ``mu = 0.5``."""
        return cls(**overrides)

    @classmethod
    def evaluation(cls, **overrides: Any) -> EnvParams:
        """The paper's test protocol (docs/method.md section 7, the authors' test scripts): true
        body contact counts as collision, goal tolerance 0.2 m, 300-step episodes,
        safety margin 0.2 m. ``action_scale`` must match the policy's training value."""
        values = dict(collision_margin=0.0, goal_tolerance=0.2, max_steps=300, safety_margin=0.2)
        values.update(overrides)
        return cls(**values)

    @classmethod
    def authors(cls, **overrides: Any) -> EnvParams:
        """The conditions the paper's Table III was measured in: :meth:`evaluation` with
        every authors'-simulator rule on (the class docstring lists them) and the test
        scripts' action scale ``mu = 1.0`` (``policy_test.py``: ``acceler_vel=1.0``, for
        a policy trained with 0.5). Use it to compare with the paper; the physical
        :meth:`evaluation` stays the default everywhere else."""
        return cls.evaluation().under_authors_rules().replace(**overrides)

    def under_authors_rules(self) -> EnvParams:
        """These parameters with every authors'-simulator rule on and the test scripts'
        action scale (what :meth:`authors` adds to :meth:`evaluation`); margins, goal
        tolerance, step limit and reward stay this object's, e.g. a training setting."""
        return self.replace(
            **{name: True for name in AUTHORS_RULES}, action_scale=AUTHORS_ACTION_SCALE
        )

    def policy_fields(self) -> dict[str, Any]:
        """``{name: value}`` of the fields a policy trained with these parameters is
        evaluated with (:data:`POLICY_FIELDS`)."""
        return {name: getattr(self, name) for name in POLICY_FIELDS}

    def replace(self, **changes: Any) -> EnvParams:  # typed wrapper of flax's replace
        return dataclasses.replace(self, **changes)


@struct.dataclass
class EnvState:
    """State of one environment with ``N`` robot slots, ``S`` segments, ``M`` discs.

    Attributes:
      position: ``(N, 2)`` (m).
      heading: ``(N,)`` (rad).
      velocity: ``(N, 2)`` actual world-frame velocity ``v (cos theta, sin theta)`` (m/s);
        zero from the step a robot arrives or collides.
      command: ``(N, 2)`` velocity commanded at the last step as the cones judge it (the
        unclipped ``v + mu a`` under ``cones_on_raw_command``), zero after reset (m/s).
      goal: ``(N, 2)`` (m).
      radius: ``(N,)`` body radii (m).
      active: ``(N,)`` bool robot slots in use.
      arrived: ``(N,)`` bool robots that reached their goal this episode.
      collided: ``(N,)`` bool robots that collided this episode.
      segment, segment_mask, disc_position, disc_radius, disc_mask: static obstacles.
      step: ``()`` int32 steps taken in this episode.
      start: ``(N, 2)`` where each robot (re)spawns (m): the layout's starts.
      start_heading: ``(N,)`` its heading there (rad).
      slot: ``(N,)`` bool the layout's robots; ``active`` is ``slot`` less the robots
        waiting to respawn (:attr:`EnvParams.respawn`), so always ``slot`` without it.
      robot_step: ``(N,)`` int32 steps since each robot (re)spawned.
    """

    position: Array
    heading: Array
    velocity: Array
    command: Array
    goal: Array
    radius: Array
    active: Array
    arrived: Array
    collided: Array
    segment: Array
    segment_mask: Array
    disc_position: Array
    disc_radius: Array
    disc_mask: Array
    step: Array
    start: Array
    start_heading: Array
    slot: Array
    robot_step: Array

    @property
    def stopped(self) -> Array:
        """``(N,)`` robots that no longer move (arrived or collided)."""
        return self.arrived | self.collided

    def present(self, params: EnvParams) -> Array:
        """``(N,)`` robots that physically exist: active, and not removed after a collision
        when ``params.remove_collided``."""
        return self.active & ~(self.collided & params.remove_collided)

    def static_obstacles(self) -> dict[str, np.ndarray]:
        """The unmasked obstacles of one environment as NumPy arrays, for figures:
        ``segments (S', 2, 2)`` and ``discs (M', 3)`` ``[x, y, radius]`` (m)."""
        discs = np.concatenate(
            [np.asarray(self.disc_position), np.asarray(self.disc_radius)[:, None]], axis=1
        )
        return {
            "segments": np.asarray(self.segment)[np.asarray(self.segment_mask, bool)],
            "discs": discs[np.asarray(self.disc_mask, bool)],
        }

    @property
    def moving(self) -> Array:
        """``(N,)`` active robots still navigating: the agents that act next step."""
        return self.active & ~self.arrived & ~self.collided

    def observed_command(self, params: EnvParams) -> Array:
        """``(N, 2)`` the velocity the observation's cones judge (m/s): :attr:`command`,
        or :attr:`velocity` under ``params.observation_judges_velocity``."""
        return rules.when(params.observation_judges_velocity, lambda _: self.velocity, self.command)

    def scene(self, params: EnvParams, command: Array | None = None) -> Scene:
        """The :class:`~rvojax.observation.Scene` the observation kernels read: this
        state with the robots :meth:`present` under ``params``, judging ``command``
        (``(N, 2)`` m/s; None: :meth:`observed_command`, what the observation sees)."""
        return Scene(
            position=self.position,
            heading=self.heading,
            velocity=self.velocity,
            command=self.observed_command(params) if command is None else command,
            goal=self.goal,
            radius=self.radius,
            present=self.present(params),
            stopped=self.stopped,
            segment=self.segment,
            segment_mask=self.segment_mask,
            disc_position=self.disc_position,
            disc_radius=self.disc_radius,
            disc_mask=self.disc_mask,
        )


def contacts(state: EnvState, margin: float | Array, present: Array) -> tuple[Array, Array]:
    """What each present robot's body, inflated by ``margin``, touches: ``(robots (N, N),
    obstacles (N,))`` bool, ``robots[i, j]`` for another present robot ``j``'s body and
    ``obstacles[i]`` for a static disc or a line segment."""
    p, r = state.position, state.radius
    n = p.shape[0]
    gap = geo.norm(p[None, :, :] - p[:, None, :])
    limit = r[:, None] + margin + r[None, :]
    others = present[None, :] & ~jnp.eye(n, dtype=bool)
    robot_hit = present[:, None] & others & (gap <= limit)
    disc_gap = geo.norm(state.disc_position[None, :, :] - p[:, None, :])
    disc_limit = r[:, None] + margin + state.disc_radius[None, :]
    disc_hit = jnp.any(state.disc_mask[None, :] & (disc_gap <= disc_limit), axis=1)
    seg_gap = geo.point_segment_distance(
        p[:, None, :], state.segment[None, :, 0, :], state.segment[None, :, 1, :]
    )
    seg_hit = jnp.any(state.segment_mask[None, :] & (seg_gap <= (r + margin)[:, None]), axis=1)
    return robot_hit, present & (disc_hit | seg_hit)


def _command(
    velocity: Array, action: Array, commanded: Array, params: EnvParams
) -> tuple[Array, Array]:
    """The commands of one step, both ``(N, 2)`` (m/s) and zero for the robots not
    ``commanded`` (``(N,)`` bool: not moving, or a non-finite action).

    Returns ``(command, judged)``: ``command = v + mu a`` boxed and speed-limited, which the
    robot tracks, and the command the cones judge: the same, or with
    ``params.cones_on_raw_command`` the unclipped ``v + mu a``. With
    ``params.round_controls`` the action is first rounded to 0.01.
    """
    action = rules.when(params.round_controls, rules.round_hundredths, action)
    # Masked after the arithmetic, not before: a select on the action would change how
    # XLA fuses (and rounds) ``v + mu a`` for every robot. A non-finite entry only
    # reaches the rows the mask drops, and no gradient flows through the environment.
    command = kin.command_velocity(
        velocity,
        action,
        params.action_scale,
        params.max_velocity_component,
        params.max_speed,
    )
    command = jnp.where(commanded[:, None], command, 0.0)
    raw = lambda _: jnp.where(commanded[:, None], velocity + params.action_scale * action, 0.0)
    return command, rules.when(params.cones_on_raw_command, raw, command)


def _move(
    state: EnvState, command: Array, judged: Array, acting: Array, params: EnvParams
) -> tuple[EnvState, Array]:
    """Track ``command`` for one period (paper eq. 4, then the exact arc).

    Returns the state one step on (position, heading and velocity of the ``acting``
    robots updated, :attr:`EnvState.command` set to ``judged``, what the next observation's
    cones judge) and the ``(N,)`` forward speeds (m/s)."""
    linear, angular = kin.omni_to_unicycle(
        command,
        state.heading,
        params.turn_time_constant,
        params.max_angular_speed,
        params.heading_deadband,
        params.stop_speed,
        params.turn_clip_upper_only,
    )
    linear = rules.when(params.round_controls, rules.round_hundredths, linear)
    angular = rules.when(params.round_controls, rules.round_hundredths, angular)
    new_position, new_heading = kin.integrate_unicycle(
        state.position, state.heading, linear, angular, params.dt, params.arc_threshold
    )
    position = jnp.where(acting[:, None], new_position, state.position)
    heading = jnp.where(acting, new_heading, state.heading)
    velocity = jnp.where(acting[:, None], kin.heading_velocity(linear, heading), 0.0)
    moved = state.replace(
        position=position,
        heading=heading,
        velocity=velocity,
        command=judged,
        step=state.step + 1,
    )
    return moved, linear


# What a robot's collision hit (``info["hit_now"]``, an index into this tuple). The
# codes rise with how telling the contact is, so the largest over an episode's robots
# names it: a robot that had stopped (arrived, or collided and stayed) could not have
# avoided the contact, only the moving one could; in the random scenario most
# collisions of a circle-trained policy are robots driving into robots parked on their
# goals (BENCHMARKS.md).
HIT_KINDS = ("none", "obstacle", "moving robot", "stopped robot")


def _events(
    state: EnvState, moved: EnvState, acting: Array, params: EnvParams
) -> tuple[Array, Array, Array]:
    """``(N,)`` ``(collided_now, arrived_now, hit_now)`` of the ``acting`` robots after the
    move from ``state`` to ``moved``: a robot that collides does not arrive; ``hit_now``
    (int32) is the :data:`HIT_KINDS` code of what it touched, the highest when several
    (0 without a collision), judged by who had stopped in ``state``."""
    robots, obstacles = contacts(moved, params.collision_margin, state.present(params))
    collided_now = acting & (jnp.any(robots, axis=1) | obstacles)
    stopped = jnp.any(robots & state.stopped[None, :], axis=1)
    moving = jnp.any(robots & ~state.stopped[None, :], axis=1)
    hit = jnp.select([stopped, moving, obstacles], [3, 2, 1], 0)
    hit_now = jnp.where(collided_now, hit, 0).astype(jnp.int32)
    reached = geo.norm(moved.goal - moved.position) <= params.goal_tolerance
    return collided_now, acting & reached & ~collided_now, hit_now


def _never_respawns(params: EnvParams) -> bool:
    """Whether ``params.respawn`` is off at trace time (then no respawn code is traced)."""
    return rules.is_static(params.respawn) and not params.respawn


def _episode_end(state: EnvState, collided_now: Array, params: EnvParams) -> tuple[Array, Array]:
    """``(episode_done (), due (N,))`` after a step that led to ``state``: whether the
    episode ends, and (with ``params.respawn``) the robots due back at their start: those
    that collided this step or whose own ``max_steps`` ran out."""
    plain = (
        ~jnp.any(state.moving)
        | (params.reset_on_collision & jnp.any(collided_now))
        | (state.step >= params.max_steps)
    )
    if _never_respawns(params):
        return plain, jnp.zeros_like(collided_now)
    everyone_home = ~jnp.any(state.slot & ~state.arrived)
    with_respawn = everyone_home | (state.step >= params.respawn_horizon)
    ran_out = state.robot_step >= params.max_steps
    due = params.respawn & state.active & (collided_now | ran_out) & ~with_respawn
    return jnp.where(params.respawn, with_respawn, plain), due


def _respawn(state: EnvState, due: Array, params: EnvParams) -> EnvState:
    """``state`` with the ``due`` robots (``(N,)`` bool) and those already waiting sent
    back to their starts, at rest, where the start is clear of every other robot's body
    by ``safety_margin + collision_margin``; the others wait outside the world (inactive)."""
    waiting = params.respawn & ((state.slot & ~state.active) | due)
    bodies = state.present(params) & ~due
    gap = geo.norm(state.start[:, None, :] - state.position[None, :, :]) - (
        state.radius[:, None] + state.radius[None, :]
    )
    clearance = params.safety_margin + params.collision_margin
    blocked = jnp.any(bodies[None, :] & (gap <= clearance), axis=1)
    back = waiting & ~blocked
    back_xy = back[:, None]
    return state.replace(
        position=jnp.where(back_xy, state.start, state.position),
        heading=jnp.where(back, state.start_heading, state.heading),
        velocity=jnp.where(back_xy, 0.0, state.velocity),
        command=jnp.where(back_xy, 0.0, state.command),
        active=jnp.where(waiting, back, state.active),
        arrived=state.arrived & ~waiting,
        collided=state.collided & ~waiting,
        robot_step=jnp.where(waiting, 0, state.robot_step),
    )


class NavigationEnv:
    """Functional multi-robot navigation environment over a scenario generator.

    Args:
      scenario: a generator from :mod:`rvojax.scenarios` (fixes ``N``, ``S``, ``M``).
      kappa: neighbour slots in the observation (the paper's 5).
      check_actions: checked mode: a moving robot's non-finite action is an error, raised
        through :mod:`jax.experimental.checkify` (wrap ``step``/``step_env`` in
        ``checkify.checkify`` to run them under ``jit``, ``vmap`` or ``scan``; called
        eagerly they raise at once). Off (the default), such a robot is commanded zero
        velocity and earns no reward bonus (:meth:`step_env`): a NaN from a diverged
        policy then shows up as a penalty instead of passing as a plausible reward.
    """

    def __init__(self, scenario: Scenario, kappa: int = 5, *, check_actions: bool = False) -> None:
        check_range("NavigationEnv", "kappa", kappa, 1, 64, integer=True)
        if not isinstance(check_actions, bool):
            raise ConfigError(f"NavigationEnv.check_actions must be a bool, got {check_actions!r}")
        self.scenario = scenario
        self.kappa = int(kappa)
        self.check_actions = check_actions

    def __repr__(self) -> str:
        checked = ", check_actions=True" if self.check_actions else ""
        return f"NavigationEnv({self.scenario!r}, kappa={self.kappa}{checked})"

    @property
    def num_slots(self) -> int:
        return self.scenario.num_slots

    @property
    def num_agents(self) -> int:
        return self.scenario.num_slots

    @property
    def default_params(self) -> EnvParams:
        return EnvParams.train()

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        n, k = self.num_slots, self.kappa
        return {
            "proprio": (n, PROPRIO_DIM),
            "neighbours": (n, k, NEIGHBOUR_DIM),
            "neighbour_mask": (n, k),
        }

    @property
    def action_shape(self) -> tuple[int, int]:
        """Per-environment action ``(N, 2)``: velocity increments scaled by ``mu``."""
        return (self.num_slots, ACTION_DIM)

    def check_params(self, params: EnvParams) -> None:
        """Raise :class:`ConfigError` if ``params`` cannot work with this scenario."""
        if not isinstance(params, EnvParams):
            raise ConfigError(f"expected EnvParams, got {type(params).__name__}")

    def observe(self, state: EnvState, params: EnvParams) -> Observation:
        """Observation of every robot in ``state`` (pure; ``(N, ...)`` arrays)."""
        return build_observation(state.scene(params), params, kappa=self.kappa)

    def neighbour_terms(
        self, state: EnvState, params: EnvParams, command: Array | None = None
    ) -> NeighbourTerms:
        """RVO/VO terms of every robot in ``state`` against every candidate, judging
        ``command`` (``(N, 2)`` m/s; None: ``state.command``, what the observation sees)."""
        return neighbour_terms(state.scene(params, command), params)

    def reset(self, key: Array, params: EnvParams) -> tuple[Observation, EnvState]:
        """Draw a layout from the scenario and return ``(observation, state)``."""
        layout = self.scenario(key)
        n = layout.start.shape[0]
        heading = geo.wrap_angle(layout.heading)
        # A robot placed on its goal (a parked robot of the scenario) has arrived.
        on_goal = geo.norm(layout.goal - layout.start) <= params.goal_tolerance
        state = EnvState(
            position=layout.start,
            heading=heading,
            velocity=jnp.zeros((n, 2)),
            command=jnp.zeros((n, 2)),
            goal=layout.goal,
            radius=layout.radius,
            active=layout.active,
            arrived=layout.active & on_goal,
            collided=jnp.zeros(n, bool),
            segment=layout.segment,
            segment_mask=layout.segment_mask,
            disc_position=layout.disc_position,
            disc_radius=layout.disc_radius,
            disc_mask=layout.disc_mask,
            step=jnp.zeros((), jnp.int32),
            start=layout.start,
            start_heading=heading,
            slot=layout.active,
            robot_step=jnp.zeros(n, jnp.int32),
        )
        return self.observe(state, params), state

    def step_env(
        self, key: Array, state: EnvState, action: Array, params: EnvParams
    ) -> tuple[Observation, EnvState, Array, Array, Array, dict[str, Array]]:
        """One control period without auto-reset.

        Args:
          key: unused (the dynamics are deterministic); kept for the gymnax signature.
          state: :class:`EnvState`.
          action: ``(N, 2)`` velocity increments (the policy's output, nominally in
            ``[-1, 1]``); ignored for robots that are not moving. A moving robot whose
            action has a NaN or infinite entry is an error with ``check_actions``;
            otherwise it is commanded zero velocity (it brakes and stands still) and its
            reward gets no bonus (:func:`~rvojax.reward.rvo_reward`'s
            ``valid_command``), so it is at most 0, never the free-space maximum.
          params: :class:`EnvParams`.

        Returns:
          ``(obs, state, reward (N,), terminated (N,), truncated (N,), info)``. ``info``
          holds ``(N,)`` ``arrived``/``collided`` (whole episode so far),
          ``arrived_now``/``collided_now`` (this step), ``hit_now`` (``(N,)`` int32, what
          each collision of this step hit: an index into :data:`HIT_KINDS`), ``acting``
          (the robots whose reward is a learning sample), ``speed`` (each robot's forward
          speed during this step, m/s; robots that stop this step end it with zero
          velocity), ``respawned`` (``(N,)``, the robots sent back to their start this
          step under ``params.respawn``), ``final_observation`` (the observation before
          the respawns, for bootstrapping the truncated robots) and scalars
          ``episode_done``, ``episode_success`` and ``episode_length``.
        """
        del key
        acting = state.moving
        finite = jnp.all(jnp.isfinite(action), axis=-1)
        if self.check_actions:
            bad = acting & ~finite
            checkify.check(
                ~jnp.any(bad),
                "NavigationEnv.step: moving robot {robot} got a non-finite action",
                robot=jnp.argmax(bad),
            )
        v_des = desired_velocity(
            state.position, state.goal, ~acting, params.desired_speed, params.goal_tolerance
        )
        command, judged = _command(state.velocity, action, acting & finite, params)
        # The reward judges the command against the cones of the pre-step state.
        terms = self.neighbour_terms(state, params, judged)
        min_collision_time = jnp.min(terms.collision_time, axis=1, initial=jnp.inf)

        moved, linear = _move(state, command, judged, acting, params)
        collided_now, arrived_now, hit_now = _events(state, moved, acting, params)
        # A robot that stops this step is a static obstacle from now on: zero velocity, so
        # its neighbours' next observation and reward see it with a VO apex at 0.
        stopped_now = arrived_now | collided_now
        new_state = moved.replace(
            velocity=jnp.where(stopped_now[:, None], 0.0, moved.velocity),
            arrived=state.arrived | arrived_now,
            collided=state.collided | collided_now,
            robot_step=jnp.where(state.active, state.robot_step + 1, 0),
        )
        reward = rvo_reward(
            judged, v_des, min_collision_time, arrived_now, collided_now, params.reward, finite
        )
        reward = jnp.where(acting, reward, 0.0)

        still_moving = new_state.moving
        episode_done, due = _episode_end(new_state, collided_now, params)
        terminated = arrived_now | collided_now
        # A robot whose own episode ran out while moving is cut off like one at the
        # episode's end: its return is bootstrapped from the observation before respawn.
        truncated = still_moving & (episode_done | due)
        success = jnp.all(new_state.arrived | ~new_state.slot) & ~jnp.any(new_state.collided)
        info = {
            "speed": jnp.where(acting, linear, 0.0),
            "arrived": new_state.arrived,
            "collided": new_state.collided,
            "arrived_now": arrived_now,
            "collided_now": collided_now,
            "hit_now": hit_now,
            "acting": acting,
            "episode_done": episode_done,
            "episode_success": episode_done & success,
            "episode_length": new_state.step,
            "respawned": due,
        }
        obs = self.observe(new_state, params)
        info["final_observation"] = obs
        if not _never_respawns(params):
            new_state = _respawn(new_state, due, params)
            obs = self.observe(new_state, params)
        return obs, new_state, reward, terminated, truncated, info

    def step(
        self, key: Array, state: EnvState, action: Array, params: EnvParams
    ) -> tuple[Observation, EnvState, Array, Array, Array, dict[str, Array]]:
        """:meth:`step_env`, then reset if the episode ended (auto-reset).

        ``info["final_observation"]`` is the observation before the reset, for
        bootstrapping truncated robots; the returned observation and state are the new
        episode's when ``info["episode_done"]``.
        """
        key_step, key_reset = jax.random.split(key)
        obs, new_state, reward, terminated, truncated, info = self.step_env(
            key_step, state, action, params
        )
        reset_obs, reset_state = self.reset(key_reset, params)
        done = info["episode_done"]
        next_state = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_state, new_state)
        next_obs = jax.tree.map(lambda r, s: jnp.where(done, r, s), reset_obs, obs)
        return next_obs, next_state, reward, terminated, truncated, info

    def step_batch(
        self, key: Array, state: EnvState, action: Array, params: EnvParams, resets: int = 0
    ) -> tuple[Observation, EnvState, Array, Array, Array, dict[str, Array]]:
        """:meth:`step` over a leading environment axis ``B``, optionally with shared
        ("optimistic") resets.

        ``resets = 0``: every environment draws its own reset (``vmap`` of :meth:`step`
        over ``jax.random.split(key, B)``), so every step pays B reset layouts and their
        observations although only the few environments whose episode ended use one.
        ``resets = R > 0``: R reset states are drawn per step for the whole batch and the
        environments whose episode ended take them in turn (the k-th of them, in env
        order, takes draw ``k mod R``). While at most R episodes end in one step, every
        new episode is an independent draw, exactly as with ``resets = 0`` (not the same
        draws: the keys differ); beyond that, episodes that end in the same step share a
        layout and initial headings. Episodes that started together reach the time limit
        together, so such waves do happen (BENCHMARKS.md section 1 counts them): R trades
        variety for the reset's cost.

        Args:
          key: one PRNG key for the whole batch.
          state, action: with a leading ``B`` axis (:meth:`step`'s shapes otherwise).
          params: :class:`EnvParams` shared by every environment, or per-environment
            ones (:func:`stack_params`: a leaf with a leading ``B`` axis holds each
            environment's value), which need ``resets = 0``.
          resets: reset draws per step (0: one per environment).

        Returns:
          :meth:`step`'s outputs with a leading ``B`` axis.
        """
        batch = state.step.shape[0]
        if resets <= 0:
            keys = jax.random.split(key, batch)
            return vmap_envs(self.step, params)(keys, state, action)
        if per_environment(params):
            raise ConfigError(
                "NavigationEnv.step_batch: per-environment params need resets = 0 (a shared "
                f"reset draw has no single environment's params), got resets = {resets}"
            )
        k_step, k_reset = jax.random.split(key)
        obs, new_state, reward, terminated, truncated, info = jax.vmap(
            self.step_env, in_axes=(0, 0, 0, None)
        )(jax.random.split(k_step, batch), state, action, params)
        count = min(resets, batch)
        reset_obs, reset_state = jax.vmap(self.reset, in_axes=(0, None))(
            jax.random.split(k_reset, count), params
        )
        done = info["episode_done"]
        draw = (jnp.cumsum(done) - 1) % count

        def pick(fresh: Array, kept: Array) -> Array:
            where = done.reshape(done.shape + (1,) * (kept.ndim - 1))
            return jnp.where(where, fresh[draw], kept)

        next_state = jax.tree.map(pick, reset_state, new_state)
        next_obs = jax.tree.map(pick, reset_obs, obs)
        return next_obs, next_state, reward, terminated, truncated, info


def _environment_axes(params: EnvParams) -> list[int | None]:
    """Per leaf of ``params``: 0 for a per-environment array (:func:`stack_params`),
    None for a value every environment shares."""
    return [0 if np.ndim(leaf) > 0 else None for leaf in jax.tree.leaves(params)]


def per_environment(params: EnvParams) -> bool:
    """Whether ``params`` holds per-environment values (:func:`stack_params`)."""
    return 0 in _environment_axes(params)


def vmap_envs(fn: Callable[..., Any], params: EnvParams) -> Callable[..., Any]:
    """``fn(*args, params)`` ``vmap``-ed over the leading environment axis of its
    positional ``args`` and of ``params``' per-environment leaves (:func:`stack_params`).
    Shared leaves pass through unchanged, so a Python-bool rule stays a trace-time
    constant: for ordinary ``params`` this is ``jax.vmap(fn, in_axes=(0, ..., None))``."""
    leaves, treedef = jax.tree.flatten(params)
    axes = _environment_axes(params)

    def call(*args: Any) -> Any:
        def one(*inputs: Any) -> Any:
            return fn(*inputs[:-1], jax.tree.unflatten(treedef, inputs[-1]))

        return jax.vmap(one, in_axes=(0,) * len(args) + (axes,))(*args, leaves)

    return call


def stack_params(params: list[EnvParams] | tuple[EnvParams, ...]) -> EnvParams:
    """One :class:`EnvParams` for a batch of environments, environment ``b`` simulated
    with ``params[b]``: each field on which they differ becomes a ``(B,)`` array (float32,
    int32 or bool), every other field keeps the shared value, so a batch of equal
    parameters is ``params[0]`` again and compiles exactly as before. For
    :meth:`NavigationEnv.step_batch` (with ``resets = 0``) and :func:`vmap_envs` (e.g.
    ``vmap_envs(env.reset, params)(keys)``).

    Raises:
      ConfigError: ``params`` is empty or holds something other than scalar parameters.
    """
    params = tuple(params)
    if not params or not all(isinstance(p, EnvParams) for p in params):
        raise ConfigError("stack_params needs a non-empty sequence of EnvParams")

    def leaf(*values: Any) -> Any:
        if any(np.ndim(v) for v in values):
            raise ConfigError("stack_params: the EnvParams must hold scalars, not arrays")
        if all(v == values[0] for v in values):
            return values[0]
        if all(isinstance(v, (bool, np.bool_)) for v in values):
            return np.asarray(values, np.bool_)
        if all(isinstance(v, (int, np.integer)) for v in values):
            return np.asarray(values, np.int32)
        return np.asarray(values, np.float32)

    return jax.tree.map(leaf, *params)


# The simulator rules a policy is measured under: rvojax's own (``physical``) or those of
# the simulator the paper was measured in (``authors``, :meth:`EnvParams.authors`).
CONDITIONS = ("physical", "authors")


def condition_params(conditions: str, params: EnvParams) -> EnvParams:
    """The environment parameters of ``conditions`` for a policy measured physically
    with ``params``: ``params`` itself, or :meth:`EnvParams.authors` with its step limit
    and its policy fields but the action scale (the authors' test scripts' ``mu``).

    Raises:
      ConfigError: ``conditions`` is not one of :data:`CONDITIONS`.
    """
    check_choice("condition_params", "conditions", conditions, CONDITIONS)
    if conditions == "physical":
        return params
    own = {k: v for k, v in params.policy_fields().items() if k != "action_scale"}
    return EnvParams.authors(max_steps=params.max_steps, **own)


def conditions_batch(params: EnvParams, num_envs: int, authors_envs: int) -> EnvParams:
    """Per-environment parameters of ``num_envs`` environments: ``params`` for the first
    ``num_envs - authors_envs`` and :meth:`EnvParams.under_authors_rules` of it for the
    last ``authors_envs`` (:func:`stack_params`; ``params`` itself when 0), so one batch
    trains under both the physical and the authors'-simulator dynamics."""
    check_range("conditions_batch", "num_envs", num_envs, 1, 10**7, integer=True)
    check_range("conditions_batch", "authors_envs", authors_envs, 0, num_envs, integer=True)
    if authors_envs == 0:
        return params
    authors = params.under_authors_rules()
    return stack_params([params] * (num_envs - authors_envs) + [authors] * authors_envs)
