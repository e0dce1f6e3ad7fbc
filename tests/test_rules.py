"""The authors'-simulator rules (``EnvParams.authors()``) against a plain-Python
re-statement of what the authors' simulator computes, and each rule on a hand-made scene.

The reference below restates, in float64 Python, the computations of the simulator the
paper's Table III was measured in (hanruihua/intelligent-robot-simulator tag v2.5, driven
by hanruihua/rl_rvo_nav): each function names the file and function it follows. rvojax
runs in float32, so a value the authors round to 0.01 can land on the other side of a
rounding boundary; the comparisons allow such rare flips and bound everything else
tightly.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import EnvParams, NavigationEnv, rules
from rvojax import kinematics as kin
from rvojax.env import EnvState
from rvojax.scenarios import CircleScenario

AUTHORS = EnvParams.authors()
PHYSICAL = EnvParams.evaluation(action_scale=1.0)
N, KAPPA = 6, 5


# --------------------------------------------------------------------- reference
def _wrap(angle: float) -> float:
    """``ir_sim/world/kinematics/motion_model.py``, ``wraptopi`` (one wrap)."""
    if angle > math.pi:
        return angle - 2 * math.pi
    if angle < -math.pi:
        return angle + 2 * math.pi
    return angle


def ref_omni2diff(command, heading, v_max=1.5, w_max=1.5, tau=0.2, tol=0.1, mini=0.02):
    """``ir_sim/world/components/robot/mobile_robot.py``, ``omni2diff``: the speed capped,
    ``w = -diff / tau`` bounded from above only, deadband, ``v = max(0, speed cos diff)``."""
    speed = math.hypot(command[0], command[1])
    speed = min(speed, v_max)
    diff = _wrap(heading - math.atan2(command[1], command[0]))
    if -tol < diff < tol:
        w = 0.0
    else:
        w = min(-diff / tau, w_max)
    v = max(speed * math.cos(diff), 0.0)
    if speed <= mini:
        v, w = 0.0, 0.0
    return v, w


def ref_move(x, y, heading, command, dt=0.1):
    """``mobile_robot.move_forward`` (per-axis box on the omni command) and
    ``move_from_omni`` ((v, w) rounded to 0.01), then ``motion_model.motion_diff`` (exact
    arc for ``|w| >= 0.01``). Returns ``(x, y, heading, vx, vy, v)``."""
    boxed = [min(max(c, -1.5), 1.5) for c in command]
    v, w = (round(float(np.round(u, 2)), 2) for u in ref_omni2diff(boxed, heading))
    if abs(w) >= 0.01:
        ratio = v / w
        x += -ratio * math.sin(heading) + ratio * math.sin(heading + w * dt)
        y += ratio * math.cos(heading) - ratio * math.cos(heading + w * dt)
        heading += w * dt
    else:
        x += v * dt * math.cos(heading)
        y += v * dt * math.sin(heading)
    heading = _wrap(heading)
    return x, y, heading, v * math.cos(heading), v * math.sin(heading), v


def ref_collision_time(rx, ry, rvx, rvy, r):
    """``gym_env/envs/reciprocal_vel_obs.py``, ``cal_exp_tim``."""
    a = rvx**2 + rvy**2
    b = 2 * rx * rvx + 2 * ry * rvy
    c = rx**2 + ry**2 - r**2
    if c <= 0:
        return 0.0
    disc = b**2 - 4 * a * c
    if disc <= 0:
        return math.inf
    roots = [(-b + math.sqrt(disc)) / (2 * a), (-b - math.sqrt(disc)) / (2 * a)]
    return min([t for t in roots if t >= 0], default=math.inf)


def ref_disc_vector(ego, other, command, horizon=5.0):
    """``gym_env/envs/rvo_inter.py``, ``config_vo_circle2`` (test mode): the RVO cone, VO
    when the neighbour's velocity is exactly zero; the collision time only inside it.
    ``ego = (x, y, vx, vy, R_c)``, ``other = (x, y, vx, vy, r)``."""
    x, y, vx, vy, r = ego
    mx, my, mvx, mvy, mr = other
    static = mvx == 0 and mvy == 0
    rel_x, rel_y = x - mx, y - my
    dist = math.hypot(rel_x, rel_y)
    bearing = math.atan2(my - y, mx - x)
    half = math.asin((r + mr) / max(dist, r + mr))
    left, right = _wrap(bearing + half), _wrap(bearing - half)
    if static:
        apex, rel_v = (mvx, mvy), (command[0] - mvx, command[1] - mvy)
    else:
        apex = ((vx + mvx) / 2, (vy + mvy) / 2)
        rel_v = (2 * command[0] - mvx - vx, 2 * command[1] - mvy - vy)
    rel = (command[0] - apex[0], command[1] - apex[1])
    cross = lambda u, w: u[0] * w[1] - w[0] * u[1]
    lv, rv = (math.cos(left), math.sin(left)), (math.cos(right), math.sin(right))
    inside = cross(lv, rel) <= 0 and cross(rv, rel) >= 0
    time = ref_collision_time(rel_x, rel_y, *rel_v, r + mr) if inside else math.inf
    time = time if time < horizon else math.inf
    return [apex[0], apex[1], *lv, *rv, dist - mr, 1 / (time + 0.2)]


def ref_observation(ego_index, robots, command, goal, heading, kappa=KAPPA, sensing=4.0):
    """``gym_env/envs/ir_gym.py``, ``observation_reward``: proprio ``[v, v_des, theta,
    R_c]``, the in-range neighbours (``0 < distance <= 4``) sorted by ascending ``r_e``,
    ties by descending ``d`` (``rvo_inter.config_vo_inf``), the last ``kappa`` kept, one
    zero vector when there are none, everything rounded to 0.01.

    ``robots``: rows ``(x, y, vx, vy, r)`` (body radii). Returns ``(proprio (6,),
    neighbours (k, 8))`` with ``k = min(count, kappa)`` or 1."""
    x, y, vx, vy, r = robots[ego_index]
    ego = (x, y, vx, vy, r + 0.2)
    vectors = []
    for j, other in enumerate(robots):
        if j != ego_index and 0 < math.hypot(other[0] - x, other[1] - y) <= sensing:
            vectors.append(ref_disc_vector(ego, other, command))
    vectors.sort(reverse=True, key=lambda v: (-v[-1], v[-2]))
    vectors = vectors[-kappa:] if vectors else [[0.0] * 8]
    to_goal = (goal[0] - x, goal[1] - y)
    far = math.hypot(*to_goal) > 0.2
    bearing = math.atan2(to_goal[1], to_goal[0])
    v_des = (1.5 * math.cos(bearing), 1.5 * math.sin(bearing)) if far else (0.0, 0.0)
    proprio = [vx, vy, *v_des, heading, r + 0.2]
    return np.round(np.array(proprio), 2), np.round(np.array(vectors), 2)


# --------------------------------------------------------------------- scenes
HAND_SCENES = 2  # scenes 0 and 1 of the batch are made by hand (see the tests below)
FAR = 100.0 + 10.0 * np.arange(N)  # x of robots parked alone, 10 m apart


def _random_states(count: int, seed: int = 0) -> tuple[EnvState, np.ndarray]:
    """``count`` 6-robot scenes and ``(count, N, 2)`` actions: the :data:`HAND_SCENES`,
    then random scenes in a 6 m square (neighbours in and out of range, a third of the
    velocities exactly zero) with actions in ``[-1, 1]``.

    Scene 0: robot 0 at rest at the origin facing +x, action (0.7371, 0.1234), the others
    parked alone. Scene 1: robot 0 at the origin driving at (1, 0), robot 1 standing still
    (zero velocity, still navigating) 2 m ahead, the others alone; all actions zero.
    """
    rng = np.random.default_rng(seed)
    position = rng.uniform(-3.0, 3.0, (count, N, 2))
    speed = rng.uniform(0.0, 1.5, (count, N)) * (rng.uniform(size=(count, N)) > 0.33)
    heading = rng.uniform(-np.pi, np.pi, (count, N))
    velocity = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    goal = rng.uniform(-5.0, 5.0, (count, N, 2))
    action = rng.uniform(-1.0, 1.0, (count, N, 2))
    for e in range(HAND_SCENES):
        position[e] = np.stack([FAR, np.zeros(N)], -1)
        position[e, 0] = 0.0
        heading[e], velocity[e], action[e] = 0.0, 0.0, 0.0
        goal[e] = position[e] + 50.0
    action[0, 0] = [0.7371, 0.1234]
    position[1, 1], velocity[1, 0] = [2.0, 0.0], [1.0, 0.0]
    f32 = lambda a: jnp.asarray(a, jnp.float32)
    zeros = lambda *shape: jnp.zeros((count, *shape))
    state = EnvState(
        position=f32(position),
        heading=f32(heading),
        velocity=f32(velocity),
        command=zeros(N, 2),
        goal=f32(goal),
        radius=jnp.full((count, N), 0.2),
        active=jnp.ones((count, N), bool),
        arrived=jnp.zeros((count, N), bool),
        collided=jnp.zeros((count, N), bool),
        segment=zeros(0, 2, 2),
        segment_mask=jnp.zeros((count, 0), bool),
        disc_position=zeros(0, 2),
        disc_radius=zeros(0),
        disc_mask=jnp.zeros((count, 0), bool),
        step=jnp.zeros(count, jnp.int32),
        start=f32(position),
        start_heading=f32(heading),
        slot=jnp.ones((count, N), bool),
        robot_step=jnp.zeros((count, N), jnp.int32),
    )
    return state, action.astype(np.float32)


ENV = NavigationEnv(CircleScenario(num_robots=N), kappa=KAPPA)
# Microsecond programs: compiled without LLVM's optimisation passes (same XLA graph).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _stepper(params):
    return quick_jit(jax.vmap(lambda s, a: ENV.step_env(None, s, a, params)[:2]))


@pytest.fixture(scope="module")
def stepped():
    """One step of 64 scenes under the authors' and the physical rules (one compiled
    program each): ``(state, action, {name: (obs, new_state)})``."""
    state, action = _random_states(64)
    out = {
        name: jax.device_get(_stepper(params)(state, jnp.asarray(action)))
        for name, params in (("authors", AUTHORS), ("physical", PHYSICAL))
    }
    return jax.device_get(state), action, out


def _reference_step(state, action, e: int, i: int):
    """The authors' post-step robot ``i`` of scene ``e`` and its judged command."""
    v = state.velocity[e, i].astype(np.float64)
    a = np.round(action[e, i].astype(np.float64), 2)
    command = (float(1.0 * a[0] + v[0]), float(1.0 * a[1] + v[1]))
    x, y = state.position[e, i].astype(np.float64)
    return ref_move(x, y, float(state.heading[e, i]), command), command


