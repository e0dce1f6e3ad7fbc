"""Training configuration: presets match docs/method.md section 6 and their documented intent, stage
scenarios and PPO overrides, and every bad value raises ConfigError naming the field."""

from __future__ import annotations

import dataclasses
import math
import types
import typing

import numpy as np
import pytest

from rvojax import (
    CircleScenario,
    ConfigError,
    CorridorScenario,
    EnvParams,
    MixtureScenario,
    PooledScenario,
    RandomScenario,
    RewardParams,
)
from rvojax.config import (
    PRESET_SUMMARIES,
    PRESETS,
    Leg,
    SelectionConfig,
    StageConfig,
    TrainConfig,
    ValidationConfig,
    circles_config,
    default_config,
    paper_config,
    preset,
    smoke_config,
)
from rvojax.networks import NetworkConfig
from rvojax.policy import read_policy
from rvojax.ppo import PPOConfig
from rvojax.scenarios import OBSTACLE_DISCS, RANDOMISED_CORRIDOR
from rvojax.serialization import from_dict, to_dict
from rvojax.training import selection


def test_presets_are_registered():
    assert set(PRESETS) == {
        "circles",
        "default",
        "gpu",
        "paper",
        "refined",
        "scenes",
        "smoke",
        "steady",
    }
    assert set(PRESET_SUMMARIES) == set(PRESETS)
    for name, build in PRESETS.items():
        config = preset(name)
        assert config == build()
        assert config.name == name
        hash(config)  # frozen all the way down


def test_gpu_preset_is_the_default_recipe_at_64x_the_batch():
    gpu, base = preset("gpu"), default_config()
    assert (gpu.env, gpu.network, gpu.kappa) == (base.env, base.network, base.kappa)
    assert gpu.selection.candidates == 1
    for wide, narrow in zip(gpu.stages, base.stages, strict=True):
        wide_ppo, narrow_ppo = wide.ppo(gpu.ppo), narrow.ppo(base.ppo)
        assert wide_ppo.num_envs == 64 * narrow_ppo.num_envs
        assert (wide.num_robots, wide.min_robots, wide.env) == (
            narrow.num_robots,
            narrow.min_robots,
            narrow.env,
        )
        assert wide_ppo.actor_lr == narrow_ppo.actor_lr
        # The same scene mixture; shared resets leave no environment the authors' rules.
        mixture = lambda s: (s.random_fraction, s.corridor_fraction, s.obstacle_fraction)
        assert mixture(wide) == mixture(narrow) and wide.authors_envs == 0
        # About the default's number of Adam steps per stage, on 8x larger minibatches.
        steps = lambda s, p: s.iterations * p.epochs * p.minibatches
        assert 0.5 <= steps(wide, wide_ppo) / steps(narrow, narrow_ppo) <= 1.2
        samples = lambda p: p.num_envs * p.rollout_steps / p.minibatches
        assert samples(wide_ppo) == 8 * samples(narrow_ppo)
    assert gpu.ppo.total_iterations == gpu.total_iterations
    assert (gpu.ppo.resets_per_step, base.ppo.resets_per_step) == (64, 0)


def test_scenes_preset_fine_tunes_the_shipped_policy_on_mixed_scenes():
    scenes, base = preset("scenes"), circles_config()
    assert scenes.init_policy == "circles" and len(scenes.stages) == 1
    stage, stage3 = scenes.stages[0], base.stages[2]
    assert (stage.num_robots, stage.min_robots, stage.env) == (
        stage3.num_robots,
        stage3.min_robots,
        stage3.env,
    )
    # Twice stage 3's batch, at a smaller rate.
    assert stage.num_envs == 2 * stage3.num_envs
    others = stage.random_fraction + stage.corridor_fraction + stage.obstacle_fraction
    assert 0 < others < 1 and stage.layout_pool > 0 and stage.lr_scale < stage3.lr_scale
    assert scenes.ppo.total_iterations == stage.iterations == scenes.total_iterations
    assert scenes.validation.scenario == "random" and scenes.selection.candidates == 1
    # A quarter of its environments train under the authors' rules.
    assert 4 * stage.authors_envs == stage.num_envs
    # The policy it starts from fits its network (raises otherwise).
    assert (scenes.network, scenes.kappa) == (base.network, base.kappa)
    selection.initial_policy_params(scenes)


