"""Observation (docs/method.md section 3) on hand-built scenes, and the neighbour selection against
a plain ``sorted`` reference over random scenes."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from rvojax import CircleScenario, EnvParams, NavigationEnv
from rvojax.observation import Scene, build_observation, desired_velocity, neighbour_terms

# These programs run for milliseconds: compile them without LLVM's optimisation passes
# (the same XLA graph, about half the compile time).
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

SLOTS, SEGS, DISCS = 6, 2, 2
TRAIN = EnvParams.train()
EVAL = EnvParams.evaluation()

_ENV5 = NavigationEnv(CircleScenario(num_robots=2), kappa=5)
_ENV3 = NavigationEnv(CircleScenario(num_robots=2), kappa=3)
_observe5 = quick_jit(_ENV5.observe)
_observe3 = quick_jit(_ENV3.observe)


# The environment's own state-to-arrays call (what step_env and the observation use).
_terms = quick_jit(_ENV5.neighbour_terms)


@pytest.fixture(scope="module")
def scene(make_state):
    """Hand-built scene padded to one fixed shape (one compile for the module)."""

    def build(position, **kwargs):
        return make_state(position, slots=SLOTS, num_segments=SEGS, num_discs=DISCS, **kwargs)

    return build


def observe(state, params=TRAIN, kappa=5):
    obs = (_observe5 if kappa == 5 else _observe3)(state, params)
    return jax.tree.map(np.asarray, obs)


def unit_at(angle):
    return np.array([math.cos(angle), math.sin(angle)])


def real(obs, i):
    """Ego ``i``'s real neighbour rows (mask True), in observation order."""
    return obs.neighbours[i][obs.neighbour_mask[i]]


# ---------------------------------------------------------------------------------------
# Per-neighbour 8-vectors, by hand
# ---------------------------------------------------------------------------------------
def test_moving_neighbour_rvo_vector(scene):
    state = scene(
        [[0.0, 0.0], [2.0, 0.0]],
        velocity=[[1.0, 0.0], [-1.0, 0.0]],
        command=[[1.0, 0.0], [-1.0, 0.0]],
        heading=[0.0, math.pi],
    )
    obs = observe(state)
    alpha = math.asin(0.5 / 2.0)  # R_c + r_j = 0.3 + 0.2
    for i, bearing in ((0, 0.0), (1, math.pi)):
        (row,) = real(obs, i)
        np.testing.assert_allclose(row[0:2], [0.0, 0.0], atol=1e-6)  # (v_i + v_j) / 2
        np.testing.assert_allclose(row[2:4], unit_at(bearing + alpha), atol=1e-5)
        np.testing.assert_allclose(row[4:6], unit_at(bearing - alpha), atol=1e-5)
        assert row[6] == pytest.approx(1.8, abs=1e-5)  # centre distance minus r_j
        # v_rel = 2 v_cmd - v_i - v_j = 2 m/s closing; gap 2 - 0.5 = 1.5 m -> 0.75 s
        assert row[7] == pytest.approx(1.0 / (0.75 + 0.2), rel=1e-5)
        assert obs.neighbour_mask[i].sum() == 1 and obs.neighbour_mask[i][-1]


def test_rvo_apex_is_mean_velocity(scene):
    state = scene(
        [[0.0, 0.0], [0.0, 3.0]],
        velocity=[[0.4, 0.2], [1.0, -0.6]],
        command=[[-1.0, 0.0], [1.0, 0.0]],
    )
    obs = observe(state)
    np.testing.assert_allclose(real(obs, 0)[0][0:2], [0.7, -0.2], atol=1e-6)
    np.testing.assert_allclose(real(obs, 1)[0][0:2], [0.7, -0.2], atol=1e-6)