# --------------------------------------------------------------------- tests
def test_step_matches_the_authors_motion(stepped):
    """Positions, headings and velocities one step on, robot by robot: equal to float32
    precision except at rare 0.01-rounding boundaries (a flipped ``v`` or ``w`` moves a
    robot by at most 0.001 m / 0.001 rad)."""
    state, action, out = stepped
    _, new = out["authors"]
    # A robot that collides (or arrives) this step stops: rvojax zeroes its velocity at
    # once, the authors' at the next step; the moving ones are compared.
    moving = ~(new.collided | new.arrived)
    assert moving.mean() > 0.5
    errors = []
    for e in range(state.position.shape[0]):
        for i in np.flatnonzero(moving[e]):
            (x, y, th, vx, vy, _), _ = _reference_step(state, action, e, i)
            got = (*new.position[e, i], new.heading[e, i], *new.velocity[e, i])
            dth = abs(_wrap(float(got[2]) - th))
            errors.append(
                max(abs(got[0] - x), abs(got[1] - y), dth, abs(got[3] - vx), abs(got[4] - vy))
            )
    errors = np.array(errors)
    assert errors.max() < 2e-2, errors.max()  # a velocity flip of 0.01 at most
    assert np.mean(errors > 1e-4) < 0.02, np.mean(errors > 1e-4)
    # The physical rules are not the authors': the same scenes move differently.
    _, physical = out["physical"]
    assert np.abs(physical.position - new.position).max() > 1e-2


