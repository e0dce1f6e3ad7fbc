"""Policies (rvojax.policy): the inference function, exact round trips of policy files,
every way of naming a policy, corrupt and mismatched files (CheckpointError naming the
path), atomic writes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import EnvParams, Observation, ppo
from rvojax import policy as pol
from rvojax.config import circles_config, default_config, preset, smoke_config
from rvojax.networks import ActorCritic, NetworkConfig
from rvojax.policy import (
    POLICY_FILE,
    CheckpointError,
    Policy,
    PolicyController,
    load_policy,
    make_inference_fn,
    policy_from_params,
    read_policy,
    save_policy,
)

CONFIG = smoke_config(kappa=3)


@pytest.fixture(scope="module")
def params(make_perturbed_params):
    return make_perturbed_params(CONFIG.network, CONFIG.kappa)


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


def test_save_read_round_trip(saved, params, assert_bitwise_equal):
    tmp_path, file = saved
    assert file == tmp_path / "policy_dir" / POLICY_FILE and file.is_file()
    got, config, extra = read_policy(file)
    assert_bitwise_equal(got, params)
    assert config == CONFIG
    assert extra == {"iteration": 7, "x": [1]}


def test_policy_file_needs_only_numpy(saved, params):
    """The format is plain ``np.load``: a JSON header and one array per parameter."""
    _, file = saved
    with np.load(file, allow_pickle=False) as data:
        header = json.loads(bytes(data["header"]).decode())
        names = sorted(k for k in data.files if k != "header")
        arrays = {k: data[k] for k in names}
    assert header["format"] == pol.POLICY_FORMAT and header["config"]["name"] == "smoke"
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
    # The same traced function jitted on its own: equal up to XLA's fusion choices.
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(policy.act_fn(policy.params, obs)), got, atol=1e-6)
    # The controller interface ignores key, state and env params.
    controller = policy.controller
    assert isinstance(controller, PolicyController) and controller.name == policy.name
    np.testing.assert_allclose(np.asarray(controller(None, obs, None, None)), got, atol=1e-6)
    assert policy.evaluation_params() == EnvParams.evaluation(action_scale=CONFIG.env.action_scale)
    assert policy.evaluation_params(max_steps=10).max_steps == 10
    # Every field the policy was trained for comes with it (EnvParams.policy_fields).
    judging = smoke_config(kappa=3, env=EnvParams(observation_judges_velocity=True))
    assert policy_from_params(judging, policy.params).evaluation_params() == EnvParams.evaluation(
        action_scale=CONFIG.env.action_scale, observation_judges_velocity=True
    )


def test_sampling_controller_draws_the_training_gaussian(saved, obs):
    """``sample=True``: ``mean + exp(log_std) N(0, 1)`` from the key, the draw the trainer
    acts with (:func:`rvojax.ppo.sample_action`); the mean controller ignores the key."""
    tmp_path, _ = saved
    policy = load_policy(tmp_path / "policy_dir")
    mean = np.asarray(policy.act(obs))
    sampler = PolicyController(policy.act_fn, policy.params, "s", sample=True)
    key = jax.random.key(3)
    got = np.asarray(jax.jit(sampler)(key, obs, None, None))
    sigma = np.exp(np.asarray(policy.params["params"]["log_std"]))
    want = mean + sigma * np.asarray(jax.random.normal(key, mean.shape))
    np.testing.assert_allclose(got, want, atol=1e-6)
    network = ActorCritic(CONFIG.network)
    trained, _, _ = ppo.sample_action(network, policy.params, obs, key)
    np.testing.assert_allclose(got, np.asarray(trained), atol=1e-6)
    assert np.abs(got - mean).max() > 1e-3  # log_std -1 on this network: sigma 0.37
    other = np.asarray(jax.jit(sampler)(jax.random.key(4), obs, None, None))
    assert np.abs(other - got).max() > 1e-3
    np.testing.assert_array_equal(np.asarray(jax.jit(sampler)(key, obs, None, None)), got)
    mean_controller = policy.controller
    np.testing.assert_allclose(np.asarray(mean_controller(key, obs, None, None)), mean, atol=1e-6)


def test_inference_fn_is_pure_and_shared_per_architecture(params, obs):
    """One function per architecture, taking the parameters as an argument: equal
    configs share it, it traces under jit/vmap with other parameters, and its value
    depends on the parameters passed, not on any captured ones."""
    act = make_inference_fn(CONFIG.network)
    assert make_inference_fn(NetworkConfig(**vars(CONFIG.network))) is act
    doubled = jax.tree.map(lambda x: 2.0 * x, params)
    batched = jax.jit(jax.vmap(act, in_axes=(None, 0)))
    np.testing.assert_allclose(
        np.asarray(batched(doubled, obs)), np.asarray(jax.jit(act)(doubled, obs)), atol=1e-6
    )
    assert not np.allclose(np.asarray(act(doubled, obs)), np.asarray(act(params, obs)))
    assert np.all(np.abs(np.asarray(act(params, obs))) <= 1.0)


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
    monkeypatch.setattr(pol, "PACKAGE_POLICIES", shipped)
    assert load_policy("demo").extra == {"shipped": True}
    assert pol.shipped_policies() == ["demo"]
    with pytest.raises(CheckpointError, match=r"no policy found at 'nope'.*\['demo'\]"):
        load_policy("nope")


def test_shipped_default_comes_from_the_default_preset():
    # README: the shipped policy is what `python train.py --seed S` (the default preset
    # at one of the seeds of its spread) produced: its best checkpoint by validation.
    policy = load_policy("default")
    assert policy.config == default_config(seed=policy.config.seed)
    assert "validation" in policy.extra
    assert policy.extra["iteration"] <= policy.config.total_iterations


def test_shipped_circles_comes_from_the_circles_preset():
    # Its run had a longer stage 3 and a 60-minute cap: the same floats up to the
    # preset's 3,700 iterations, and its best checkpoint lies within them.
    policy = load_policy("circles")
    circles = circles_config()
    assert policy.config.continues(circles)
    assert policy.config == circles.extended(3000, max_minutes=60.0)
    assert policy.extra["iteration"] <= circles.total_iterations


@pytest.mark.parametrize("name", ["scenes", "refined", "steady"])
def test_shipped_fine_tunes_come_from_their_presets(name):
    # README: each fine-tune ships the policy `python train.py --preset NAME` hands over
    # (its best checkpoint, or its final one with validation.keep = "final") from the
    # shipped policy it names, stored with that preset's config field for field.
    policy = load_policy(name)
    assert policy.config == preset(name)
    assert load_policy(policy.config.init_policy).config.network == policy.config.network
    if policy.config.validation.keep == "final":
        assert policy.extra == {"iteration": policy.config.total_iterations, "candidate": 0}
    else:
        assert policy.extra["iteration"] <= policy.config.total_iterations


def test_missing_policy_lists_shipped_names(tmp_path):
    missing = tmp_path / "does" / "not" / "exist"
    names = sorted(d.name for d in pol.PACKAGE_POLICIES.glob("*") if (d / POLICY_FILE).is_file())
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

    monkeypatch.setattr(pol.np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        save_policy(directory, params, CONFIG, extra={"v": 3})
    monkeypatch.undo()
    # The failed write left neither a temp file nor a damaged policy.
    assert sorted(os.listdir(directory)) == [POLICY_FILE]
    assert (directory / POLICY_FILE).read_bytes() == before
    assert read_policy(directory)[2] == {"v": 2}


def _saved_arrays(file: Path):
    with np.load(file) as data:
        header = json.loads(bytes(data["header"]).decode())
        arrays = {k: data[k] for k in data.files if k != "header"}
    return header, arrays


@pytest.mark.parametrize(
    "value, pattern",
    [
        (np.nan, "holds NaN or infinite"),
        (np.inf, "holds NaN or infinite"),
        ("int32", "dtype int32, expected a real floating type"),
        ("complex64", "dtype complex64, expected a real floating type"),
        ("bool", "dtype bool, expected a real floating type"),
    ],
)
def test_garbage_parameters_are_refused_naming_the_array(tmp_path, saved, value, pattern):
    _, file = saved
    header, arrays = _saved_arrays(file)
    name = "param:params/actor/out/kernel"
    kernel = arrays[name]
    if isinstance(value, str):
        arrays[name] = kernel.astype(value)
    else:
        arrays[name] = np.where(np.arange(kernel.size).reshape(kernel.shape) == 3, value, kernel)
    path = tmp_path / "garbage" / POLICY_FILE
    _write_npz(path, header, arrays)
    with pytest.raises(CheckpointError, match=pattern) as info:
        read_policy(path)
    message = str(info.value)
    assert "params/actor/out/kernel" in message and str(path) in message
    assert "\n" not in message


def test_float64_parameters_load_as_the_networks_dtype(tmp_path, saved, params):
    _, file = saved
    header, arrays = _saved_arrays(file)
    path = tmp_path / "f64" / POLICY_FILE
    _write_npz(path, header, {k: v.astype(np.float64) for k, v in arrays.items()})
    got, _, _ = read_policy(path)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(params), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # float32 -> 64 -> 32


def test_random_bytes_are_not_called_pickled_data(tmp_path):
    bad = tmp_path / "random" / POLICY_FILE
    bad.parent.mkdir()
    bad.write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(CheckpointError, match=r"not an \.npz archive") as info:
        read_policy(bad)
    assert "pickle" not in str(info.value)


def test_shapes_are_checked_before_any_data_is_read(tmp_path, saved, monkeypatch):
    """A parameter declared far larger than its network needs (a small compressed file
    can declare gigabytes) is refused from its .npy header alone."""
    _, file = saved
    header, arrays = _saved_arrays(file)
    arrays["param:params/log_std"] = np.zeros((64, 1024, 1024), np.float32)  # 256 MB of zeros
    path = tmp_path / "bomb" / POLICY_FILE
    path.parent.mkdir()
    with path.open("wb") as f:
        np.savez_compressed(
            f, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays
        )
    assert path.stat().st_size < 2_000_000
    read = []
    original = pol._npy_data
    monkeypatch.setattr(pol, "_npy_data", lambda a, m: read.append(m) or original(a, m))
    with pytest.raises(CheckpointError, match=r"wrong shapes.*params/log_std"):
        read_policy(path)
    assert all("param:" not in m for m in read)  # only the JSON header was read


def test_a_json_list_header_is_one_clear_error(tmp_path, saved):
    _, file = saved
    _, arrays = _saved_arrays(file)
    path = tmp_path / "list" / POLICY_FILE
    _write_npz(path, [1, 2, 3], arrays)
    with pytest.raises(CheckpointError, match="header is a JSON list"):
        read_policy(path)


def test_policy_files_are_readable_by_others_and_leftovers_are_removed(tmp_path, params):
    directory = tmp_path / "perm"
    # What a writer killed outright between creating and renaming its temp file leaves.
    (directory).mkdir()
    (directory / ".policy-killed.npz").write_bytes(b"")
    file = save_policy(directory, params, CONFIG)
    assert sorted(os.listdir(directory)) == [POLICY_FILE]
    mask = os.umask(0o022)
    os.umask(mask)
    assert file.stat().st_mode & 0o777 == 0o666 & ~mask