def test_refined_preset_is_the_scenes_fine_tune_twice_more_from_its_result():
    refined, scenes = preset("refined"), preset("scenes")
    assert refined.init_policy == "scenes" and len(refined.stages) == 2
    # The same stage twice for half as long, each on a schedule of its own length, the
    # second restarting the learner from the first's result.
    half = dataclasses.replace(scenes.stages[0], iterations=400)
    assert refined.stages == (half, dataclasses.replace(half, restart_schedule=400))
    assert refined.ppo == dataclasses.replace(scenes.ppo, total_iterations=400)
    assert [s.ppo(refined.ppo).total_iterations for s in refined.stages] == [400, 400]
    assert refined.total_iterations == 800
    same = ("env", "network", "kappa", "selection", "seed")
    assert all(getattr(refined, name) == getattr(scenes, name) for name in same)
    # The same validation, which only monitors: the run hands over its final policy.
    assert scenes.validation.keep == "best"
    assert refined.validation == dataclasses.replace(scenes.validation, keep="final")
    selection.initial_policy_params(refined)


def test_steady_preset_is_one_refined_stage_observing_the_velocity():
    steady, refined = preset("steady"), preset("refined")
    assert steady.init_policy == "refined" and len(steady.stages) == 1
    # The first refined stage with the switch on, in the run's and the stage's env alike.
    stage = refined.stages[0]
    judged = stage.env_params(refined.env).replace(observation_judges_velocity=True)
    assert steady.stages == (dataclasses.replace(stage, env=judged),)
    assert steady.env == refined.env.replace(observation_judges_velocity=True)
    assert steady.env.policy_fields() == {"action_scale": 0.5, "observation_judges_velocity": True}
    same = ("ppo", "network", "kappa", "selection", "validation", "seed")
    assert all(getattr(steady, name) == getattr(refined, name) for name in same)
    assert steady.total_iterations == 400
    selection.initial_policy_params(steady)


def test_with_policy_fields_sets_the_run_and_every_stage_env():
    default = preset("default")
    own = [i for i, stage in enumerate(default.stages) if stage.env is not None]
    assert own and len(own) < len(default.stages)  # both kinds of stage are covered
    judged = default.with_policy_fields(observation_judges_velocity=True, action_scale=0.25)
    for before, after in zip(default.stages, judged.stages, strict=True):
        if before.env is None:
            assert after == before  # inherits the run's env, which carries the fields
        else:
            assert after.env == before.env.replace(
                observation_judges_velocity=True, action_scale=0.25
            )
    assert judged.env == default.env.replace(observation_judges_velocity=True, action_scale=0.25)
    with pytest.raises(ConfigError, match=r"\['dt'\] are not policy fields.*action_scale"):
        default.with_policy_fields(dt=0.2)
    # Set on the run alone, the stage with its own env disagrees: one clear error.
    with pytest.raises(ConfigError, match=r"stages\[2\]\.env\.observation_judges_velocity"):
        dataclasses.replace(default, env=default.env.replace(observation_judges_velocity=False))


def test_unknown_preset():
    with pytest.raises(ConfigError, match=r"unknown preset 'nope'.*default.*paper.*smoke"):
        preset("nope")


def test_preset_overrides():
    config = preset("smoke", seed=7, kappa=3)
    assert (config.seed, config.kappa, config.name) == (7, 3, "smoke")
    assert default_config(name="mine").name == "mine"
    with pytest.raises(TypeError):
        preset("smoke", no_such_field=1)