def test_stopped_robot_is_a_velocity_obstacle(scene):
    """An arrived robot is static: VO apex ``v_j = 0`` and ``v_rel = v_cmd - v_j``."""
    state = scene(
        [[0.0, 0.0], [2.0, 0.0]],
        velocity=[[0.5, 0.0], [0.0, 0.0]],
        command=[[1.0, 0.0], [0.0, 0.0]],
        arrived=[False, True],
    )
    (row,) = real(observe(state), 0)
    np.testing.assert_allclose(row[0:2], [0.0, 0.0], atol=1e-7)
    assert row[6] == pytest.approx(1.8, abs=1e-5)
    # VO: 1.5 m gap at 1 m/s = 1.5 s (the RVO rule would give 1 / 1.5 m/s = 1.0 s).
    assert row[7] == pytest.approx(1.0 / 1.7, rel=1e-5)
    # The same robot while moving (not stopped) gets the RVO treatment.
    moving = state.replace(arrived=jnp.zeros(SLOTS, bool))
    (row,) = real(observe(moving), 0)
    np.testing.assert_allclose(row[0:2], [0.25, 0.0], atol=1e-6)
    assert row[7] == pytest.approx(1.0 / 1.2, rel=1e-5)


def test_static_disc_vector(scene):
    state = scene([[0.0, 0.0]], command=[[0.0, 1.0]], discs=[[0.0, 2.0, 0.5]])
    (row,) = real(observe(state), 0)
    alpha = math.asin(0.8 / 2.0)
    np.testing.assert_allclose(row[0:2], [0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(row[2:4], unit_at(math.pi / 2 + alpha), atol=1e-5)
    np.testing.assert_allclose(row[4:6], unit_at(math.pi / 2 - alpha), atol=1e-5)
    assert row[6] == pytest.approx(1.5, abs=1e-5)
    assert row[7] == pytest.approx(1.0 / (1.2 + 0.2), rel=1e-5)  # (2 - 0.8) / 1 m/s
    # The evaluation preset's larger safety margin widens the cone: R_c = 0.4.
    (row,) = real(observe(state, EVAL), 0)
    np.testing.assert_allclose(row[2:4], unit_at(math.pi / 2 + math.asin(0.9 / 2.0)), atol=1e-5)
    assert row[7] == pytest.approx(1.0 / (1.1 + 0.2), rel=1e-5)


def test_segment_vector(scene):
    wall = [[[-3.0, 1.0], [3.0, 1.0]]]
    state = scene([[0.0, 0.0]], command=[[0.0, 1.0]], segments=wall)
    (row,) = real(observe(state), 0)
    widen = math.asin(0.3 / math.sqrt(10.0))
    np.testing.assert_allclose(row[0:2], [0.0, 0.0], atol=1e-7)  # apex at the origin
    np.testing.assert_allclose(row[2:4], unit_at(math.atan2(1, -3) + widen), atol=1e-5)
    np.testing.assert_allclose(row[4:6], unit_at(math.atan2(1, 3) - widen), atol=1e-5)
    assert row[6] == pytest.approx(1.0, abs=1e-6)  # point-to-segment distance
    assert row[7] == pytest.approx(1.0 / (0.7 + 0.2), rel=1e-5)  # (1 - 0.3) / 1 m/s < 1 s
    # Beyond the 1 s segment horizon: 1.2 s -> r_e = 0, the vector is still fed.
    (row,) = real(observe(state.replace(position=state.position.at[0].set([0.0, -0.5]))), 0)
    assert row[6] == pytest.approx(1.5, abs=1e-6) and row[7] == 0.0


def test_segment_clipped_to_sensing_range(scene):
    state = scene([[0.0, 0.0]], command=[[0.0, 1.0]], segments=[[[-10.0, 3.9], [10.0, 3.9]]])
    (row,) = real(observe(state), 0)
    x = math.sqrt(16.0 - 3.9**2)  # the wall clipped to the 4 m circle
    for ray, end, sign in ((row[2:4], [-x, 3.9], 1), (row[4:6], [x, 3.9], -1)):
        angle = math.atan2(end[1], end[0]) + sign * math.asin(0.3 / 4.0)
        np.testing.assert_allclose(ray, unit_at(angle), atol=1e-4)
    assert row[6] == pytest.approx(3.9, abs=1e-5)
    far = scene([[0.0, 0.0]], command=[[0.0, 1.0]], segments=[[[-10.0, 4.1], [10.0, 4.1]]])
    assert not observe(far).neighbour_mask[0].any()


def test_disc_horizon_five_seconds(scene):
    base = dict(arrived=[False, True])
    for speed, expected in ((0.49, 0.0), (0.52, 1.0 / (2.5 / 0.52 + 0.2))):
        state = scene([[0.0, 0.0], [3.0, 0.0]], command=[[speed, 0.0], [0.0, 0.0]], **base)
        (row,) = real(observe(state), 0)
        assert row[7] == pytest.approx(expected, rel=1e-5, abs=1e-7)


def test_r_e_only_inside_the_cone(scene):
    # Aimed away from a static neighbour: outside the cone, no expected collision.
    state = scene([[0.0, 0.0], [2.0, 0.0]], command=[[0.0, 1.0], [0.0, 0.0]], arrived=[False, True])
    (row,) = real(observe(state), 0)
    assert row[7] == 0.0 and row[6] == pytest.approx(1.8, abs=1e-5)
    # Overlapping (0.4 m < R_c + r_j = 0.5): the collision time is 0, but only a command
    # into the facing half-plane counts.
    for command, expected in (([-1.0, 0.0], 0.0), ([1.0, 0.0], 1.0 / 0.2), ([0.0, 1.0], 5.0)):
        state = scene(
            [[0.0, 0.0], [0.4, 0.0]], command=[command, [0.0, 0.0]], arrived=[False, True]
        )
        (row,) = real(observe(state), 0)
        assert row[7] == pytest.approx(expected, rel=1e-5), command
        assert row[6] == pytest.approx(0.2, abs=1e-6)


def test_sensing_range_cut_off(scene):
    state = scene(
        [[0.0, 0.0], [3.99, 0.0], [-4.01, 0.0], [0.0, 0.5]],
        active=[True, True, True, False],  # an inactive robot is never seen
        discs=[[0.0, 4.01, 0.5], [0.0, -3.9, 0.5]],
    )
    obs = observe(state)
    rows = real(obs, 0)
    np.testing.assert_allclose(sorted(rows[:, 6]), [3.4, 3.79], atol=1e-5)
    assert obs.neighbour_mask[0].sum() == 2
    # The padded (masked) segments are zero-length walls at the ego's centre: unseen.
    # The inactive slot observes nothing and is observed by nobody.
    assert not obs.neighbour_mask[3].any() and not obs.proprio[3].any()


def test_ordering_padding_and_truncation(scene):
    """Ascending r_e, ties by descending d, keep the last kappa, padding first."""
    position = [[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [0.0, -3.0], [3.5, 0.0]]
    state = scene(
        position,
        velocity=[[1.0, 0.0]] + [[0.0, 0.0]] * 4,
        command=[[1.0, 0.0]] + [[0.0, 0.0]] * 4,
        arrived=[False] + [True] * 4,
    )
    r_a, r_d = 1.0 / (1.5 + 0.2), 1.0 / (3.0 + 0.2)
    obs = observe(state)
    np.testing.assert_array_equal(obs.neighbour_mask[0], [False, True, True, True, True])
    np.testing.assert_array_equal(obs.neighbours[0][0], np.zeros(8))
    np.testing.assert_allclose(obs.neighbours[0][:, 6], [0.0, 2.8, 1.8, 3.3, 1.8], atol=1e-5)
    np.testing.assert_allclose(obs.neighbours[0][:, 7], [0.0, 0.0, 0.0, r_d, r_a], rtol=1e-5)
    obs3 = observe(state, kappa=3)
    assert obs3.neighbours.shape == (SLOTS, 3, 8) and obs3.neighbour_mask[0].all()
    np.testing.assert_allclose(obs3.neighbours[0][:, 6], [1.8, 3.3, 1.8], atol=1e-5)
    np.testing.assert_allclose(obs3.neighbours[0][:, 7], [0.0, r_d, r_a], rtol=1e-5)


def test_empty_neighbourhood(scene):
    state = scene(
        [[0.0, 0.0], [9.0, 0.0]],
        velocity=[[1.0, 0.0], [0.0, 0.0]],
        command=[[1.0, 0.0], [0.0, 0.0]],
    )
    obs = observe(state)
    assert obs.neighbours.shape == (SLOTS, 5, 8) and obs.neighbour_mask.shape == (SLOTS, 5)
    np.testing.assert_array_equal(obs.neighbours, 0.0)
    assert not obs.neighbour_mask.any()


def test_proprio(scene):
    state = scene(
        [[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0]],
        goal=[[3.0, 4.0], [5.05, 5.0], [0, 0]],
        velocity=[[0.3, -0.2], [0.0, 0.0], [0.0, 0.0]],
        heading=[1.1, -0.4, 0.2],
        arrived=[False, False, True],
    )
    obs = observe(state)
    np.testing.assert_allclose(obs.proprio[0], [0.3, -0.2, 0.9, 1.2, 1.1, 0.3], atol=1e-6)
    # Within the goal tolerance, or stopped: no desired velocity.
    np.testing.assert_allclose(obs.proprio[1], [0.0, 0.0, 0.0, 0.0, -0.4, 0.3], atol=1e-6)
    np.testing.assert_allclose(obs.proprio[2], [0.0, 0.0, 0.0, 0.0, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(observe(state, EVAL).proprio[0, 5], 0.4, atol=1e-6)
    np.testing.assert_array_equal(obs.proprio[3:], 0.0)  # inactive slots


def test_desired_velocity_directly():
    v = desired_velocity(
        jnp.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]]),
        jnp.array([[0.0, -2.0], [1.05, 1.0], [5.0, 4.0]]),
        jnp.array([False, False, True]),
        1.5,
        0.1,
    )
    np.testing.assert_allclose(v, [[0.0, -1.5], [0.0, 0.0], [0.0, 0.0]], atol=1e-6)


def test_kernels_take_a_scene_and_params(scene):
    """The kernels read a :class:`Scene` pytree and any object with the observation
    constants (``EnvParams`` here); ``jax.vmap`` batches scenes."""
    state = scene(
        [[0.0, 0.0], [2.0, 0.0]],
        velocity=[[1.0, 0.0], [-1.0, 0.0]],
        command=[[1.0, 0.0], [-1.0, 0.0]],
        discs=[[0.0, 2.0, 0.5]],
    )
    pair = state.scene(TRAIN)
    assert isinstance(pair, Scene)
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), pair)
    obs, terms = quick_jit(
        jax.vmap(lambda s: (build_observation(s, TRAIN, kappa=5), neighbour_terms(s, TRAIN)))
    )(batched)
    via_env = observe(state)
    # The environment's own (separately compiled) call: equal to float32 round-off.
    for got, want in zip(jax.tree.leaves(obs), jax.tree.leaves(via_env), strict=True):
        np.testing.assert_allclose(np.asarray(got)[1], want, rtol=1e-6, atol=1e-7)
    assert terms.features.shape == (2, SLOTS, SLOTS + DISCS + SEGS, 8)


