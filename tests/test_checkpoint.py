"""Policies and training checkpoints on disk: exact round trips, every way of naming a
policy, corrupt and mismatched files (CheckpointError naming the path), atomic writes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import CircleScenario, EnvParams, NavigationEnv, Observation
from rvojax import checkpoint as ckpt
from rvojax.checkpoint import (
    POLICY_FILE,
    CheckpointError,
    Policy,
    PolicyController,
    latest_checkpoint_step,
    load_policy,
    read_checkpoint_record,
    read_policy,
    restore_training_checkpoint,
    save_policy,
    save_training_checkpoint,
)
from rvojax.config import default_config, smoke_config
from rvojax.networks import ActorCritic, NetworkConfig, init_params
from rvojax.ppo import PPOConfig, init_runner, init_train_state

CONFIG = smoke_config(kappa=3)


def _flat(tree):
    """``{path: numpy array}`` with PRNG keys as their raw data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out[jax.tree_util.keystr(path)] = np.asarray(leaf)
    return out


def _assert_bitwise_equal(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k].dtype == fb[k].dtype and fa[k].shape == fb[k].shape, k
        assert fa[k].tobytes() == fb[k].tobytes(), k


@pytest.fixture(scope="module")
def params():
    @jax.jit
    def perturbed(key):
        # Off the initial values (which hold many exact zeros and ones).
        leaves, tree = jax.tree.flatten(init_params(CONFIG.network, key, CONFIG.kappa))
        keys = jax.random.split(jax.random.fold_in(key, 1), len(leaves))
        noisy = [x + 0.1 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
        return jax.tree.unflatten(tree, noisy)

    return perturbed(jax.random.key(0))


@pytest.fixture(scope="module")
def obs():
    rng = np.random.default_rng(0)
    mask = rng.random((4, 3, CONFIG.kappa)) < 0.5
    return Observation(
        jnp.asarray(rng.normal(size=(4, 3, 6)), jnp.float32),
        jnp.asarray(rng.normal(size=(4, 3, CONFIG.kappa, 8)) * mask[..., None], jnp.float32),
        jnp.asarray(mask),
    )


@pytest.fixture
def saved(tmp_path, params):
    file = save_policy(tmp_path / "policy_dir", params, CONFIG, extra={"iteration": 7, "x": [1]})
    return tmp_path, file


# ------------------------------------------------------------------ policies


def test_save_read_round_trip(saved, params):
    tmp_path, file = saved
    assert file == tmp_path / "policy_dir" / POLICY_FILE and file.is_file()
    got, config, extra = read_policy(file)
    _assert_bitwise_equal(got, params)
    assert config == CONFIG
    assert extra == {"iteration": 7, "x": [1]}


def test_policy_file_needs_only_numpy(saved, params):
    """The format is plain ``np.load``: a JSON header and one array per parameter."""
    _, file = saved
    with np.load(file, allow_pickle=False) as data:
        header = json.loads(bytes(data["header"]).decode())
        names = sorted(k for k in data.files if k != "header")
        arrays = {k: data[k] for k in names}
    assert header["format"] == ckpt.POLICY_FORMAT and header["config"]["name"] == "smoke"
    assert all(k.startswith("param:params/") for k in names)
    kernel = params["params"]["actor"]["out"]["kernel"]
    np.testing.assert_array_equal(arrays["param:params/actor/out/kernel"], np.asarray(kernel))


def test_load_policy_acts_like_the_network(saved, params, obs):
    tmp_path, _ = saved
    policy = load_policy(tmp_path / "policy_dir")
    assert isinstance(policy, Policy)
    assert policy.config == CONFIG and policy.extra["iteration"] == 7
    assert policy.name == str(tmp_path / "policy_dir")
    network = ActorCritic(CONFIG.network)
    direct = jax.jit(lambda p, o: network.apply(p, o, method=ActorCritic.action_mean))
    want = np.asarray(direct(params, obs))
    got = np.asarray(policy.act(obs))
    assert got.shape == (4, 3, 2)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    # The controller interface ignores key, state and env params.
    controller = policy.controller
    assert isinstance(controller, PolicyController) and controller.name == policy.name
    np.testing.assert_array_equal(np.asarray(controller(None, obs, None, None)), got)
    assert policy.evaluation_params() == EnvParams.evaluation(action_scale=CONFIG.env.action_scale)
    assert policy.evaluation_params(max_steps=10).max_steps == 10


def test_load_policy_by_file_directory_and_run_directory(tmp_path, params):
    run = tmp_path / "run"
    save_policy(run / "best", params, CONFIG, extra={"which": "best"})
    save_policy(run / "final", params, CONFIG, extra={"which": "final"})
    assert load_policy(run).extra["which"] == "best"  # a run directory: its best policy
    assert load_policy(str(run)).extra["which"] == "best"
    assert load_policy(run / "final").extra["which"] == "final"
    assert load_policy(run / "final" / POLICY_FILE).extra["which"] == "final"
    only_final = tmp_path / "unfinished"
    save_policy(only_final / "final", params, CONFIG, extra={"which": "final"})
    assert load_policy(only_final).extra["which"] == "final"


def test_load_policy_relative_path(tmp_path, params, monkeypatch):
    save_policy(tmp_path / "rel", params, CONFIG)
    monkeypatch.chdir(tmp_path)
    assert load_policy("rel").config == CONFIG  # no shipped "rel": the directory


def test_shipped_policies(tmp_path, params, monkeypatch):
    shipped = tmp_path / "policies"
    save_policy(shipped / "demo", params, CONFIG, extra={"shipped": True})
    monkeypatch.setattr(ckpt, "PACKAGE_POLICIES", shipped)
    assert load_policy("demo").extra == {"shipped": True}
    assert ckpt.shipped_policies() == ["demo"]
    with pytest.raises(CheckpointError, match=r"no policy found at 'nope'.*\['demo'\]"):
        load_policy("nope")


def test_shipped_default_comes_from_the_default_preset():
    # README: the shipped policy is what `python train.py` (the default preset) produced.
    policy = load_policy("default")
    assert policy.config == default_config()
    assert "validation" in policy.extra
    assert policy.extra["iteration"] <= policy.config.total_iterations


def test_missing_policy_lists_shipped_names(tmp_path):
    missing = tmp_path / "does" / "not" / "exist"
    names = sorted(d.name for d in ckpt.PACKAGE_POLICIES.glob("*") if (d / POLICY_FILE).is_file())
    with pytest.raises(CheckpointError) as info:
        load_policy(missing)
    message = str(info.value)
    assert str(missing) in message and str(names) in message
    assert "shipped policy name" in message and "best/" in message
    with pytest.raises(CheckpointError):
        load_policy(tmp_path)  # a directory without any policy


def _corrupt_cases(file: Path):
    data = file.read_bytes()
    yield "truncated", data[: len(data) // 2]
    yield "empty", b""
    yield "random", np.random.default_rng(0).bytes(len(data))
    yield "flipped", data[:100] + bytes(b ^ 0xFF for b in data[100:400]) + data[400:]


def test_corrupt_policy_files(saved):
    _, file = saved
    for name, content in list(_corrupt_cases(file)):
        bad = file.parent.parent / name / POLICY_FILE
        bad.parent.mkdir()
        bad.write_bytes(content)
        with pytest.raises(CheckpointError, match="corrupt or unreadable") as info:
            load_policy(bad.parent)
        assert str(bad) in str(info.value), name


def _write_npz(path: Path, header, arrays):
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(arrays)
    if header is not None:
        payload["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    with path.open("wb") as f:
        np.savez(f, **payload)


def test_incompatible_policy_files(tmp_path, saved):
    _, file = saved
    with np.load(file) as data:
        header = json.loads(bytes(data["header"]).decode())
        arrays = {k: data[k] for k in data.files if k != "header"}
    cases = {
        "no_header": (None, arrays, "corrupt or unreadable"),
        "future_format": ({**header, "format": 99}, arrays, "policy format 99"),
        "unknown_field": (
            {**header, "config": {**header["config"], "warp": 9}},
            arrays,
            r"incompatible config.*'warp'",
        ),
        "bad_value": (
            {**header, "config": {**header["config"], "kappa": 0}},
            arrays,
            "incompatible config.*kappa",
        ),
        "missing_param": (
            header,
            {k: v for k, v in arrays.items() if not k.endswith("log_std")},
            r"do not match.*missing \['params/log_std'\]",
        ),
        "extra_param": (header, {**arrays, "param:params/ghost": np.zeros(3)}, "unexpected"),
        "wrong_shape": (
            header,
            {**arrays, "param:params/log_std": np.zeros(3, np.float32)},
            "wrong shapes",
        ),
    }
    for name, (head, arrs, pattern) in cases.items():
        path = tmp_path / name / POLICY_FILE
        _write_npz(path, head, arrs)
        with pytest.raises(CheckpointError, match=pattern) as info:
            read_policy(path)
        assert str(path) in str(info.value), name


def test_params_that_do_not_fit_the_config(tmp_path, params):
    other = smoke_config(kappa=3, network=NetworkConfig(gru_hidden=4, actor_hidden=(8,)))
    file = save_policy(tmp_path / "mismatch", params, other)
    with pytest.raises(CheckpointError, match="parameters do not match") as info:
        load_policy(file)
    assert str(file) in str(info.value)


def test_atomic_policy_write(tmp_path, params, monkeypatch):
    directory = tmp_path / "atomic"
    save_policy(directory, params, CONFIG, extra={"v": 1})
    save_policy(directory, params, CONFIG, extra={"v": 2})  # overwrite in place
    assert sorted(os.listdir(directory)) == [POLICY_FILE]
    assert read_policy(directory)[2] == {"v": 2}
    before = (directory / POLICY_FILE).read_bytes()

    def broken_savez(f, **arrays):
        f.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(ckpt.np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        save_policy(directory, params, CONFIG, extra={"v": 3})
    monkeypatch.undo()
    # The failed write left neither a temp file nor a damaged policy.
    assert sorted(os.listdir(directory)) == [POLICY_FILE]
    assert (directory / POLICY_FILE).read_bytes() == before
    assert read_policy(directory)[2] == {"v": 2}


# ------------------------------------------------------------------ training checkpoints


ENV = NavigationEnv(CircleScenario(num_robots=2), kappa=CONFIG.kappa)
PPO = PPOConfig(num_envs=3)


def _runner(params, seed):
    runner = jax.jit(lambda ts, k: init_runner(ENV, EnvParams.train(), PPO, ts, k, 11))(
        init_train_state(PPO, params), jax.random.key(seed)
    )
    return runner.replace(train_state=runner.train_state.replace(iteration=jnp.int32(seed)))


@pytest.fixture(scope="module")
def runners(params):
    return _runner(params, 5), _runner(jax.tree.map(lambda x: x * 2.0, params), 9)


def test_runner_has_keys_and_empty_arrays(runners):
    runner, _ = runners
    leaves = jax.tree.leaves(runner)
    assert any(jnp.issubdtype(x.dtype, jax.dtypes.prng_key) for x in leaves)
    assert any(x.size == 0 for x in leaves)  # no segments, no discs
    assert runner.env_state.segment.shape == (3, 0, 2, 2)


def test_training_checkpoint_round_trip(tmp_path, runners):
    runner, template = runners
    record = {"config": {"seed": 1}, "stage": 1, "stage_iteration": 0, "wall_s": 1.5}
    directory = tmp_path / "checkpoints"
    save_training_checkpoint(directory, 4, runner, record)
    assert latest_checkpoint_step(directory) == 4
    assert read_checkpoint_record(directory) == (4, record)
    restored, got_record = restore_training_checkpoint(directory, template)
    assert got_record == record
    _assert_bitwise_equal(restored, runner)  # not the template's values
    assert jax.random.key_impl(restored.key) == jax.random.key_impl(runner.key)
    # The restored key draws the same numbers.
    np.testing.assert_array_equal(
        jax.random.uniform(restored.key, (4,)), jax.random.uniform(runner.key, (4,))
    )
    # Orbax's temporary directories are gone; the saved step is committed.
    assert sorted(os.listdir(directory)) == ["4"]
    assert not [p for p in directory.rglob("*") if "tmp" in p.name.lower()]


def test_restored_runner_reuses_compiled_programs(tmp_path, runners):
    """A restored runner has the same jit signature as a fresh one (uncommitted arrays of
    the same types), so resuming does not recompile the training step."""
    runner, template = runners
    save_training_checkpoint(tmp_path / "c", 1, runner, {})
    restored, _ = restore_training_checkpoint(tmp_path / "c", template)
    step = jax.jit(lambda r: r.replace(env_steps=r.env_steps + 1))
    step(template)
    step(restored)
    assert step._cache_size() == 1
    signature = lambda x: (x.dtype, x.shape, getattr(x, "weak_type", None), x.committed)
    for a, b in zip(jax.tree.leaves(template), jax.tree.leaves(restored), strict=True):
        assert signature(a) == signature(b)


def test_training_checkpoints_keep_the_latest_two(tmp_path, runners):
    runner, template = runners
    directory = tmp_path / "checkpoints"
    for step in (1, 2, 3):
        later = runner.replace(env_steps=jnp.int32(100 * step))
        save_training_checkpoint(directory, step, later, {"step": step})
    assert sorted(os.listdir(directory)) == ["2", "3"]
    restored, record = restore_training_checkpoint(directory, template)
    assert record == {"step": 3} and int(restored.env_steps) == 300


def test_training_checkpoint_of_an_older_state_format_is_refused(tmp_path, runners, monkeypatch):
    """A checkpoint written before the optimiser-state layout changed (format 1, or no
    format field at all) is refused by name, not restored into the wrong leaves."""
    import rvojax.checkpoint as checkpoint

    runner, template = runners
    monkeypatch.setattr(checkpoint, "TRAINING_STATE_FORMAT", 1)
    save_training_checkpoint(tmp_path / "old", 3, runner, {"stage": 0})
    monkeypatch.setattr(checkpoint, "TRAINING_STATE_FORMAT", 2)
    with pytest.raises(CheckpointError, match=r"training-state format 1.*format 2"):
        read_checkpoint_record(tmp_path / "old")
    with pytest.raises(CheckpointError, match="training-state format 1"):
        restore_training_checkpoint(tmp_path / "old", template)


def test_missing_and_corrupt_training_checkpoints(tmp_path, runners):
    runner, template = runners
    assert latest_checkpoint_step(tmp_path / "none") is None
    with pytest.raises(CheckpointError, match="no training checkpoint found"):
        read_checkpoint_record(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no training checkpoint found"):
        restore_training_checkpoint(tmp_path / "empty", template)
    # A template of another shape (other num_envs): incompatible, named as such.
    directory = tmp_path / "checkpoints"
    save_training_checkpoint(directory, 2, runner, {"a": 1})
    other = jax.jit(
        lambda ts, k: init_runner(ENV, EnvParams.train(), PPOConfig(num_envs=2), ts, k)
    )(runner.train_state, jax.random.key(0))
    with pytest.raises(CheckpointError, match="incompatible") as info:
        restore_training_checkpoint(directory, other)
    assert str(directory) in str(info.value)
    # Damaged state files.
    for path in (directory / "2" / "state").rglob("*"):
        if path.is_file() and path.stat().st_size > 0 and "METADATA" not in path.name:
            path.write_bytes(b"\0" * path.stat().st_size)
    with pytest.raises(CheckpointError):
        restore_training_checkpoint(directory, template)
