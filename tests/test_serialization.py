"""Config <-> plain dict / JSON round trips, field-name and type validation, and the
``--set FIELD=VALUE`` parser (``replace_path``)."""

from __future__ import annotations

import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rvojax import ConfigError, EnvParams, RewardParams
from rvojax.config import PRESETS, StageConfig, TrainConfig, ValidationConfig, preset
from rvojax.networks import NetworkConfig
from rvojax.ppo import PPOConfig
from rvojax.serialization import from_dict, replace_path, replace_paths, to_dict

JSON_SCALARS = (str, int, float, bool, type(None))


def _assert_plain(tree):
    """Only dicts with string keys, lists and JSON scalars."""
    if isinstance(tree, dict):
        assert all(isinstance(k, str) for k in tree)
        for v in tree.values():
            _assert_plain(v)
    elif isinstance(tree, list):
        for v in tree:
            _assert_plain(v)
    else:
        assert isinstance(tree, JSON_SCALARS), type(tree)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip(name):
    config = preset(name)
    data = to_dict(config)
    _assert_plain(data)
    assert from_dict(TrainConfig, data) == config
    text = json.dumps(data)
    again = from_dict(TrainConfig, json.loads(text))
    assert again == config
    assert json.dumps(to_dict(again)) == text  # stable: same JSON twice
    assert isinstance(again.stages, tuple) and isinstance(again.network.actor_hidden, tuple)


def test_rich_config_round_trips():
    config = TrainConfig(
        name="rich",
        seed=12,
        env=EnvParams.evaluation(
            action_scale=1.0, reset_on_collision=False, reward=RewardParams(collision_penalty=-5.0)
        ),
        network=NetworkConfig(
            gru_hidden=7, actor_hidden=(), critic_hidden=(5, 3), shared_encoder=False
        ),
        ppo=PPOConfig(update_mode="paper", target_kl=None, max_grad_norm=None, reward_scale=0.1),
        stages=(
            StageConfig(num_robots=3, iterations=0, min_robots=2, num_envs=5, lr_scale=0.5),
            StageConfig(num_robots=4, iterations=2, random_fraction=0.3, position_jitter=0.05),
        ),
        validation=ValidationConfig(every=0, episodes=3, robots=(3, 5), scenario="random"),
        kappa=3,
        checkpoint_every=7,
        max_minutes=None,
    )
    data = json.loads(json.dumps(to_dict(config)))
    assert data["max_minutes"] is None and data["ppo"]["target_kl"] is None
    assert data["stages"][0]["min_robots"] == 2 and data["network"]["actor_hidden"] == []
    assert from_dict(TrainConfig, data) == config


@given(
    seed=st.integers(0, 2**32 - 1),
    lr=st.floats(1e-7, 1.0),
    widths=st.lists(st.integers(1, 512), max_size=3),
    stages=st.lists(
        st.tuples(st.integers(1, 8), st.integers(0, 50), st.booleans()), min_size=1, max_size=3
    ),
    minutes=st.none() | st.floats(0.01, 1e4),
    dt=st.floats(0.01, 1.0),
)
def test_round_trip_property(seed, lr, widths, stages, minutes, dt):
    config = TrainConfig(
        seed=seed,
        env=EnvParams(dt=dt),
        network=NetworkConfig(actor_hidden=tuple(widths)),
        ppo=PPOConfig(actor_lr=lr),
        stages=tuple(StageConfig(n, it, random_rotation=rot) for n, it, rot in stages),
        max_minutes=minutes,
    )
    assert from_dict(TrainConfig, json.loads(json.dumps(to_dict(config)))) == config


def test_to_dict_scalars():
    assert to_dict(np.float32(1.5)) == 1.5 and type(to_dict(np.float32(1.5))) is float
    assert to_dict(np.int64(3)) == 3 and type(to_dict(np.int64(3))) is int
    assert to_dict(jnp.asarray(2.0)) == 2.0 and type(to_dict(jnp.asarray(2.0))) is float
    assert to_dict((1, (2, 3))) == [1, [2, 3]]
    # EnvParams holding array leaves (as after a jax transformation) still serialise.
    params = EnvParams(dt=jnp.asarray(0.05), max_steps=np.int32(40))
    data = to_dict(params)
    _assert_plain(data)
    restored = from_dict(EnvParams, data)
    assert restored.max_steps == 40 and type(restored.max_steps) is int
    assert restored.replace(dt=0.05) == EnvParams(dt=0.05, max_steps=40)
    assert restored.dt == pytest.approx(0.05) and type(restored.dt) is float


def test_missing_fields_take_defaults():
    assert from_dict(TrainConfig, {}) == TrainConfig()
    partial = from_dict(TrainConfig, {"seed": 3, "ppo": {"num_envs": 8}})
    assert partial.seed == 3 and partial.ppo == PPOConfig(num_envs=8)