def test_observation_matches_the_authors_vectors(stepped):
    """The observation after the step, from rvojax's post-step state, against the
    reference's rounded proprio and neighbour vectors (cones judging the unclipped
    command, zero-velocity neighbours static, one zero vector when alone)."""
    obs, new = stepped[2]["authors"]
    checked = mismatched = alone = static_seen = 0
    # Robots stopped by a collision this step have no desired velocity in rvojax (the
    # authors' keep one; their episode has ended either way): the others are the egos.
    moving = ~(new.collided | new.arrived)
    for e in range(new.position.shape[0]):
        robots = np.concatenate(
            [new.position[e], new.velocity[e], new.radius[e][:, None]], -1
        ).astype(np.float64)
        for i in np.flatnonzero(moving[e]):
            command = new.command[e, i].astype(np.float64)
            proprio, vectors = ref_observation(
                i, robots, command, new.goal[e, i], new.heading[e, i]
            )
            k = len(vectors)
            got_mask = obs.neighbour_mask[e, i]
            assert got_mask.sum() == k and got_mask[KAPPA - k :].all()
            got = np.concatenate([obs.proprio[e, i], obs.neighbours[e, i, KAPPA - k :].ravel()])
            want = np.concatenate([proprio, vectors.ravel()])
            diff = np.abs(got - want)
            assert diff.max() <= 0.0101 + 1e-6, (e, i, got, want)
            checked += diff.size
            mismatched += int(np.sum(diff > 1e-5))
            alone += int(np.all(vectors == 0))
        static_seen += int(np.any(np.all(new.velocity[e] == 0, -1)))
    assert mismatched / checked < 0.01, mismatched / checked
    assert alone > 0 and static_seen > 0  # the scenes exercise both rules