def test_kernels_do_not_import_the_environment():
    """Layering: env.py builds on observation.py and reward.py, never the reverse."""
    import ast
    import pathlib

    import rvojax

    root = pathlib.Path(rvojax.__file__).parent
    for name in ("observation.py", "reward.py", "geometry.py", "kinematics.py"):
        tree = ast.parse((root / name).read_text())
        imported = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                imported |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                imported |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        assert "rvojax.env" not in imported and "rvojax.ppo" not in imported, name


# ---------------------------------------------------------------------------------------
# Random scenes: per-candidate vectors vs a numpy reference, selection vs ``sorted``
# ---------------------------------------------------------------------------------------
def ref_robot_vector(pi, vi, ci, pj, vj, rj, static, rc=0.3, horizon=5.0):
    """docs/method.md section 3 for a disc neighbour, float64; returns (vector, ambiguous)."""
    rel = pj - pi
    dist = math.hypot(*rel)
    big_r = rc + rj
    phi = math.atan2(rel[1], rel[0])
    alpha = math.asin(big_r / max(dist, big_r))
    apex = vj if static else 0.5 * (vi + vj)
    u = ci - apex
    ambiguous = False
    if math.hypot(*u) < 1e-4:
        inside, ambiguous = True, True
    else:
        off = abs((math.atan2(u[1], u[0]) - phi + math.pi) % (2 * math.pi) - math.pi)
        inside = off <= alpha
        ambiguous = abs(off - alpha) < 1e-3
    p_rel, v_rel = pi - pj, (ci - vj) if static else (2 * ci - vi - vj)
    a, b, c = v_rel @ v_rel, 2 * p_rel @ v_rel, p_rel @ p_rel - big_r**2
    if c <= 0:
        t = 0.0
    elif a < 1e-12 or b * b - 4 * a * c < 0:
        t = math.inf
    else:
        disc = b * b - 4 * a * c
        ambiguous |= disc < 1e-3 * b * b
        t = (-b - math.sqrt(disc)) / (2 * a)
        t = t if t >= 0 else math.inf
    ambiguous |= abs(t - horizon) < 1e-3
    t = t if inside and t < horizon else math.inf
    r_e = 0.0 if math.isinf(t) else 1.0 / (t + 0.2)
    vec = np.concatenate(
        [
            apex,
            [math.cos(phi + alpha), math.sin(phi + alpha)],
            [math.cos(phi - alpha), math.sin(phi - alpha)],
            [dist - rj, r_e],
        ]
    )
    return vec, ambiguous


