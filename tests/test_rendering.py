"""Figures: metric curves and trajectory plots are written as valid PNGs from plain
arrays and JSON-style records, and the helpers behave at the edges."""

from __future__ import annotations

import math
import struct
import warnings

import matplotlib.pyplot as plt
import numpy as np
import pytest

from rvojax import rendering

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    """``(width, height)`` in pixels, read from the IHDR chunk of a PNG file."""
    blob = path.read_bytes()
    assert blob.startswith(PNG_MAGIC) and blob[12:16] == b"IHDR"
    return struct.unpack(">II", blob[16:24])


def fake_results() -> list[dict]:
    rows = []
    for policy, offset in (("orca", 0.0), ("default", 0.05)):
        for scenario in ("circle", "random"):
            for n in (6, 10, 14, 16, 20):
                rows.append(
                    dict(
                        policy=policy,
                        scenario=scenario,
                        robots=n,
                        success_rate=1.0 - n / 40 + offset,
                        # No successful episode: travel time undefined (None in JSON).
                        travel_time_mean=None if n == 20 and policy == "orca" else 60 + 3 * n,
                        travel_time_std=None if n == 20 and policy == "orca" else 5.0,
                        avg_speed_mean=1.2 - n / 50,
                        avg_speed_std=0.05,
                    )
                )
    return rows


def test_plot_metrics_writes_png(tmp_path):
    path = rendering.plot_metrics(fake_results(), tmp_path / "sub" / "metrics.png")
    assert path == tmp_path / "sub" / "metrics.png"
    width, height = png_size(path)
    assert width > 1000 and height > 600  # two scenario rows, three metric columns
    # Without a path the figure is returned (3 metrics x 2 scenarios + nothing else).
    fig = rendering.plot_metrics(fake_results()[:5])
    assert len(fig.axes) == 3
    assert {t.get_text() for t in fig.legends[0].get_texts()} == {"orca"}  # no references
    plt.close(fig)


def test_plot_metrics_reference_lines_from_results_json_form():
    """Reference numbers as ``results.json`` stores them (string robot numbers, ``null``
    for a missing std) draw like the in-memory table (integer keys, NaN)."""
    stored = {
        "RL-RVO": {
            "circle": {"6": [1.0, 78.29, 4.48, 1.09, 0.06], "8": [1.0, 83.75, None, 1.04, None]}
        }
    }
    memory = {
        "RL-RVO": {
            "circle": {6: (1.0, 78.29, 4.48, 1.09, 0.06), 8: (1.0, 83.75, math.nan, 1.04, math.nan)}
        }
    }
    drawn = []
    for paper in (stored, memory):
        fig = rendering.plot_metrics(fake_results()[:5], paper=paper)
        travel = fig.axes[1]
        (line,) = [x for x in travel.lines if x.get_label() == "RL-RVO (paper)"]
        drawn.append((list(line.get_xdata()), list(line.get_ydata())))
        assert [int(t) for t in travel.get_xticks()] == [6, 8, 10, 14, 16, 20]
        plt.close(fig)
    # The stored numbers pass through unchanged (no arithmetic): exact.
    assert drawn[0] == drawn[1] == ([6, 8], [78.29, 83.75])


def circle_episode(n: int = 6, steps: int = 40):
    """Robots on a 4 m circle driving straight to the antipodes at 1.5 m/s (they pass
    through the centre; fine for a drawing)."""
    angle = 2 * math.pi * np.arange(n) / n
    start = 4.0 * np.stack([np.cos(angle), np.sin(angle)], -1)
    goal = -start
    frac = np.clip(np.arange(steps + 1) * 0.15 / 8.0, 0.0, 1.0)[:, None, None]
    positions = start[None] + frac * (goal - start)[None]
    return positions, goal


def test_plot_trajectories_on_given_axes_and_to_file(tmp_path):
    positions, goal = circle_episode()
    fig, ax = plt.subplots()
    out = rendering.plot_trajectories(
        positions,
        goal,
        collided=np.array([True, False, False, False, False, False]),
        arrival_step=np.array([0, 30, 30, 30, 30, 30]),
        segments=np.array([[[-5.0, 5.0], [5.0, 5.0]]]),
        title="test",
        ax=ax,
    )
    assert out is ax and ax.get_title() == "test"
    assert ax.get_aspect() == 1.0
    lo, hi = ax.get_ylim()
    assert lo < -4.0 and hi > 5.0  # robots and the wall are in view
    plt.close(fig)
    path = rendering.plot_trajectories(positions, goal, path=tmp_path / "t.png")
    assert png_size(path)[0] > 300