def test_paper_preset_is_the_authors_setting():
    config = paper_config()
    assert config.network == NetworkConfig.paper()
    assert config.ppo == PPOConfig.paper()
    ppo = config.ppo
    assert (ppo.gamma, ppo.gae_lambda, ppo.clip_eps) == (0.99, 0.97, 0.2)
    assert (ppo.actor_lr, ppo.critic_lr) == (4e-6, 5e-5)
    assert (ppo.policy_iterations, ppo.value_iterations, ppo.target_kl) == (50, 50, 0.01)
    assert ppo.num_envs * ppo.rollout_steps == 450  # T = 450 steps per robot per epoch
    assert [(s.num_robots, s.iterations) for s in config.stages] == [(4, 250), (10, 1500)]
    assert not any(s.random_rotation for s in config.stages)  # starts never re-randomised
    assert all(s.random_fraction == 0.0 for s in config.stages)  # circle only
    assert config.env == EnvParams.train()
    assert (config.env.max_steps, config.env.action_scale, config.kappa) == (150, 0.5, 5)
    assert config.total_iterations == 1750


def test_default_and_smoke_presets():
    default = default_config()
    assert default.ppo.update_mode == "joint" and default.ppo.normalize_advantages
    assert default.ppo.bootstrap_truncation and default.ppo.collision_bootstrap
    assert default.env.observation_judges_velocity
    # Three candidates (seeds 0-2) through stages 1-2, the chosen one through stage 3: a
    # fixed 3,700 iterations, no wall-time cap; each learner's learning-rate schedule
    # spans 4,900 iterations (the circles recipe's shipped run), of which it runs 1,900.
    assert (default.seed, default.selection) == (0, SelectionConfig(candidates=3, stages=2))
    per_learner = sum(s.iterations for s in default.stages)
    assert per_learner == 1900 and default.ppo.total_iterations == 4900
    selection = sum(s.iterations for s in default.stages[:2])
    assert default.total_iterations == per_learner + 2 * selection == 3700
    assert default.max_minutes is None
    assert default.continues(dataclasses.replace(default, max_minutes=60.0))
    # Stages 1-2 on circles; stage 3 on the evaluation's scenes as well, a quarter of its
    # environments under the authors' rules, validated in circle and random crowds.
    assert all(s.shares() == (("circle", 1.0),) for s in default.stages[:2])
    last = default.stages[-1]
    assert (last.random_fraction, last.corridor_fraction, last.obstacle_fraction) == (
        0.3,
        0.15,
        0.15,
    )
    assert last.layout_pool > 0 and 4 * last.authors_envs == last.num_envs
    assert default.validation.scenarios == ("circle", "random")
    # The last stage observes with the evaluation's virtual radius but still counts a
    # collision at the training distance, so it visits states inside its safety margin.
    last_env = last.env_params(default.env)
    assert last_env.safety_margin == EnvParams.evaluation().safety_margin
    assert last_env.safety_margin > default.env.safety_margin
    assert last_env.collision_margin == default.env.collision_margin
    assert last_env.policy_fields() == default.env.policy_fields()
    smoke = smoke_config()
    # A seconds-long run that still walks two stages, validates and checkpoints.
    assert len(smoke.stages) >= 2 and smoke.total_iterations <= 10
    assert smoke.validation.every <= smoke.total_iterations
    assert smoke.checkpoint_every <= smoke.stages[0].iterations
    assert smoke.network.gru_hidden <= 32 and smoke.ppo.num_envs <= 8