def test_cones_judge_the_unclipped_command(stepped):
    """``mrnav.step_ir`` gives the unclipped ``mu a + v`` to the cones; rvojax stores
    the command it judged in the state."""
    state, action, out = stepped
    _, authors = out["authors"]
    _, physical = out["physical"]
    raw = state.velocity + np.round(action, 2)
    np.testing.assert_allclose(authors.command, raw, atol=1e-6)
    boxed = np.clip(state.velocity + action, -1.5, 1.5)
    speed = np.linalg.norm(boxed, axis=-1, keepdims=True)
    limited = boxed * np.minimum(1.0, 1.5 / np.maximum(speed, 1e-9))
    np.testing.assert_allclose(physical.command, limited, atol=1e-5)
    assert np.abs(raw - limited).max() > 0.5  # the scenes do exceed the box


def test_one_sided_turn_clip_by_hand():
    """``omni2diff``: a command straight to the right of a robot facing +x: ``diff =
    pi/2``, ``w = -(pi/2)/0.2 = -7.854`` rad/s, bounded only from above; left turns are
    bounded at 1.5 rad/s either way."""
    to_unicycle = jax.jit(kin.omni_to_unicycle, static_argnums=6)
    right, left = jnp.array([0.0, -1.0]), jnp.array([0.0, 1.0])
    args = (jnp.float32(0.0), 0.2, 1.5, 0.1, 0.02)
    v, w = to_unicycle(right, *args, True)
    assert float(w) == pytest.approx(-math.pi / 2 / 0.2, rel=1e-6)
    assert float(w) == pytest.approx(ref_omni2diff((0.0, -1.0), 0.0)[1], rel=1e-6)
    assert float(v) == pytest.approx(0.0, abs=1e-6)
    assert float(to_unicycle(right, *args, False)[1]) == pytest.approx(-1.5)
    assert float(to_unicycle(left, *args, True)[1]) == pytest.approx(1.5)


