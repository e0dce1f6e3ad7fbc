"""Export (rvojax.export): ``python -m rvojax.export POLICY OUT_DIR`` and
:func:`export_policy` write the directory the NumPy runtime and ``jax.export`` read, with
a ``policy.json`` that records every simulator constant generically; the StableHLO
artifact and the ONNX model have a symbolic batch and the ONNX model is standard ONNX
that ONNX Runtime runs as the JAX policy acts; bad output directories are one
``error:`` line.

The actions of the three implementations on simulated episodes are compared in
tests/test_runtime.py, which drives robots through the runtime."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import re
import shutil

import jax
import numpy as np
import pytest

import rvojax
from rvojax import runtime
from rvojax.config import smoke_config
from rvojax.env import EnvParams
from rvojax.export import (
    ONNX_FILE,
    STABLEHLO_FILE,
    build_onnx_model,
    export_policy,
    load_stablehlo,
    main,
    onnx_session,
    run_onnx,
)
from rvojax.export.artifacts import actor_arrays, sample_observations
from rvojax.networks import NetworkConfig, init_params
from rvojax.observation import Observation
from rvojax.policy import load_policy, policy_from_params, resolve_policy_path
from rvojax.serialization import to_dict

FILES = sorted([runtime.POLICY_JSON, runtime.PARAMS_FILE, STABLEHLO_FILE, runtime.RUNTIME_FILE])
FILES_WITH_ONNX = sorted([*FILES, ONNX_FILE])


@pytest.fixture(scope="module")
def policy():
    return load_policy("default")


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """``python -m rvojax.export default OUT_DIR --onnx`` in-process: ``(out_dir,
    summary)``."""
    out = tmp_path_factory.mktemp("export") / "out"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(["default", str(out), "--onnx"]) == 0
    return out, json.loads(stdout.getvalue())


@pytest.fixture(scope="module")
def meta(cli_run):
    return json.loads((cli_run[0] / runtime.POLICY_JSON).read_text())


def test_cli_writes_the_directory_and_checks_it(cli_run):
    out, summary = cli_run
    assert sorted(p.name for p in out.iterdir()) == FILES_WITH_ONNX
    assert summary["files"] == FILES_WITH_ONNX
    # Its own check: the NumPy runtime and the artifacts act as the JAX policy does.
    errors = summary["max_abs_action_difference"]
    assert set(errors) == {"numpy", "numpy_single", "stablehlo", "onnx"}
    assert max(errors.values()) <= 1e-5  # batched, one at a time, StableHLO, ONNX
    assert (out / runtime.RUNTIME_FILE).read_bytes() == open(runtime.__file__, "rb").read()


def test_policy_json_records_the_policy_and_every_constant(meta, policy):
    assert meta["format"] == runtime.FORMAT and meta["format_version"] == runtime.FORMAT_VERSION
    assert meta["rvojax_version"] == rvojax.__version__
    assert meta["source"]["sha256"] == runtime.sha256_file(resolve_policy_path("default"))
    assert meta["network"] == to_dict(policy.config.network)
    assert meta["kappa"] == policy.config.kappa == 5
    # Every EnvParams field, whatever fields it has: serialized over dataclasses.fields.
    assert list(meta["env_params"]) == [f.name for f in dataclasses.fields(EnvParams)]
    assert meta["env_params"] == to_dict(policy.evaluation_params())
    assert meta["env_defaults"] == to_dict(EnvParams())
    assert meta["training_env_params"] == to_dict(policy.config.env)
    assert meta["robot"] == {"body_radius": 0.2}
    observation = meta["observation"]
    assert observation["proprio"]["fields"] == list(runtime.PROPRIO_FIELDS)
    assert observation["neighbours"]["fields"] == list(runtime.NEIGHBOUR_FIELDS)
    assert observation["neighbours"]["shape"] == ["batch", 5, 8]
    assert observation["neighbour_mask"] == {
        "shape": ["batch", 5],
        "dtype": "bool",
        "description": "true where a neighbour slot holds a neighbour",
    }


def test_params_are_plain_arrays_of_the_actor(cli_run, meta, policy):
    with np.load(cli_run[0] / runtime.PARAMS_FILE, allow_pickle=False) as archive:
        shapes = {name: list(archive[name].shape) for name in archive.files}
        assert all(archive[name].dtype == np.float32 for name in archive.files)
    assert shapes == meta["params"]["arrays"]
    network = policy.config.network
    expected = runtime.expected_param_shapes(network.gru_hidden, network.actor_hidden)
    assert shapes == {name: list(shape) for name, shape in expected.items()}
    assert meta["params"]["count"] == sum(int(np.prod(s)) for s in shapes.values())
    assert not any("critic" in name for name in shapes)  # the action needs no critic


def test_stablehlo_has_a_symbolic_batch(cli_run, meta):
    out = cli_run[0]
    exported = load_stablehlo(out)
    assert [str(a.shape) for a in exported.in_avals] == [
        "(batch, 6)",
        "(batch, 5, 8)",
        "(batch, 5)",
    ]
    assert set(meta["stablehlo"]["platforms"]) == set(exported.platforms) >= {"cpu"}
    assert meta["stablehlo"]["symbolic_dimensions"] == ["batch"]
    # The export's own check ran it on 64 observations; another batch size here.
    args = sample_observations(5, count=7, seed=2)
    actions = np.asarray(exported.call(*args))
    assert actions.shape == (7, 2)
    assert np.abs(actions - runtime.load(out).act(*args)).max() <= 1e-5


def test_onnx_model_is_standard_onnx_with_a_symbolic_batch(cli_run, meta):
    import onnx

    out = cli_run[0]
    model = onnx.load(out / ONNX_FILE)
    onnx.checker.check_model(model, full_check=True)
    assert [(o.domain, o.version) for o in model.opset_import] == [("", 17)]
    assert model.ir_version == 8 and not model.functions  # standard operators only
    shapes = {
        v.name: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in (*model.graph.input, *model.graph.output)
    }
    assert shapes == {
        "proprio": ["batch", 6],
        "neighbours": ["batch", 5, 8],
        "neighbour_mask": ["batch", 5],
        "action": ["batch", 2],
    }
    assert meta["onnx"]["file"] == ONNX_FILE and meta["onnx"]["opset"] == 17
    assert meta["files"][ONNX_FILE]["sha256"] == runtime.sha256_file(out / ONNX_FILE)
    session = onnx_session(out / ONNX_FILE)
    for count in (1, 7):  # other batch sizes than the export check's 64
        args = sample_observations(5, count=count, seed=3)
        assert np.abs(run_onnx(session, *args) - runtime.load(out).act(*args)).max() <= 1e-5


@pytest.mark.parametrize("activation", ["elu", "gelu"])
def test_onnx_model_of_the_other_activations(activation):
    """The MLP activations the default policy does not use, against the JAX policy, on
    observations with gaps in their masks (not only padding first)."""
    config = smoke_config(
        kappa=4,
        network=NetworkConfig(gru_hidden=8, actor_hidden=(16, 12), activation=activation),
    )
    tiny = policy_from_params(config, _random_params(config, seed=1), name="in-memory")
    proprio, neighbours, mask = sample_observations(4, count=32, seed=4)
    mask = np.random.default_rng(5).random(mask.shape) < 0.6
    model = build_onnx_model(actor_arrays(tiny), activation, kappa=4)
    session = onnx_session(model.SerializeToString())
    reference = np.asarray(
        tiny.act(Observation(*map(jax.numpy.asarray, (proprio, neighbours, mask))))
    )
    assert np.abs(run_onnx(session, proprio, neighbours, mask) - reference).max() <= 1e-5


def test_the_onnx_export_without_its_packages_is_one_clear_error(tmp_path, capsys, monkeypatch):
    import importlib

    real = importlib.import_module

    def without_onnx(name, *args, **kwargs):
        if name == "onnx":
            raise ImportError("No module named 'onnx'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(importlib, "import_module", without_onnx)
    code, err = _cli(["default", str(tmp_path / "out"), "--onnx"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "act.onnx needs the onnx package: pip install 'rvojax[onnx]'" in err
    assert not (tmp_path / "out").exists()  # nothing written before the error


def _random_params(config, seed: int = 0):
    """Parameters of ``config.network`` drawn with NumPy (no initialiser to compile)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: init_params(config.network, jax.random.key(0), config.kappa))
    return jax.tree.map(lambda x: rng.normal(0.0, 0.5, x.shape).astype(np.float32), shapes)