def test_circles_preset_is_the_default_before_its_mixed_third_stage():
    circles, default = circles_config(), default_config()
    assert circles.name == "circles" and not circles.ppo.collision_bootstrap
    assert circles.ppo == dataclasses.replace(default.ppo, collision_bootstrap=False)
    assert circles.validation == dataclasses.replace(default.validation, scenario="circle")
    assert all(s.shares() == (("circle", 1.0),) and not s.authors_envs for s in circles.stages)
    assert not any(s.env_params(circles.env).observation_judges_velocity for s in circles.stages)
    assert circles.stages[:2] == default.stages[:2]
    same = ("network", "selection", "kappa", "seed", "total_iterations", "checkpoint_every")
    assert all(getattr(circles, name) == getattr(default, name) for name in same)
    # The shipped circles policy's config is this preset with a 4,000-iteration stage 3
    # and a 60-minute cap: the same floats for the 3,700 iterations both run.
    shipped = read_policy("circles")[1]
    assert shipped.continues(circles) and shipped.extended(0) == shipped
    assert dataclasses.replace(circles.extended(3000), max_minutes=60.0) == shipped


def test_stage_scenarios():
    circle = StageConfig(num_robots=4, circle_radius=3.0, position_jitter=0.1).scenario()
    assert isinstance(circle, CircleScenario)
    assert (circle.num_robots, circle.radius, circle.position_jitter) == (4, 3.0, 0.1)
    assert circle.random_rotation
    random = StageConfig(num_robots=4, random_fraction=1.0, random_size=8.0).scenario()
    assert isinstance(random, RandomScenario) and (random.num_robots, random.size) == (4, 8.0)
    mixed = StageConfig(num_robots=4, random_fraction=0.25).scenario()
    assert isinstance(mixed, MixtureScenario)
    assert [type(s) for s in mixed.scenarios] == [CircleScenario, RandomScenario]
    assert [float(w) for w in mixed.probabilities] == pytest.approx([0.75, 0.25])
    # A layout pool wraps only the random member (drawn lazily: nothing is drawn here).
    assert StageConfig().layout_pool == 0
    pooled = StageConfig(num_robots=4, random_fraction=1.0, layout_pool=64).scenario()
    assert pooled == PooledScenario(RandomScenario(num_robots=4), size=64)
    mixed = StageConfig(num_robots=4, random_fraction=0.25, layout_pool=64).scenario()
    assert [type(s) for s in mixed.scenarios] == [CircleScenario, PooledScenario]
    assert StageConfig(layout_pool=64).scenario() == StageConfig().scenario()  # circle only
    # Parked robots go to the random member only, and a count that parks every robot
    # is refused by name.
    parked = StageConfig(num_robots=4, random_fraction=0.5, random_parked=3, layout_pool=64)
    assert parked.scenario().scenarios[1] == PooledScenario(
        RandomScenario(num_robots=4, parked=3), size=64
    )
    assert parked.describe().endswith("up to 3 random robots parked at the start")
    with pytest.raises(ConfigError, match=r"StageConfig\.random_parked"):
        StageConfig(num_robots=4, random_fraction=0.5, random_parked=4)