@pytest.mark.parametrize(
    ("data", "pattern"),
    [
        ({"bogus": 1}, r"TrainConfig: unknown field\(s\) \['bogus'\]"),
        ({"ppo": {"num_envs": 8, "lr": 1.0}}, r"TrainConfig\.ppo: unknown field\(s\) \['lr'\]"),
        ({"stages": [{"num_robots": 2}, {"robots": 3}]}, r"TrainConfig\.stages\[1\].*'robots'"),
        ({"env": {"reward": {"alpha": 1}}}, r"TrainConfig\.env\.reward.*'alpha'"),
        ({"network": 5}, r"TrainConfig\.network must be a mapping"),
        ({"stages": {"num_robots": 2}}, r"TrainConfig\.stages must be a list"),
        ({"kappa": "5"}, r"TrainConfig\.kappa must be an integer"),
        ({"kappa": 2.5}, r"TrainConfig\.kappa must be an integer"),
        ({"kappa": True}, r"TrainConfig\.kappa must be an integer"),
        ({"env": {"reset_on_collision": "yes"}}, r"TrainConfig\.env\.reset_on_collision"),
        ({"ppo": {"actor_lr": "fast"}}, r"TrainConfig\.ppo\.actor_lr must be a number"),
        ({"network": {"actor_hidden": [8, "x"]}}, r"TrainConfig\.network\.actor_hidden\[1\]"),
        ({"name": 3}, r"TrainConfig\.name must be a string"),
        ({"max_minutes": "soon"}, r"TrainConfig\.max_minutes must be a number"),
        ({"stages": [{"num_robots": "ten"}]}, r"TrainConfig\.stages\[0\]\.num_robots"),
        ({"ppo": {"num_envs": 0}}, r"PPOConfig\.num_envs"),  # values are validated too
    ],
)
def test_from_dict_rejects(data, pattern):
    with pytest.raises(ConfigError, match=pattern):
        from_dict(TrainConfig, data)
    with pytest.raises(ConfigError):
        from_dict(TrainConfig, "not a dict")


def test_from_dict_converts_numbers():
    config = from_dict(TrainConfig, {"kappa": 4.0, "ppo": {"actor_lr": 1}, "max_minutes": 2})
    assert config.kappa == 4 and type(config.kappa) is int
    assert config.ppo.actor_lr == 1.0 and type(config.ppo.actor_lr) is float
    assert config.max_minutes == 2.0 and type(config.max_minutes) is float


# ------------------------------------------------------------------ replace_path


BASE = preset("smoke")