vec2 = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))


@settings(max_examples=40)
@given(
    st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)), min_size=SLOTS, max_size=SLOTS),
    st.lists(vec2, min_size=SLOTS, max_size=SLOTS),
    st.lists(vec2, min_size=SLOTS, max_size=SLOTS),
    st.lists(st.booleans(), min_size=SLOTS, max_size=SLOTS),
    st.lists(st.booleans(), min_size=SLOTS, max_size=SLOTS),
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.1, 0.8)),
    st.tuples(st.floats(-4, 4), st.floats(-4, 4), st.floats(-4, 4), st.floats(-4, 4)),
)
def test_random_scenes_vectors_and_selection(
    make_state, position, velocity, command, stopped, active, disc, segment
):
    position, velocity, command = (np.asarray(x, np.float64) for x in (position, velocity, command))
    stopped = np.asarray(stopped)
    velocity[stopped] = 0.0  # stopped robots have zero velocity in the environment
    active = np.asarray(active)
    active[0] = True
    state = make_state(
        position,
        velocity=velocity,
        command=command,
        arrived=stopped,
        active=active,
        discs=[disc],
        segments=[[segment[:2], segment[2:]]],
        num_segments=SEGS,
        num_discs=DISCS,
    )
    terms = jax.tree.map(np.asarray, _terms(state, TRAIN))
    obs = observe(state)

    # 1. Robot candidates agree with the independent numpy reference.
    for i in range(SLOTS):
        for j in range(SLOTS):
            in_range = np.hypot(*(position[j] - position[i])) <= 4.0
            expect_valid = active[i] and active[j] and i != j and in_range
            if abs(np.hypot(*(position[j] - position[i])) - 4.0) < 1e-4:
                continue
            assert terms.valid[i, j] == expect_valid
            if not expect_valid:
                np.testing.assert_array_equal(terms.features[i, j], 0.0)
                continue
            if np.hypot(*(position[j] - position[i])) < 1e-3:
                continue  # coincident centres: bearing undefined
            ref, ambiguous = ref_robot_vector(
                position[i], velocity[i], command[i], position[j], velocity[j], 0.2, stopped[j]
            )
            got = terms.features[i, j]
            np.testing.assert_allclose(got[:7], ref[:7], atol=2e-4)
            if not ambiguous:
                assert got[7] == pytest.approx(ref[7], rel=2e-3, abs=1e-6)

    # 2. Selection equals sorted(key=(r_e, -d)) over the valid candidates, last kappa kept.
    for i in range(SLOTS):
        cands = [terms.features[i, c] for c in range(terms.valid.shape[1]) if terms.valid[i, c]]
        keys = [(float(f[7]), -float(f[6])) for f in cands]
        assume(len(set(keys)) == len(keys))  # exact ties are not specified
        ordered = [f for _, f in sorted(zip(keys, cands, strict=True), key=lambda kf: kf[0])][-5:]
        count = len(ordered)
        mask = obs.neighbour_mask[i]
        assert mask.sum() == count and (not count or mask[-count:].all())
        np.testing.assert_array_equal(obs.neighbours[i][: 5 - count], 0.0)
        if count:
            np.testing.assert_allclose(
                obs.neighbours[i][5 - count :], np.stack(ordered), rtol=1e-6, atol=1e-7
            )
    assert np.all(np.isfinite(obs.neighbours)) and np.all(np.isfinite(obs.proprio))