def test_stage_scene_mixture():
    stage = StageConfig(
        num_robots=12,
        min_robots=6,
        random_fraction=0.2,
        corridor_fraction=0.1,
        obstacle_fraction=0.3,
        layout_pool=64,
    )
    mixed = stage.scenario()
    assert [float(w) for w in mixed.probabilities] == pytest.approx([0.4, 0.2, 0.1, 0.3])
    circle, random, corridor, obstacles = mixed.scenarios
    assert isinstance(circle, CircleScenario) and circle.min_robots == 6
    assert random == PooledScenario(RandomScenario(num_robots=12), size=64)
    assert corridor == CorridorScenario(num_robots=12, min_robots=6, **RANDOMISED_CORRIDOR)
    assert obstacles == PooledScenario(RandomScenario(12, discs=OBSTACLE_DISCS), size=64)
    assert (mixed.num_segments, mixed.num_discs) == (2, OBSTACLE_DISCS)
    assert stage.describe() == "x6-12: circle 0.4, random 0.2, corridor 0.1, obstacles 0.3"
    # A scene alone, without the circle; members of zero weight are left out.
    only = StageConfig(num_robots=6, corridor_fraction=1.0).scenario()
    assert only == CorridorScenario(num_robots=6, **RANDOMISED_CORRIDOR)
    pair = StageConfig(num_robots=6, obstacle_fraction=0.5).scenario()
    assert [type(s) for s in pair.scenarios] == [CircleScenario, RandomScenario]
    assert pair.scenarios[1].num_discs == OBSTACLE_DISCS
    assert StageConfig(num_robots=10).describe() == "circle x10"
    # A square other than the scenario's own 10 m is named, and only where it is used.
    dense = StageConfig(num_robots=12, random_fraction=0.5, random_size=9.0, layout_pool=64)
    assert dense.describe() == "x12: circle 0.5, random 0.5; a 9 m random square"
    assert dense.scenario().scenarios[1] == PooledScenario(
        RandomScenario(num_robots=12, size=9.0), size=64
    )
    assert StageConfig(num_robots=10, random_size=9.0).describe() == "circle x10"


def test_stage_authors_envs():
    """Some of a stage's environments under the authors' rules: checked against the
    stage's environment count (and shared resets, which have no single environment's
    rules), named in the stage's log line, built per environment by the trainer."""
    stage = StageConfig(num_robots=10, num_envs=8, authors_envs=2)
    assert stage.describe() == "circle x10; 2 envs under the authors' rules"
    TrainConfig(stages=(stage,))
    with pytest.raises(ConfigError, match=r"stages\[0\]\.authors_envs must be at most .* 8"):
        TrainConfig(stages=(dataclasses.replace(stage, authors_envs=9),))
    with pytest.raises(ConfigError, match="resets_per_step = 0"):
        TrainConfig(stages=(stage,), ppo=PPOConfig(resets_per_step=4))
    with pytest.raises(ConfigError, match="authors_envs"):
        StageConfig(authors_envs=-1)
    from rvojax.training.legs import stage_program

    params = stage_program(TrainConfig(stages=(stage,)), 0).env_params
    np.testing.assert_array_equal(params.action_scale, [0.5] * 6 + [1.0] * 2)
    np.testing.assert_array_equal(params.turn_clip_upper_only, [False] * 6 + [True] * 2)


def test_stage_ppo_overrides():
    base = PPOConfig(num_envs=16, actor_lr=1e-3, critic_lr=2e-3, encoder_lr=3e-3)
    assert StageConfig().ppo(base) == base
    tuned = StageConfig(num_envs=64, lr_scale=0.5).ppo(base)
    assert tuned.num_envs == 64
    assert (tuned.actor_lr, tuned.critic_lr, tuned.encoder_lr) == (5e-4, 1e-3, 1.5e-3)
    assert (
        dataclasses.replace(tuned, num_envs=16, actor_lr=1e-3, critic_lr=2e-3, encoder_lr=3e-3)
        == base
    )


def test_a_restarted_stage_has_a_schedule_of_its_own():
    base = PPOConfig(anneal_lr=True, total_iterations=900)
    restarted = StageConfig(iterations=500, restart_schedule=400)
    assert restarted.ppo(base).total_iterations == 400
    assert dataclasses.replace(restarted.ppo(base), total_iterations=900) == base
    assert TrainConfig(stages=(StageConfig(), restarted)).stages[1] == restarted
    # The first stage always starts a fresh learner on the run's schedule.
    with pytest.raises(ConfigError, match=r"stages\[0\]\.restart_schedule must be 0"):
        TrainConfig(stages=(restarted,))