def test_a_tiny_network_with_separate_encoders(tmp_path):
    """Another architecture (separate encoders, tanh, kappa 3) from in-memory
    parameters: exported and checked, with no source file to hash."""
    config = smoke_config(
        kappa=3,
        network=NetworkConfig(
            gru_hidden=8,
            actor_hidden=(16, 12),
            critic_hidden=(4,),
            shared_encoder=False,
            activation="tanh",
        ),
    )
    tiny = policy_from_params(config, _random_params(config), name="in-memory")
    out = export_policy(tiny, tmp_path / "tiny", env_params=EnvParams.evaluation(), onnx=True)
    meta = json.loads((out / runtime.POLICY_JSON).read_text())
    assert meta["source"]["sha256"] is None and meta["kappa"] == 3
    assert runtime.load(out).network.activation == "tanh"


def test_reexport_replaces_an_earlier_export(cli_run, tmp_path, policy):
    out = shutil.copytree(cli_run[0], tmp_path / "again")
    (out / "__pycache__").mkdir()  # left by importing rvojax_runtime from there
    params = policy.evaluation_params(sensing_range=3.0)
    export_policy(policy, out, env_params=params, check=False)  # without --onnx
    assert runtime.load(out).constants.sensing_range == np.float32(3.0)
    # The earlier act.onnx is gone: it was not this export's, and it is not listed.
    assert sorted(p.name for p in out.iterdir() if p.name != "__pycache__") == FILES


def _cli(argv, capsys) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


BAD_OUT_DIRS = {
    "a file": (lambda p: p.write_text("x"), "exists and is not a directory"),
    "foreign files": (
        lambda p: (p.mkdir(), (p / "thesis.tex").write_text("x")),
        r"holds files that are not an export's \(\['thesis.tex'\]\)",
    ),
}


@pytest.mark.parametrize("case", list(BAD_OUT_DIRS))
def test_unusable_output_directories(tmp_path, capsys, case):
    make, message = BAD_OUT_DIRS[case]
    out = tmp_path / "out"
    make(out)
    code, err = _cli(["default", str(out)], capsys)
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1
    assert re.search(message, err), err


def test_unknown_policy(tmp_path, capsys):
    code, err = _cli(["no-such-policy", str(tmp_path / "out")], capsys)
    assert code == 2 and "no policy found at 'no-such-policy'" in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_missing_arguments(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["default"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.startswith("error: ")
