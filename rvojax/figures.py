"""Figures drawn from live simulator state: what the network sees and how it is rewarded.

:mod:`rvojax.rendering` draws plain arrays and imports nothing of rvojax; this module
pulls those arrays out of a real :class:`~rvojax.env.EnvState` through the simulator's own
kernels (:func:`~rvojax.observation.build_observation`,
:func:`~rvojax.observation.neighbour_terms`, :func:`~rvojax.reward.rvo_reward`,
:func:`~rvojax.rollout.run_from_states`), so a figure shows exactly what the policy
receives and is rewarded with, never a re-derivation::

    from rvojax import EnvParams, figures, rendering
    params = EnvParams.evaluation()
    state = figures.scene_state([[0, 0], [2, 0.3]], [[4, 0], [-2, 0]],
                                velocity=[[1.0, 0], [-0.8, 0]])
    figures.plot_cones(state, params, ego=0, path="cones.png")
    figures.plot_reward_landscape(state, params, ego=0, path="reward.png")
    trajectory, states = figures.record_episode(env, params, controller, jax.random.key(0))
    rendering.animate_episode(trajectory, "episode.gif")

Units: m, s, m/s, rad.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax import rendering
from rvojax.controller import Controller
from rvojax.env import EnvParams, EnvState, NavigationEnv
from rvojax.observation import (
    NeighbourTerms,
    Observation,
    Scene,
    build_observation,
    danger_rank,
    desired_velocity,
    neighbour_terms,
)
from rvojax.reward import rvo_reward
from rvojax.rollout import reset_episodes, run_from_states, trajectory_record
from rvojax.scenarios import LayoutScenario

Array = jax.Array

# A figure runs each program once, on one scene: compiling is the cost, not running, so
# XLA's backend optimisations (seconds of compile on a small CPU) are skipped.
_COMPILE_ONCE = {"xla_backend_optimization_level": 0}


def scene_state(
    start: Any,
    goal: Any,
    *,
    velocity: Any = None,
    heading: Any = None,
    command: Any = None,
    radius: Any = 0.2,
    arrived: Any = None,
    segments: Any = None,
    discs: Any = None,
) -> EnvState:
    """A hand-made :class:`EnvState` of ``N`` robots (all active, none collided, step 0):
    the layout of a :class:`~rvojax.scenarios.LayoutScenario`, in motion.

    Args:
      start, goal: ``(N, 2)`` positions and goals (m).
      velocity: ``(N, 2)`` actual velocities (m/s); default zero.
      heading: ``(N,)`` headings (rad); default the velocity's direction (the simulator's
        velocity is always ``|v| (cos theta, sin theta)``), or toward the goal at rest.
      command: ``(N, 2)`` the last commanded velocities, what the observation's cones and
        collision times judge (m/s); default ``velocity``.
      radius: body radii, scalar or ``(N,)`` (m).
      arrived: ``(N,)`` bool robots that have arrived (seen as static, VO apex).
      segments: ``(S, 2, 2)`` walls (m); discs: ``(M, 3)`` static discs ``[x, y, r]`` (m).
    """
    start = np.asarray(start, np.float32).reshape(-1, 2)
    goal = np.asarray(goal, np.float32).reshape(-1, 2)
    n = start.shape[0]
    velocity = np.zeros((n, 2), np.float32) if velocity is None else np.asarray(velocity)
    velocity = np.asarray(velocity, np.float32).reshape(n, 2)
    if heading is None:
        to_goal = goal - start
        moving = np.hypot(*velocity.T) > 1e-6
        direction = np.where(moving[:, None], velocity, to_goal)
        heading = np.arctan2(direction[:, 1], direction[:, 0])
    # LayoutScenario validates the layout (shapes, finite, no overlapping starts); the
    # state is then assembled as NavigationEnv.reset does, from numpy arrays: an eager
    # reset would compile dozens of tiny programs (seconds) for one picture.
    layout = LayoutScenario(start, goal, radius, np.asarray(heading, np.float32), segments, discs)
    command = velocity if command is None else np.asarray(command, np.float32).reshape(n, 2)
    stopped = np.zeros(n, bool) if arrived is None else np.asarray(arrived, bool).reshape(n)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    m, s = layout.num_discs, layout.num_segments
    wrapped = f32(np.angle(np.exp(1j * layout.heading)))  # to (-pi, pi]
    return EnvState(
        position=f32(layout.start),
        heading=wrapped,
        velocity=f32(np.where(stopped[:, None], 0.0, velocity)),
        command=f32(command),
        goal=f32(layout.goal),
        radius=f32(layout.radius),
        active=jnp.ones(n, bool),
        arrived=jnp.asarray(stopped),
        collided=jnp.zeros(n, bool),
        segment=f32(layout.segments),
        segment_mask=jnp.ones(s, bool),
        disc_position=f32(layout.discs[:, :2]),
        disc_radius=f32(layout.discs[:, 2]),
        disc_mask=jnp.ones(m, bool),
        step=jnp.zeros((), jnp.int32),
        start=f32(layout.start),
        start_heading=wrapped,
        slot=jnp.ones(n, bool),
        robot_step=jnp.zeros(n, jnp.int32),
    )


def _candidate_source(state: EnvState, c: int) -> tuple[str, int, str]:
    """``(kind, index among the unmasked, label)`` of candidate column ``c`` of
    :class:`NeighbourTerms` (robots, then discs, then segments)."""
    n, m = state.position.shape[0], state.disc_position.shape[0]
    if c < n:
        return "robot", c, f"R{c}"
    kind, column, mask = (
        ("disc", c - n, state.disc_mask)
        if c < n + m
        else ("segment", c - n - m, state.segment_mask)
    )
    index = int(np.sum(np.asarray(mask)[:column]))  # masked entries are not drawn
    return kind, index, f"{'D' if kind == 'disc' else 'W'}{index}"


def _candidate_shape(state: EnvState, c: int) -> tuple[np.ndarray, float]:
    """Centre (m) and radius (m) of candidate ``c`` (a segment: its midpoint, 0)."""
    n, m = state.position.shape[0], state.disc_position.shape[0]
    if c < n:
        return np.asarray(state.position[c]), float(state.radius[c])
    if c < n + m:
        return np.asarray(state.disc_position[c - n]), float(state.disc_radius[c - n])
    return np.asarray(state.segment[c - n - m]).mean(0), 0.0


@functools.partial(jax.jit, static_argnames="kappa", compiler_options=_COMPILE_ONCE)
def _observe(
    scene: Scene, params: EnvParams, kappa: int
) -> tuple[NeighbourTerms, Observation, Array]:
    """The simulator's observation kernels in one compiled program (eagerly, each of
    their dozens of operations would compile on its own: seconds)."""
    terms = neighbour_terms(scene, params)
    return terms, build_observation(scene, params, kappa=kappa), danger_rank(terms)


def _slot_sources(terms: NeighbourTerms, rank: Array, ego: int, kappa: int) -> np.ndarray:
    """``(K,)`` candidate column feeding each observation slot (-1: empty), from the
    simulator's own ranking (:func:`~rvojax.observation.danger_rank`; slot ``kappa - 1 -
    rank`` as in :func:`~rvojax.observation.select_neighbours`)."""
    rank = np.asarray(rank)[ego]
    valid = np.asarray(terms.valid)[ego]
    source = np.full(kappa, -1)
    for c in np.flatnonzero(valid & (rank < kappa)):
        source[kappa - 1 - rank[c]] = c
    return source


def cone_data(state: EnvState, params: EnvParams, ego: int = 0, kappa: int = 5) -> dict[str, Any]:
    """The arrays :func:`rvojax.rendering.plot_rvo_cones` draws, read from the observation
    of ``state`` (the command judged is ``state.command``, as in the observation).

    Returns a dict: ``neighbours (K, 8)`` and ``mask (K,)`` (the ego's rows of
    :func:`~rvojax.observation.build_observation`), ``proprio (6,)``, ``velocity``,
    ``desired`` and ``command`` ``(2,)`` (m/s), ``collision_time (K,)`` ``t_e`` (s, inf:
    none) from :func:`~rvojax.observation.neighbour_terms`, and per slot ``source`` (the
    candidate column of :class:`~rvojax.observation.NeighbourTerms`, -1: empty),
    ``source_kind``, ``source_index``, ``label``, ``neighbour_position (K, 2)`` (m),
    ``neighbour_radius (K,)`` (m); the scene: ``position``, ``radius``, ``present``,
    ``robot_velocity``, ``goal`` (the ego's), ``segments``, ``discs``; constants
    ``ego_radius`` (``R_c``), ``sensing_range``, ``max_speed``; ``in_range``, the number
    of valid candidates.
    """
    scene = state.scene(params)
    terms, obs, rank = _observe(scene, params, kappa)
    source = _slot_sources(terms, rank, ego, kappa)
    kinds, index, labels, centre, size = [], [], [], np.zeros((kappa, 2)), np.zeros(kappa)
    for k, c in enumerate(source):
        kind, i, label = _candidate_source(state, int(c)) if c >= 0 else ("", -1, "")
        kinds.append(kind)
        index.append(i)
        labels.append(label)
        if c >= 0:
            centre[k], size[k] = _candidate_shape(state, int(c))
    proprio = np.asarray(obs.proprio[ego])
    time = np.asarray(terms.collision_time)[ego]
    return {
        "ego": ego,
        "neighbours": np.asarray(obs.neighbours[ego]),
        "mask": np.asarray(obs.neighbour_mask[ego]),
        "proprio": proprio,
        "velocity": proprio[0:2],
        "desired": proprio[2:4],
        "command": np.asarray(scene.command[ego]),
        "collision_time": np.where(source >= 0, time[np.maximum(source, 0)], np.inf),
        "source": source,
        "source_kind": np.array(kinds),
        "source_index": np.array(index),
        "label": np.array(labels),
        "neighbour_position": centre,
        "neighbour_radius": size,
        "position": np.asarray(state.position),
        "radius": np.asarray(state.radius),
        "present": np.asarray(scene.present),
        "robot_velocity": np.asarray(state.velocity),
        "goal": np.asarray(state.goal[ego]),
        **state.static_obstacles(),
        "ego_radius": float(proprio[5]),
        "sensing_range": float(params.sensing_range),
        "max_speed": float(params.max_speed),
        "in_range": int(np.sum(np.asarray(terms.valid)[ego])),
    }


def plot_cones(
    state: EnvState,
    params: EnvParams,
    ego: int = 0,
    kappa: int = 5,
    path: str | Path | None = None,
    dpi: int = 120,
) -> Any:
    """:func:`rvojax.rendering.plot_rvo_cones` of :func:`cone_data` (figure or path)."""
    return rendering.plot_rvo_cones(cone_data(state, params, ego, kappa), path, dpi=dpi)


@functools.partial(jax.jit, compiler_options=_COMPILE_ONCE)
def _reward_grid(
    state: EnvState, params: EnvParams, ego: Array, commands: Array
) -> tuple[Array, Array, Array, NeighbourTerms]:
    """``(G,)`` reward and ``(G,)`` smallest collision time ``xi`` (s) of robot ``ego``
    for each of the ``(G, 2)`` candidate commands (m/s), exactly as
    :meth:`NavigationEnv.step_env` rewards a command: against the cones of ``state``
    (before the step), with no arrival or collision event. Also the ego's ``(2,)``
    desired velocity and the terms of ``state`` (whose cones do not depend on the
    command), so one compiled program serves the whole figure."""
    v_des = desired_velocity(
        state.position, state.goal, ~state.moving, params.desired_speed, params.goal_tolerance
    )[ego]

    def one(command: Array) -> tuple[Array, Array]:
        # Only the ego's row of the terms depends on the ego's command.
        terms = neighbour_terms(state.scene(params, state.command.at[ego].set(command)), params)
        xi = jnp.min(terms.collision_time[ego], initial=jnp.inf)
        no = jnp.zeros((), bool)
        return rvo_reward(command, v_des, xi, no, no, params.reward), xi

    reward, xi = jax.vmap(one)(commands)
    return reward, xi, v_des, neighbour_terms(state.scene(params), params)


def reward_landscape(
    state: EnvState, params: EnvParams, ego: int = 0, resolution: int = 121
) -> dict[str, Any]:
    """The RVO reward of robot ``ego`` over a grid of commanded velocities.

    The grid spans the velocity box ``[-max_velocity_component, +max_velocity_component]``
    per axis; commands faster than ``max_speed`` are marked unreachable (the simulator
    clips them before rewarding).

    Returns a dict: ``vx (G,)``, ``vy (G,)`` (m/s), ``reward (G, G)`` (indexed
    ``[vy, vx]``), ``min_time (G, G)`` ``xi`` (s, inf: no cone holds the command),
    ``reachable (G, G)`` bool; the cones the reward judges, those of every neighbour in
    range (not only the ``K`` observed): ``apex``, ``left``, ``right`` ``(V, 2)`` and
    ``source``, ``label`` ``(V,)`` (candidate columns and names); the ego's
    ``velocity``, ``desired`` (m/s), ``action_scale`` ``mu`` (this step's commands are
    ``v + mu a``, ``|a_i| <= 1`` for the policy's mean),
    ``max_speed`` and ``reward_params`` (the :class:`~rvojax.reward.RewardParams` as a
    dict).
    """
    limit = float(params.max_velocity_component)
    axis = np.linspace(-limit, limit, resolution, dtype=np.float32)
    vx, vy = np.meshgrid(axis, axis)
    commands = jnp.asarray(np.stack([vx.ravel(), vy.ravel()], -1))
    reward, xi, v_des, terms = _reward_grid(state, params, jnp.asarray(ego), commands)
    valid = np.flatnonzero(np.asarray(terms.valid)[ego])
    features = np.asarray(terms.features)[ego, valid]
    return {
        "ego": ego,
        "vx": axis,
        "vy": axis,
        "reward": np.asarray(reward).reshape(resolution, resolution),
        "min_time": np.asarray(xi).reshape(resolution, resolution),
        "reachable": np.hypot(vx, vy) <= float(params.max_speed),
        "apex": features[:, 0:2],
        "left": features[:, 2:4],
        "right": features[:, 4:6],
        "source": valid,
        "label": np.array([_candidate_source(state, int(c))[2] for c in valid]),
        "velocity": np.asarray(state.velocity[ego]),
        "desired": np.asarray(v_des),
        "action_scale": float(params.action_scale),
        "max_speed": float(params.max_speed),
        "reward_params": {
            f: float(getattr(params.reward, f)) for f in params.reward.__dataclass_fields__
        },
    }


def plot_reward_landscape(
    state: EnvState,
    params: EnvParams,
    ego: int = 0,
    resolution: int = 121,
    path: str | Path | None = None,
    dpi: int = 120,
) -> Any:
    """:func:`rvojax.rendering.plot_reward_landscape` of :func:`reward_landscape`."""
    data = reward_landscape(state, params, ego, resolution)
    return rendering.plot_reward_landscape(data, path, dpi=dpi)


def record_episode(
    env: NavigationEnv, params: EnvParams, controller: Controller, key: Array
) -> tuple[dict[str, np.ndarray], EnvState]:
    """One episode of ``controller``, recorded step by step by the batched runner
    (:func:`~rvojax.rollout.run_from_states` with a snapshot every step).

    Args:
      env, params: the environment and its parameters (``max_steps`` bounds the episode).
      controller: ``controller(key, obs, state, params) -> (N, 2)`` action.
      key: the episode's PRNG key (reset and controller noise, as for
        :func:`~rvojax.rollout.run_episodes` with ``keys = key[None]``).

    Returns:
      ``(trajectory, states)``: ``trajectory`` is the evaluation's trajectory record
      (``positions (T + 1, N, 2)``, ``goal``, ``radius``, ``active``, ``segments``,
      ``arrived``, ``collided``, ``arrival_step``, ``success``, ``length``; what
      :func:`rvojax.rendering.plot_trajectories` and
      :func:`rvojax.rendering.animate_episode` draw) plus ``heading (T + 1, N)``,
      ``collision_step (N,)`` (0: never), ``discs (M, 3)`` and ``dt``; ``states`` is the
      :class:`EnvState` after each step (numpy leaves), leading axis ``T + 1`` (row 0 the
      reset), for
      :func:`cone_data` and :func:`reward_landscape` of any moment (:func:`state_at`).
    """

    @functools.partial(jax.jit, compiler_options=_COMPILE_ONCE)
    def run(key: Array) -> tuple[Any, Array, Any]:
        obs, state, act_keys = reset_episodes(env, params, key[None])
        return run_from_states(
            env, params, controller, obs, state, act_keys, record_positions=True, snapshot_every=1
        )

    stats, positions, snapshots = jax.device_get(run(key))
    length = int(stats.length[0])
    # numpy leaves: picking a step (state_at) then costs no compiled indexing program.
    states = jax.tree.map(lambda x: np.asarray(x[: length + 1]), snapshots.state)
    collided = np.asarray(states.collided)
    trajectory = trajectory_record(state_at(states, 0), positions[0], stats)
    trajectory.update(
        heading=np.asarray(states.heading),
        collision_step=np.where(collided.any(0), np.argmax(collided, axis=0), 0),
        dt=float(params.dt),
    )
    return trajectory, states


def state_at(states: EnvState, step: int) -> EnvState:
    """The :class:`EnvState` at ``step`` of :func:`record_episode`'s ``states``."""
    return jax.tree.map(lambda x: x[step], states)