def test_stage_env_overrides():
    base = EnvParams.train()
    assert StageConfig().env_params(base) is base
    own = EnvParams.train(safety_margin=0.2, collision_margin=0.0)
    assert StageConfig(env=own).env_params(base) is own
    config = TrainConfig(env=base, stages=(StageConfig(2, 1), StageConfig(3, 1, env=own)))
    assert from_dict(TrainConfig, to_dict(config)) == config
    with pytest.raises(ConfigError, match=r"stages\[1\]\.env\.action_scale must equal"):
        TrainConfig(env=base, stages=(StageConfig(), StageConfig(env=EnvParams(action_scale=1.0))))
    # The observation's judged velocity is the policy's too: one value in every stage.
    judging = base.replace(observation_judges_velocity=True)
    with pytest.raises(ConfigError, match=r"stages\[1\]\.env\.observation_judges_velocity"):
        TrainConfig(env=judging, stages=(StageConfig(), StageConfig(env=own)))
    stage = StageConfig(env=own.replace(observation_judges_velocity=True))
    assert TrainConfig(env=judging, stages=(StageConfig(), stage)).stages[1] == stage


def test_total_iterations():
    config = TrainConfig(stages=(StageConfig(2, 3), StageConfig(3, 0), StageConfig(4, 5)))
    assert config.total_iterations == 8
    selecting = dataclasses.replace(config, selection=SelectionConfig(candidates=4, stages=1))
    assert selecting.total_iterations == 4 * 3 + 0 + 5
    # Chosen 2 iterations into stage 3: each candidate runs 3 + 0 + 2, the chosen one 5 - 2.
    into_third = dataclasses.replace(config, selection=SelectionConfig(4, 2, extra_iterations=2))
    assert into_third.total_iterations == 4 * (3 + 0 + 2) + (5 - 2)