def test_round_controls_by_hand(stepped):
    """``post_train``: action 0.7371, 0.1234 -> 0.74, 0.12; with mu = 1 from rest the
    command is (0.74, 0.12): speed 0.74967, bearing 0.16076 rad, so ``w = 0.80380 ->
    0.80`` and ``v = 0.74967 cos(0.16076) = 0.7400 -> 0.74``; then the arc over 0.1 s
    with those rounded values (scene 0)."""
    _, new = stepped[2]["authors"]
    v, w = 0.74, 0.80  # by hand, as above
    x = v / w * math.sin(w * 0.1)
    y = v / w * (1 - math.cos(w * 0.1))
    np.testing.assert_allclose(new.position[0, 0], [x, y], atol=1e-6)
    assert float(new.heading[0, 0]) == pytest.approx(0.08, abs=1e-7)
    np.testing.assert_allclose(new.command[0, 0], [0.74, 0.12], atol=1e-7)
    _, physical = stepped[2]["physical"]
    assert abs(float(physical.heading[0, 0]) - 0.08) > 1e-4  # unrounded: 0.080380


def test_empty_neighbourhood_token_and_zero_velocity_static_by_hand(stepped):
    """Scene 1: alone, a robot is fed one zero vector (mask set in the last slot only);
    a navigating neighbour standing still gets the VO apex (its own zero velocity), not
    the RVO apex ``(v_i + 0)/2 = (0.5, 0)``."""
    for name, apex, lonely_mask in (
        ("authors", 0.0, [False] * (KAPPA - 1) + [True]),
        ("physical", 0.5, [False] * KAPPA),
    ):
        obs, _ = stepped[2][name]
        assert float(obs.neighbours[1, 0, -1, 0]) == pytest.approx(apex)
        assert obs.neighbour_mask[1, 2].tolist() == lonely_mask
        assert np.all(obs.neighbours[1, 2] == 0.0)


def test_traced_flags_give_the_static_result(stepped):
    """The flags also work as traced leaves (parameters vmapped over conditions): one
    program for both conditions gives each one's result."""
    state, action, out = stepped
    both = jax.tree.map(lambda a, b: jnp.stack([jnp.asarray(a), jnp.asarray(b)]), AUTHORS, PHYSICAL)
    step = lambda p: jax.vmap(lambda s, a: ENV.step_env(None, s, a, p)[:2])(state, action)
    traced = jax.device_get(quick_jit(jax.vmap(step))(both))
    for k, name in enumerate(("authors", "physical")):
        got = jax.tree.leaves(jax.tree.map(functools.partial(lambda k, x: x[k], k), traced))
        for a, b in zip(got, jax.tree.leaves(out[name]), strict=True):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-5)


def test_when_and_unless():
    x = jnp.arange(3.0)
    double = lambda v: 2 * v
    assert rules.when(False, double, x) is x
    assert rules.unless(True, double, x) is x
    np.testing.assert_array_equal(rules.when(True, double, x), 2 * x)
    np.testing.assert_array_equal(jax.jit(lambda f: rules.when(f, double, x))(True), 2 * x)
    np.testing.assert_array_equal(jax.jit(lambda f: rules.unless(f, double, x))(True), x)
    np.testing.assert_array_equal(
        rules.round_hundredths(jnp.array([0.125, 0.135, -1.005])),
        np.round([0.125, 0.135, -1.005], 2).astype(np.float32),
    )


def test_authors_preset_and_flag_checks():
    assert AUTHORS.action_scale == 1.0 and AUTHORS.max_steps == 300
    assert all(getattr(AUTHORS, f) for f in ("turn_clip_upper_only", "round_controls"))
    assert not any(
        getattr(EnvParams.evaluation(), f) for f in ("round_observation", "zero_velocity_static")
    )
    with pytest.raises(ValueError, match="round_controls must be true or false"):
        EnvParams(round_controls=1)