def test_plot_trajectory_panels_and_titles(tmp_path):
    positions, goal = circle_episode(n=4)
    base = dict(
        positions=positions,
        goal=goal,
        radius=np.full(4, 0.2),
        active=np.array([True, True, True, False]),  # an inactive slot is not drawn
        segments=np.zeros((0, 2, 2)),
        arrived=np.array([True, True, True, False]),
        collided=np.zeros(4, bool),
        arrival_step=np.array([30, 31, 32, 0]),
        success=np.array(True),
        length=np.array(32),
    )
    crash = {**base, "success": np.array(False), "collided": np.array([1, 1, 0, 0], bool)}
    late = {**base, "success": np.array(False), "arrived": np.array([1, 0, 0, 0], bool)}
    assert rendering.trajectory_title("circle", base) == "circle, 3 robots: success in 32 steps"
    assert rendering.trajectory_title("x", crash) == "x, 3 robots: collision at step 32"
    assert rendering.trajectory_title("x", late) == "x, 3 robots: timeout, 1/3 arrived"
    path = rendering.plot_trajectory_panels(
        [("circle", base), ("random", crash), ("corridor", late)],
        tmp_path / "panels.png",
        policy="orca",
    )
    width, height = png_size(path)
    assert width > 2 * height  # three panels side by side


@pytest.mark.parametrize("n", [1, 6, 14, 20, 33])
def test_robot_colors_are_distinct(n):
    colors = rendering.robot_colors(n)
    assert colors.shape == (n, 4)
    assert len({tuple(np.round(c, 4)) for c in colors}) == n


def training_log() -> list[dict]:
    records = []
    for it in range(1, 301):
        records.append({"iteration": it, "wall_s": 2.0 * it, "mean_reward": -1.0})
        if it % 100 == 0:
            records.append(
                {
                    "iteration": it,
                    "wall_s": 2.0 * it + 1.0,
                    "validation": {
                        "10": {"success_rate": it / 300},
                        "20": {"success_rate": None if it == 100 else it / 600},
                    },
                }
            )
    return records


def test_validation_curve_extracts_points_in_order():
    curve = rendering.validation_curve(training_log())
    assert [p["iteration"] for p in curve] == [100, 200, 300]
    assert curve[-1]["wall_s"] == 601.0
    assert curve[2]["robots"] == {10: 1.0, 20: 0.5}
    assert math.isnan(curve[0]["robots"][20])  # no episode finished: undefined, not 0


def test_training_curve_of_a_selection_run_breaks_between_learners():
    """Candidates 0, 1 and 2 validated in turn, then candidate 1 continued: each robot
    number's line is drawn in four pieces, none spanning two learners."""
    records = []
    for index, (it, learner) in enumerate([(1, 0), (2, 0), (3, 1), (4, 1), (5, 2), (6, 1)]):
        records.append(
            {
                "iteration": it,
                "wall_s": 60.0 * it,
                "candidate": learner,
                "validation": {"10": {"success_rate": 0.1 * index}},
            }
        )
    records.insert(5, {"iteration": 5, "wall_s": 300.0, "selection": {"chosen": 1}})
    curve = rendering.validation_curve(records)
    assert [p["candidate"] for p in curve] == [0, 0, 1, 1, 2, 1]
    assert rendering.validation_curve(training_log())[0]["candidate"] == 0
    fig = rendering.plot_training_curve(records)
    lines = [line for line in fig.axes[0].lines if line.get_marker() == "o"]  # not the rules
    pieces = sorted(tuple(np.round(line.get_xdata(), 6)) for line in lines)
    assert pieces == [(1.0, 2.0), (3.0, 4.0), (5.0,), (6.0,)]
    labels = [t.get_text().strip() for t in fig.axes[0].texts]
    assert labels == ["candidate 1", "candidate 2", "candidate 3", "candidate 2"]


def test_plot_training_curve_writes_png(tmp_path):
    path = rendering.plot_training_curve(training_log(), tmp_path / "curve.png", {10: 0.99})
    width, height = png_size(path)
    assert width > 300 and height > 200


def test_plot_training_curve_rejects_log_without_validation():
    with pytest.raises(ValueError, match="no validation"):
        rendering.plot_training_curve([{"iteration": 1, "wall_s": 1.0}])


# --- Figures of live simulator state (rvojax.figures): cones, reward, animation --------