def test_legs_walk_candidates_then_the_chosen_one():
    stages = (StageConfig(2, 3), StageConfig(3, 4), StageConfig(4, 5))
    assert TrainConfig(stages=stages).legs == (Leg(0, 0), Leg(0, 1), Leg(0, 2))
    config = TrainConfig(stages=stages, selection=SelectionConfig(candidates=2, stages=2))
    assert config.legs == (Leg(0, 0), Leg(0, 1), Leg(1, 0), Leg(1, 1), Leg(None, 2))
    assert from_dict(TrainConfig, to_dict(config)) == config
    # Chosen 2 iterations into stage 3: the candidates stop there, the chosen one goes on.
    config = TrainConfig(stages=stages, selection=SelectionConfig(2, 2, extra_iterations=2))
    assert config.legs == (
        *(Leg(0, 0), Leg(0, 1), Leg(0, 2, 0, 2)),
        *(Leg(1, 0), Leg(1, 1), Leg(1, 2, 0, 2)),
        Leg(None, 2, 2),
    )
    assert [leg.end(stages) for leg in config.legs] == [3, 4, 2, 3, 4, 2, 5]
    assert from_dict(TrainConfig, to_dict(config)) == config
    # A stored config from before selection existed reads as no selection.
    stored = to_dict(TrainConfig(stages=stages))
    del stored["selection"]
    assert from_dict(TrainConfig, stored).selection == SelectionConfig()


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(candidates=0), r"SelectionConfig.candidates.*\[1, 64\]"),
        (dict(candidates=65), "candidates"),
        (dict(candidates=1.5), "candidates"),
        (dict(stages=0), "SelectionConfig.stages"),
        (dict(extra_iterations=-1), r"SelectionConfig.extra_iterations.*\[0, "),
    ],
)
def test_selection_config_validation(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        SelectionConfig(**kwargs)


def test_selection_needs_a_stage_after_it():
    stages = (StageConfig(2, 1), StageConfig(3, 1))
    with pytest.raises(ConfigError, match=r"selection.stages must be in \[1, 1\].*got 2"):
        TrainConfig(stages=stages, selection=SelectionConfig(candidates=2, stages=2))
    with pytest.raises(ConfigError, match=r"stages\[0\].iterations must be >= 1"):
        TrainConfig(
            stages=(StageConfig(2, 0), StageConfig(3, 1)),
            selection=SelectionConfig(candidates=2, stages=1),
        )
    with pytest.raises(ConfigError, match=r"extra_iterations must be in \[0, 0\].*got 1"):
        TrainConfig(stages=stages, selection=SelectionConfig(2, 1, extra_iterations=1))
    # Chosen inside the following stage, the selection stages may be empty.
    TrainConfig(
        stages=(StageConfig(2, 0), StageConfig(3, 2)),
        selection=SelectionConfig(candidates=2, stages=1, extra_iterations=1),
    )
    # Without candidates the field is unused and not checked against the stages.
    TrainConfig(stages=stages, selection=SelectionConfig(candidates=1, stages=5))


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(num_robots=0), "num_robots"),
        (dict(num_robots=2.5), "num_robots"),
        (dict(num_robots=300), "num_robots"),
        (dict(iterations=-1), "iterations"),
        (dict(iterations=1.5), "iterations"),
        (dict(random_fraction=1.5), "random_fraction"),
        (dict(random_fraction=-0.1), "random_fraction"),
        (dict(num_envs=0), "num_envs"),
        (dict(lr_scale=0.0), "lr_scale"),
        (dict(lr_scale=math.inf), "lr_scale"),
        (dict(circle_radius=0.0), "radius"),
        (dict(circle_radius=math.nan), "radius"),
        (dict(position_jitter=-0.1), "position_jitter"),
        (dict(num_robots=40, circle_radius=1.0), "overlap"),
        (dict(min_robots=0), "min_robots"),
        (dict(num_robots=4, min_robots=5), "min_robots"),
        (dict(random_fraction=0.5, random_size=-1.0), "size"),
        (dict(layout_pool=-1), r"StageConfig\.layout_pool"),
        (dict(layout_pool=2.5), r"StageConfig\.layout_pool"),
        (dict(layout_pool=10**6), r"StageConfig\.layout_pool"),
        (dict(corridor_fraction=1.5), r"StageConfig\.corridor_fraction"),
        (dict(obstacle_fraction=-0.5), r"StageConfig\.obstacle_fraction"),
        (dict(random_fraction=0.5, corridor_fraction=0.3, obstacle_fraction=0.3), "at most 1"),
        (dict(num_robots=40, corridor_fraction=0.5), "CorridorScenario.*ranks"),
        (dict(restart_schedule=-1), r"StageConfig\.restart_schedule"),
        (dict(restart_schedule=2.5), r"StageConfig\.restart_schedule"),
    ],
)
def test_stage_config_validation(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        StageConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(every=-1), "every"),
        (dict(episodes=0), "episodes"),
        (dict(episodes=2.5), "episodes"),
        (dict(scenario="corridor"), "scenario"),
        (dict(robots=()), "robots"),
        (dict(robots=(0,)), "robots"),
        (dict(robots=(10, -2)), "robots"),
        (dict(robots=(2.5,)), "robots"),
        (dict(robots=("ten",)), "robots"),
        (dict(seed=-1), "seed"),
        (dict(seed=0.5), "seed"),
        (dict(keep="last"), "keep"),
    ],
)
def test_validation_config_validation(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        ValidationConfig(**kwargs)


def test_validation_config_normalises_robots():
    assert ValidationConfig(robots=[6, 10]).robots == (6, 10)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(stages=()), "stages"),
        (dict(kappa=0), "kappa"),
        (dict(kappa=65), "kappa"),
        (dict(kappa=2.5), "kappa"),
        (dict(checkpoint_every=0), "checkpoint_every"),
        (dict(max_minutes=0.0), "max_minutes"),
        (dict(max_minutes=-5.0), "max_minutes"),
        (dict(max_minutes=math.inf), "max_minutes"),
        (dict(seed=-1), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(seed=2**32), "seed"),
        (dict(init_policy=""), "init_policy"),
        (dict(init_policy=3), "init_policy"),
    ],
)
def test_train_config_validation(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        TrainConfig(**kwargs)


def test_train_config_accepts_lists_of_stages():
    config = TrainConfig(stages=[StageConfig(2, 1)], max_minutes=None)
    assert config.stages == (StageConfig(2, 1),) and config.max_minutes is None


# ---------------------------------------------------------------------------------------
# Every numeric field of every config class: finite and in range, the field named
# ---------------------------------------------------------------------------------------
CONFIG_CLASSES = (
    RewardParams,
    EnvParams,
    PPOConfig,
    NetworkConfig,
    CircleScenario,
    RandomScenario,
    CorridorScenario,
    StageConfig,
    ValidationConfig,
    SelectionConfig,
    TrainConfig,
)


def _number_kind(tp):
    """``"scalar"`` for int/float (or optional) fields, ``"tuple"`` for tuples of ints."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        return _number_kind(options[0]) if len(options) == 1 else None
    if tp in (int, float):
        return "scalar"
    if typing.get_origin(tp) is tuple and typing.get_args(tp)[0] is int:
        return "tuple"
    return None


NUMERIC_FIELDS = [
    pytest.param(cls, field.name, kind, id=f"{cls.__name__}.{field.name}")
    for cls in CONFIG_CLASSES
    for field in dataclasses.fields(cls)
    if (kind := _number_kind(typing.get_type_hints(cls)[field.name]))
]


def test_the_sweep_covers_the_reward_constants():
    ids = {p.id for p in NUMERIC_FIELDS}
    for name in ("free_base", "risk_base", "danger_base", "collision_penalty", "arrival_bonus"):
        assert f"RewardParams.{name}" in ids
    assert {"NetworkConfig.actor_hidden", "TrainConfig.max_minutes"} <= ids
    assert len(ids) > 80


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize(("cls", "name", "kind"), NUMERIC_FIELDS)
def test_every_numeric_field_rejects_non_finite_values(cls, name, kind, value):
    """``--set section.field=nan`` (or inf) fails at construction, naming the field."""
    bad = (value,) if kind == "tuple" else value
    with pytest.raises(ConfigError, match=rf"{cls.__name__}\.{name}\b"):
        cls(**{name: bad})


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        (dict(circle_radius=1e4), r"StageConfig\.circle_radius = .*allowed range"),
        (dict(circle_radius=math.nan), r"StageConfig\.circle_radius"),
        (dict(position_jitter=1e4), r"StageConfig\.position_jitter"),
        # Unused without random episodes, but still a bad value.
        (dict(random_size=math.nan), r"StageConfig\.random_size"),
        (dict(random_size=-1.0), r"StageConfig\.random_size"),
        (dict(num_robots=4, min_robots=5), r"StageConfig\.min_robots"),
        (dict(env="train"), r"StageConfig\.env"),
    ],
)
def test_stage_config_names_its_own_fields(kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        StageConfig(**kwargs)


def test_train_config_max_minutes_is_bounded():
    with pytest.raises(ConfigError, match=r"TrainConfig\.max_minutes = .*allowed range"):
        TrainConfig(max_minutes=1e7)


@pytest.mark.parametrize(
    "name",
    ["", ".", "..", "../../x", "runs/x", "/abs", "a b", "x\\y", "tab\t", "é", "n" * 129, 3, None],
)
def test_train_config_name_is_one_safe_path_component(name):
    """The name becomes ``runs/<name>``: it must stay one directory inside runs/."""
    with pytest.raises(ConfigError, match=r"TrainConfig\.name = .*one path component"):
        TrainConfig(name=name)


@pytest.mark.parametrize("name", ["default", "my-run", "run_1.2", "A.b-c_9", "..x", "n" * 128])
def test_train_config_accepts_safe_names(name):
    assert TrainConfig(name=name).name == name
    assert default_config(name=name).name == name