def _leaves(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            out.update(_leaves(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


@pytest.mark.parametrize(
    ("path", "text", "get", "expected"),
    [
        ("seed", "3", lambda c: c.seed, 3),
        ("name", "my-run", lambda c: c.name, "my-run"),
        ("kappa", "4", lambda c: c.kappa, 4),
        ("ppo.actor_lr", "1e-4", lambda c: c.ppo.actor_lr, 1e-4),
        ("ppo.num_envs", "8", lambda c: c.ppo.num_envs, 8),
        ("ppo.normalize_advantages", "false", lambda c: c.ppo.normalize_advantages, False),
        ("ppo.normalize_advantages", "False", lambda c: c.ppo.normalize_advantages, False),
        ("ppo.anneal_lr", "1", lambda c: c.ppo.anneal_lr, True),
        ("ppo.anneal_lr", "TRUE", lambda c: c.ppo.anneal_lr, True),
        ("ppo.target_kl", "none", lambda c: c.ppo.target_kl, None),
        ("ppo.max_grad_norm", "null", lambda c: c.ppo.max_grad_norm, None),
        ("ppo.target_kl", "0.05", lambda c: c.ppo.target_kl, 0.05),
        ("max_minutes", "None", lambda c: c.max_minutes, None),
        ("max_minutes", "2.5", lambda c: c.max_minutes, 2.5),
        ("env.reset_on_collision", "0", lambda c: c.env.reset_on_collision, False),
        ("env.dt", "0.05", lambda c: c.env.dt, 0.05),
        ("env.reward.collision_penalty", "-2", lambda c: c.env.reward.collision_penalty, -2.0),
        ("network.actor_hidden", "[64, 32]", lambda c: c.network.actor_hidden, (64, 32)),
        ("network.critic_hidden", "[]", lambda c: c.network.critic_hidden, ()),
        ("validation.robots", "[6, 10]", lambda c: c.validation.robots, (6, 10)),
    ],
)
def test_replace_path_parses(path, text, get, expected):
    config = replace_path(BASE, path, text)
    value = get(config)
    assert value == expected and type(value) is type(expected)
    # Exactly that field changed (if it differed from the preset).
    before, after = _leaves(to_dict(BASE)), _leaves(to_dict(config))
    assert set(before) == set(after)
    assert {k for k in before if before[k] != after[k]} <= {path}


def test_replace_path_stages_json():
    config = replace_path(
        BASE,
        "stages",
        '[{"num_robots": 10, "iterations": 100}, {"num_robots": 4, "iterations": 3, '
        '"random_fraction": 0.5, "min_robots": 2}]',
    )
    assert config.stages == (
        StageConfig(num_robots=10, iterations=100),
        StageConfig(num_robots=4, iterations=3, random_fraction=0.5, min_robots=2),
    )
    assert config.total_iterations == 103
    # A whole section as JSON: missing fields take their defaults.
    section = replace_path(BASE, "ppo", '{"num_envs": 2, "update_mode": "paper"}')
    assert section.ppo == PPOConfig(num_envs=2, update_mode="paper")


def test_replace_path_sets_one_stage_by_index():
    config = replace_paths(BASE, [("stages.1.iterations", "7"), ("stages.0.lr_scale", "0.5")])
    assert config.stages == (
        dataclasses.replace(BASE.stages[0], lr_scale=0.5),
        dataclasses.replace(BASE.stages[1], iterations=7),
    )
    # A stage's own env section is reached through its index too.
    staged = replace_path(BASE, "stages.1.env.dt", "0.05")
    assert staged.stages[1].env == BASE.stages[1].env.replace(dt=0.05)
    assert staged.stages[0] == BASE.stages[0]
    # Stages set whole, then one of them: the index applies to the new tuple.
    whole = replace_paths(BASE, [("stages", '[{"num_robots": 3}]'), ("stages.0.iterations", "9")])
    assert whole.stages == (StageConfig(num_robots=3, iterations=9),)


def test_replace_paths_checks_related_fields_on_their_final_values():
    # respawn needs reset_on_collision=False: alone it is refused, with it in either order
    # it is accepted.
    with pytest.raises(ConfigError, match=r"EnvParams\.respawn needs reset_on_collision"):
        replace_path(BASE, "env.respawn", "true")
    pair = [("env.respawn", "true"), ("env.reset_on_collision", "false")]
    for items in (pair, pair[::-1]):
        env = replace_paths(BASE, items).env
        assert env.respawn is True and env.reset_on_collision is False
    # Later items win; a section set whole drops the earlier items inside it and takes
    # the later ones on top.
    config = replace_paths(
        BASE,
        [
            ("ppo.num_envs", "3"),
            ("ppo.epochs", "2"),
            ("ppo", '{"num_envs": 2}'),
            ("ppo.minibatches", "1"),
            ("seed", "4"),
            ("seed", "5"),
        ],
    )
    assert config.ppo == PPOConfig(num_envs=2, minibatches=1) and config.seed == 5
    assert replace_paths(BASE, []) == BASE


def test_replace_path_python_values():
    assert replace_path(BASE, "ppo.num_envs", 16).ppo.num_envs == 16
    assert replace_path(BASE, "network", NetworkConfig()).network == NetworkConfig()
    assert replace_path(BASE, "max_minutes", None).max_minutes is None


@pytest.mark.parametrize(
    ("path", "text", "pattern"),
    [
        ("bogus", "1", r"TrainConfig has no field 'bogus'"),
        ("ppo.bogus", "1", r"PPOConfig has no field 'bogus'"),
        ("env.reward.bogus", "1", r"RewardParams has no field 'bogus'"),
        ("seed.x", "1", r"TrainConfig\.seed is a value"),
        ("seed", "three", r"TrainConfig\.seed: cannot parse 'three'"),
        ("seed", "1.5", r"TrainConfig\.seed"),
        ("kappa", "none", r"TrainConfig\.kappa"),  # not optional
        ("ppo.actor_lr", "fast", r"PPOConfig\.actor_lr"),
        ("ppo.anneal_lr", "maybe", r"PPOConfig\.anneal_lr"),
        ("ppo.num_envs", "0", r"PPOConfig\.num_envs = 0 is outside"),
        ("ppo.update_mode", "sgd", r"PPOConfig\.update_mode"),
        ("network.actor_hidden", "[64,", r"NetworkConfig\.actor_hidden: cannot parse"),
        ("network.actor_hidden", '["a"]', r"NetworkConfig\.actor_hidden\[0\] must be an integer"),
        ("stages", '[{"num_robots": 2, "bogus": 1}]', r"TrainConfig\.stages\[0\].*'bogus'"),
        ("stages", '[{"num_robots": 0}]', r"StageConfig\.num_robots = 0"),
        ("stages", "[]", r"stages must not be empty"),
        ("stages", '{"num_robots": 2}', r"TrainConfig\.stages must be a list"),
        ("stages.2.iterations", "1", r"TrainConfig\.stages has 2 entries.*INDEX 0-1"),
        ("stages.-1.iterations", "1", r"TrainConfig\.stages has 2 entries"),
        ("stages.first.iterations", "1", r"TrainConfig\.stages has 2 entries"),
        ("stages.0", "{}", r"TrainConfig\.stages has 2 entries"),
        ("stages.0.bogus", "1", r"StageConfig has no field 'bogus'"),
        ("stages.0.iterations", "-1", r"StageConfig\.iterations"),
        ("validation.robots", "[0]", r"ValidationConfig\.robots"),
        ("max_minutes", "inf", r"max_minutes"),
        ("env.dt", "nan", r"EnvParams\.dt"),
    ],
)
def test_replace_path_rejects(path, text, pattern):
    with pytest.raises(ConfigError, match=pattern):
        replace_path(BASE, path, text)


def test_replace_path_keeps_nan_out_of_floats():
    assert math.isfinite(replace_path(BASE, "env.dt", "1e-2").env.dt)