QUICK = {"xla_backend_optimization_level": 0}  # one-shot programs: compile time dominates

# Three robots converging on one point beside a wall and a post: every kind of
# neighbour, cones with finite collision times and (the naive controller ignores the
# others) a collision within the 20 steps.
SCENE = dict(
    start=[[-2.0, 0.0], [2.0, 0.2], [0.0, -2.0]],
    goal=[[2.0, 0.0], [-2.0, 0.2], [0.0, 2.0]],
    segments=[[[-2.5, 1.5], [2.5, 1.5]]],
    discs=[[1.0, -1.2, 0.3]],
)


@pytest.fixture(scope="module")
def episode():
    """``(env, params, trajectory, states)`` of a 20-step episode of the naive
    controller (one compile of the batched runner)."""
    import jax

    from rvojax import EnvParams, LayoutScenario, NavigationEnv, figures
    from rvojax.baselines.desired import DesiredVelocityController

    scenario = LayoutScenario(
        np.array(SCENE["start"]),
        np.array(SCENE["goal"]),
        heading=np.array([0.0, math.pi, math.pi / 2]),
        segments=np.array(SCENE["segments"]),
        discs=np.array(SCENE["discs"]),
    )
    env = NavigationEnv(scenario)
    params = EnvParams.evaluation(max_steps=20, reset_on_collision=False)
    trajectory, states = figures.record_episode(
        env, params, DesiredVelocityController(), jax.random.key(0)
    )
    return env, params, trajectory, states


def test_record_episode_matches_the_rollout_record(episode):
    _, _, trajectory, states = episode
    length = int(trajectory["length"])
    assert trajectory["positions"].shape == (length + 1, 3, 2)
    assert states.position.shape == (length + 1, 3, 2)
    np.testing.assert_array_equal(trajectory["positions"], np.asarray(states.position))
    np.testing.assert_array_equal(trajectory["heading"], np.asarray(states.heading))
    # The naive controller drives everyone into the centre: collisions, marked at the step
    # the state first flags them.
    hit = np.flatnonzero(trajectory["collided"])
    assert hit.size and np.all(trajectory["collision_step"][hit] > 0)
    for i in hit:
        t = trajectory["collision_step"][i]
        assert bool(states.collided[t, i]) and not bool(states.collided[t - 1, i])
    # Without a collision_step entry it is inferred from when the robot stopped.
    inferred = {k: v for k, v in trajectory.items() if k != "collision_step"}
    np.testing.assert_array_equal(
        rendering.episode_collision_steps(inferred), trajectory["collision_step"]
    )


def test_cone_figure_draws_the_observation_vectors(episode, tmp_path):
    """The drawn apexes and rays are the observation's own 8-vectors, and t_e / r_e in
    the table are the simulator's."""
    from rvojax import figures

    env, params, _, states = episode
    step, ego = 6, 0
    state = figures.state_at(states, step)
    # cone_data's 8-vectors are the ego's rows of build_observation (the environment's
    # observation function) on this state.
    data = figures.cone_data(state, params, ego, kappa=env.kappa)
    fig = rendering.plot_rvo_cones(data)
    vel = fig.axes[1]
    lines = {line.get_gid(): line for line in vel.lines if line.get_gid()}
    mask = data["mask"]
    assert mask.sum() == 4  # two robots, the post and the wall
    for k in np.flatnonzero(mask):
        f = np.asarray(data["neighbours"][k], np.float64)
        np.testing.assert_array_equal(lines[f"apex {k}"].get_xydata()[0], f[0:2])
        far_left, apex, far_right = lines[f"cone {k}"].get_xydata()
        np.testing.assert_allclose(apex, f[0:2], atol=1e-6)
        for far, ray in ((far_left, f[2:4]), (far_right, f[4:6])):
            np.testing.assert_allclose((far - apex) / np.hypot(*(far - apex)), ray, atol=1e-5)
    np.testing.assert_array_equal(
        lines["velocity command"].get_xydata()[0], np.asarray(state.command[ego])
    )
    # r_e = 1 / (t_e + 0.2) where the command is inside a cone; some cone holds it.
    t_e, r_e = data["collision_time"][mask], data["neighbours"][mask, 7]
    inside = np.isfinite(t_e)
    assert inside.any()
    np.testing.assert_allclose(r_e[inside], 1.0 / (t_e[inside] + 0.2), rtol=1e-5)
    cells = {c.get_text().get_text() for c in fig.axes[-1].tables[0].get_celld().values()}
    assert {f"{x:.3f}" for x in r_e} <= cells
    plt.close(fig)
    path = figures.plot_cones(state, params, ego, path=tmp_path / "cones.png", dpi=40)
    assert path.stat().st_size > 0 and png_size(path)[0] > 300


