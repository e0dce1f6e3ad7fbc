"""What the failed episodes of the paper's protocol ran into.

Replays one protocol setting (same episodes, seeds and chunking as ``eval.py``), finds the first
body contact of every episode that ended in a collision, and prints one JSON object:
the success rate, how many first contacts involved a robot that had already arrived
(a parked robot, a static obstacle at its goal), the step and the distance from the
scene centre of the contacts, the two robots' speeds at contact, and what the moving
robot saw of the robot it hit in its last observation before the contact: whether that
robot was among its ``kappa`` fed neighbours, ranked most dangerous, and whether the
velocity it had commanded lay inside that robot's cone (``r_e > 0``). For the episodes
that ran out of time it classifies every robot still short of its goal by its last 100
steps: *dithering* (it turned but moved less than 5 cm: a mean policy flipping its
command between two directions on alternate steps while it turns in place; it *flips on
r_e* when the neighbours its ``r_e`` flags alternate with the same period, the previous
command that ``r_e`` judges going into a cone and out of it), *standing* (neither moved
nor turned) or *moving*, and counts those with a parked robot within
1.2 m ahead toward the goal (within 45 degrees), the stalled ones (dithering or standing)
with two or more parked robots within 1.2 m, their median distance to the nearest
parked robot, how many of them had their goal walled off (every way to it near the
scene, not round the outside of a corridor, passes closer to a parked robot, a static
disc or a wall than the robot's cone radius ``R_c`` allows, or than its body does: the
protocol counts only body contact) and the mean
reward per step over that window of the stalled and of the moving ones.

    python benchmarks/failure_analysis.py                          # default, circle, 20 robots
    python benchmarks/failure_analysis.py --policy orca --scenario random --robots 14
    python benchmarks/failure_analysis.py --policy refined --scenario corridor --robots 10
    python benchmarks/failure_analysis.py --scenario random --conditions authors
    python benchmarks/failure_analysis.py --safety-margin 0.3      # an evaluation probe
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from rvojax.env import NavigationEnv
from rvojax.evaluation import build_scenario, episode_keys, resolve_policy
from rvojax.observation import danger_rank
from rvojax.rollout import reset_episodes, run_from_states


def first_contacts(
    positions: np.ndarray,
    collided: np.ndarray,
    arrival_step: np.ndarray,
    dt: float,
    contact: float,
    rank: np.ndarray,
    inverse_time: np.ndarray,
    kappa: int,
) -> list[dict[str, float]]:
    """The first robot-robot contact of every episode with a collision.

    Args:
      positions: ``(E, T + 1, N, 2)`` positions (m), row ``t`` after ``t`` steps.
      collided: ``(E, N)`` per-robot collision flags.
      arrival_step: ``(E, N)`` arrival step (0: never arrived).
      dt: step length (s).
      contact: centre distance counted as a collision (m).
      rank, inverse_time: ``(T, E, N, N)`` each ego's :func:`danger_rank` of every other
        robot and its ``r_e`` toward it, in the observation after ``t`` steps.
      kappa: neighbour slots fed to the policy.
    """
    events = []
    n = positions.shape[2]
    for e in np.flatnonzero(collided.any(axis=1)):
        p = positions[e]
        distance = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1) + np.eye(n) * 1e9
        contacts = np.argwhere(distance <= contact)
        if len(contacts) == 0:  # a wall, not a robot
            continue
        t, i, j = contacts[0]
        parked = [0 < arrival_step[e, k] <= t for k in (i, j)]
        if parked[0] and not parked[1]:
            i, j = j, i  # i is the robot that moved into the contact
        speed = [float(np.linalg.norm(p[t, k] - p[t - 1, k]) / dt) for k in (i, j)]
        events.append(
            dict(
                step=int(t),
                radius=float(np.linalg.norm(p[t, i])),
                with_parked=bool(any(parked)),
                faster=max(speed),
                slower=min(speed),
                partner_fed=bool(rank[t - 1, e, i, j] < kappa),
                partner_first=bool(rank[t - 1, e, i, j] == 0),
                command_in_cone=bool(inverse_time[t - 1, e, i, j] > 0),
            )
        )
    return events


# Cell size of the free-space grid of :func:`walled_off` (m).
GRID_M = 0.02


def walled_off(
    start: np.ndarray,
    goal: np.ndarray,
    parked: np.ndarray,
    discs: np.ndarray,
    segments: np.ndarray,
    clearances: tuple[float, ...],
    body: float = 0.2,
) -> tuple[bool | None, ...]:
    """For each clearance, whether every way from ``start`` to ``goal`` passes within it
    of a parked robot's body, a static disc or a wall: the free space around them, a
    grid of :data:`GRID_M`, holds the two points in different connected parts. The grid
    covers the box of the two points and the parked robots grown by 1.5 m, so a detour
    out of a corridor's end and round the outside of its walls does not count as a way.

    Args:
      start, goal: ``(2,)`` the robot's position and goal (m).
      parked: ``(P, 2)`` centres of the parked robots (bodies of radius ``body``).
      discs: ``(M, 3)`` static discs ``[x, y, radius]``.
      segments: ``(S, 2, 2)`` walls.
      clearances: the robot's own radii to test (m): ``R_c`` for its cones, the body
        radius for true contact.

    Returns:
      One entry per clearance: True or False; None when ``start`` itself lies inside
      that clearance (no way out without it).
    """
    points = np.concatenate([start[None], goal[None], parked.reshape(-1, 2)])
    lo, hi = points.min(axis=0) - 1.5, points.max(axis=0) + 1.5
    xs = np.arange(lo[0], hi[0], GRID_M)
    ys = np.arange(lo[1], hi[1], GRID_M)
    cells = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)  # (X, Y, 2)
    # Each cell's distance to the nearest obstacle surface (m).
    gap = np.full(cells.shape[:2], np.inf)
    for centre, radius in [*((c, body) for c in parked), *((d[:2], d[2]) for d in discs)]:
        gap = np.minimum(gap, np.linalg.norm(cells - centre, axis=-1) - radius)
    for a, b in segments:
        ab = b - a
        t = np.clip(((cells - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        gap = np.minimum(gap, np.linalg.norm(cells - (a + t[..., None] * ab), axis=-1))
    cell = lambda p: tuple(np.round((p - lo) / GRID_M).astype(int))
    answers = []
    for clearance in clearances:
        labels, _ = ndimage.label(gap >= clearance)
        here, there = labels[cell(start)], labels[cell(goal)]
        answers.append(None if here == 0 else bool(here != there))
    return tuple(answers)


# "Near" a robot: within this distance of its centre (m).
NEAR_M = 1.2


def stalled_robots(
    positions: np.ndarray,
    heading: np.ndarray,
    goal: np.ndarray,
    timed_out: np.ndarray,
    arrival_step: np.ndarray,
    reward: np.ndarray,
    obstacles: list[tuple[np.ndarray, np.ndarray]] | None = None,
    cone_radius: float = 0.4,
    window: int = 100,
    inverse_time: np.ndarray | None = None,
) -> dict[str, int | float | None]:
    """How the robots short of their goals at a timeout spent the last ``window`` steps.

    Args:
      positions: ``(E, T + 1, N, 2)`` positions (m), row ``t`` after ``t`` steps.
      heading: ``(T, E, N)`` heading before step ``t`` (rad).
      goal: ``(E, N, 2)`` goals (m).
      timed_out: ``(E,)`` episodes that hit the step limit without a collision.
      arrival_step: ``(E, N)`` arrival step (0: never arrived).
      reward: ``(T, E, N)`` reward of step ``t``.
      obstacles: per episode ``(discs (M, 3), segments (S, 2, 2))``, its static discs
        ``[x, y, radius]`` and walls, or None (none).
      cone_radius: the robot's ``R_c`` (body + safety margin) in its observation (m).
      inverse_time: ``(T, E, N, N)`` the ``r_e`` each robot observed of every other
        before step ``t``, or None. A dithering robot *flips on r_e* when on most steps
        of the window the robots its ``r_e`` flags (``> 0``) differ from the step
        before and equal those two steps before: its previous command, which ``r_e``
        judges, alternates into a cone and out of it.
    """
    short = timed_out[:, None] & (arrival_step == 0)  # (E, N)
    final = positions[:, -1]  # (E, N, 2)
    moved = np.linalg.norm(final - positions[:, -1 - window], axis=-1) >= 0.05
    turned = np.ptp(np.unwrap(heading[-window:], axis=0), axis=0) > 1e-3
    # Parked robots within 1.2 m and 45 degrees of the line to each robot's goal.
    rel = final[:, None] - final[:, :, None]  # (E, N, N, 2): robot j seen from robot i
    dist = np.linalg.norm(rel, axis=-1)
    to_goal = goal - final
    along = np.einsum("eijk,eik->eij", rel, to_goal)
    cos = along / np.maximum(dist * np.linalg.norm(to_goal, axis=-1)[..., None], 1e-9)
    parked = (arrival_step > 0)[:, None, :]
    parked_near = parked & (dist < NEAR_M)
    ahead = np.any(parked_near & (cos > 0.7), axis=-1)
    # The protocol's cones grow each parked robot by the ego's 0.2 m margin (0.6 m from
    # its centre): between two parked robots less than 1.2 m apart no way through is
    # cone-free, though the bodies alone leave room from 0.8 m.
    beside_two = np.sum(parked_near, axis=-1) >= 2
    nearest = np.where(parked, dist, np.inf).min(axis=-1)
    per_step = reward[-window:].mean(axis=0)  # (E, N)
    stalled = short & ~moved

    walled = np.zeros(2, int)  # by the cones, by the bodies
    for e, i in np.argwhere(stalled):
        discs, segments = (
            (np.zeros((0, 3)), np.zeros((0, 2, 2))) if obstacles is None else obstacles[e]
        )
        parked_here = final[e][arrival_step[e] > 0]
        answers = walled_off(
            final[e, i], goal[e, i], parked_here, discs, segments, (cone_radius, 0.2)
        )
        walled += [answer is True for answer in answers]

    def over(values: np.ndarray, mask: np.ndarray, stat, digits: int) -> float | None:
        return round(float(stat(values[mask])), digits) if np.any(mask) else None

    flips = None
    if inverse_time is not None:
        flagged = inverse_time[-window:] > 0  # (W, E, N, N)
        changed = np.any(flagged[1:-1] != flagged[:-2], axis=-1)
        back = np.all(flagged[2:] == flagged[:-2], axis=-1)
        flips = int(np.sum(stalled & turned & (np.mean(changed & back, axis=0) > 0.5)))

    return dict(
        dithering=int(np.sum(stalled & turned)),
        dithering_flipping_on_r_e=flips,
        standing=int(np.sum(stalled & ~turned)),
        moving=int(np.sum(short & moved)),
        parked_robot_ahead=int(np.sum(short & ahead)),
        stalled_beside_two_parked=int(np.sum(stalled & beside_two)),
        stalled_median_nearest_parked_m=over(nearest, stalled, np.median, 2),
        stalled_walled_off_by_cones=int(walled[0]),
        stalled_walled_off_by_bodies=int(walled[1]),
        stalled_reward_per_step=over(per_step, stalled, np.mean, 3),
        moving_reward_per_step=over(per_step, short & moved, np.mean, 3),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="default", help="as eval.py --policy (one name)")
    parser.add_argument(
        "--scenario", default="circle", help="circle, random, corridor or obstacles"
    )
    parser.add_argument("--robots", type=int, default=20, help="robots per episode")
    parser.add_argument("--episodes", type=int, default=100, help="episodes (protocol: 100)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (eval.py's --seed)")
    parser.add_argument(
        "--conditions",
        default="physical",
        choices=("physical", "authors"),
        help="simulator conditions, as eval.py --conditions (authors: also the 9 m random square)",
    )
    parser.add_argument(
        "--safety-margin", type=float, default=None, help="override R_c - body (m); a probe"
    )
    args = parser.parse_args()

    policy = resolve_policy(args.policy).under(args.conditions)
    params = policy.env_params
    if args.safety_margin is not None:
        params = params.replace(safety_margin=args.safety_margin)
    scenario = build_scenario(args.scenario, args.robots, args.conditions)
    env = NavigationEnv(scenario, policy.kappa)
    controller = policy.make_controller(policy.params)
    keys = episode_keys(args.seed, args.scenario, args.robots, args.episodes)

    def run(keys):
        obs, state, act_keys = reset_episodes(env, params, keys)
        return run_from_states(
            env, params, controller, obs, state, act_keys, True, chunk_size=policy.chunk_size
        )

    def observed(keys):
        """Replays the same episodes (fixed length, no early exit) recording what each
        robot's observation said about every other robot."""
        n = args.robots
        obs, state, act_keys = reset_episodes(env, params, keys)

        def seen(state):
            terms = env.neighbour_terms(state, params)
            rank = jnp.where(terms.valid, danger_rank(terms), terms.valid.shape[-1])
            return rank[:, :n].astype(jnp.int16), terms.features[:, :n, 7], state.heading

        def one_step(carry, t):
            obs, state = carry
            step_keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(act_keys)
            action = jax.vmap(controller, in_axes=(0, 0, 0, None))(step_keys, obs, state, params)
            obs, new_state, reward, *_ = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))(
                step_keys, state, action, params
            )
            return (obs, new_state), (*jax.vmap(seen)(state), reward)

        _, out = jax.lax.scan(one_step, (obs, state), jnp.arange(params.max_steps))
        return out, state

    stats, positions = jax.device_get(jax.jit(run)(keys))
    (rank, inverse_time, heading, reward), start = jax.device_get(jax.jit(observed)(keys))
    discs = np.concatenate([start.disc_position, start.disc_radius[..., None]], axis=-1)
    obstacles = [
        (discs[e][start.disc_mask[e]], start.segment[e][start.segment_mask[e]])
        for e in range(len(discs))
    ]
    contact = 2 * scenario.body_radius + params.collision_margin
    events = first_contacts(
        np.asarray(positions),
        np.asarray(stats.collided),
        np.asarray(stats.arrival_step),
        params.dt,
        contact,
        np.asarray(rank),
        np.asarray(inverse_time),
        policy.kappa,
    )
    timed_out = np.asarray(~stats.success & ~stats.collision)
    stalled = stalled_robots(
        np.asarray(positions),
        np.asarray(heading),
        np.asarray(start.goal),
        timed_out,
        np.asarray(stats.arrival_step),
        np.asarray(reward),
        obstacles,
        scenario.body_radius + params.safety_margin,
        inverse_time=np.asarray(inverse_time),
    )
    median = lambda key: float(np.median([e[key] for e in events])) if events else None
    print(
        json.dumps(
            dict(
                policy=args.policy,
                scenario=args.scenario,
                conditions=args.conditions,
                robots=args.robots,
                episodes=args.episodes,
                safety_margin=params.safety_margin,
                success_rate=float(np.mean(stats.success)),
                collision_episodes=int(np.sum(stats.collision)),
                robot_contacts=len(events),
                with_parked_robot=sum(e["with_parked"] for e in events),
                median_step=median("step"),
                median_radius_m=median("radius"),
                median_faster_speed=median("faster"),
                median_slower_speed=median("slower"),
                partner_fed=sum(e["partner_fed"] for e in events),
                partner_ranked_first=sum(e["partner_first"] for e in events),
                command_in_partner_cone=sum(e["command_in_cone"] for e in events),
                timeout_episodes=int(np.sum(timed_out)),
                robots_short_at_timeout=stalled,
            )
        )
    )


if __name__ == "__main__":
    main()