def test_reward_landscape_is_the_environments_reward(episode, tmp_path):
    """A grid point's reward equals what step_env pays for that command."""
    import jax

    from rvojax import figures
    from rvojax.controller import command_to_action

    env, params, _, states = episode
    state, ego = figures.state_at(states, 6), 0
    data = figures.reward_landscape(state, params, ego, resolution=9)
    assert data["reward"].shape == (9, 9) and data["reachable"].sum() > 0
    i, j = 4, 2  # command (vx[2], vy[4]) = (-0.75, 0): reachable
    command = np.array(state.velocity)
    command[ego] = data["vx"][j], data["vy"][i]
    action = command_to_action(command, state, params)
    # Only the reward is kept: XLA drops the rest of the step (the new observation).
    reward_of = jax.jit(lambda s, a: env.step_env(None, s, a, params)[2], compiler_options=QUICK)
    reward = reward_of(state, action)
    np.testing.assert_allclose(data["reward"][i, j], float(reward[ego]), rtol=1e-5)
    # The cones overlaid are those of every neighbour in range: both robots, post, wall.
    assert sorted(data["label"]) == ["D0", "R1", "R2", "W0"]
    fig = rendering.plot_reward_landscape(data)
    assert fig.axes[1].get_ylabel().startswith("reward per step")  # the colorbar
    plt.close(fig)
    path = rendering.plot_reward_landscape(data, tmp_path / "reward.png", dpi=40)
    assert path.stat().st_size > 0


def test_hand_made_scene_observes_like_the_environment():
    from rvojax import EnvParams, figures

    params = EnvParams.evaluation()
    # The same robot, wall and post counts as the episode: the compiled kernels are reused.
    state = figures.scene_state(
        [[-1.5, 0.0], [1.5, 0.0], [0.0, -2.0]],
        SCENE["goal"],
        velocity=[[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]],
        arrived=[False, False, True],
        segments=SCENE["segments"],
        discs=SCENE["discs"],
    )
    heading = np.asarray(state.heading)  # the direction of motion, or toward the goal
    np.testing.assert_allclose(np.cos(heading), [1.0, -1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.sin(heading), [0.0, 0.0, 1.0], atol=1e-6)
    data = figures.cone_data(state, params, ego=0)
    slot = list(data["label"]).index("R1")
    f = data["neighbours"][slot]
    np.testing.assert_allclose(f[0:2], [0.0, 0.0], atol=1e-6)  # RVO apex (v_0 + v_1) / 2
    # Head-on at a closing speed of 2 m/s (each takes half): contact at R_c + r = 0.6 m.
    np.testing.assert_allclose(data["collision_time"][slot], (3.0 - 0.6) / 2.0, rtol=1e-5)
    slot = list(data["label"]).index("R2")  # arrived: static, VO apex at its zero velocity
    np.testing.assert_array_equal(data["neighbours"][slot][0:2], [0.0, 0.0])


def test_episode_animation_gif_and_frame(episode, tmp_path):
    from matplotlib import animation
    from PIL import Image

    trajectory = episode[2]
    last = int(trajectory["length"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        written = rendering.animate_episode(
            trajectory, tmp_path / "ep.gif", frame_every=8, size=2.5, dpi=30
        )
    assert written[0] == tmp_path / "ep.gif"
    if animation.writers.is_available("ffmpeg"):
        assert written[1].suffix == ".mp4" and written[1].stat().st_size > 0
    else:
        assert len(written) == 1 and any("MP4 skipped" in str(w.message) for w in caught)
    with Image.open(written[0]) as gif:
        assert gif.n_frames == len(range(0, last, 8)) + 1  # the last step always drawn
    fig = rendering.plot_episode_frame(trajectory, size=3)
    ax = fig.axes[0]
    crosses = next(line for line in ax.lines if line.get_marker() == "x")
    hit = trajectory["collided"]
    np.testing.assert_allclose(crosses.get_xydata(), trajectory["positions"][last][hit])
    assert ax.texts[-1].get_text().startswith(f"step {last} / {last}")
    plt.close(fig)
    path = rendering.plot_episode_frame(trajectory, 3, tmp_path / "frame.png", dpi=40)
    assert path.stat().st_size > 0
