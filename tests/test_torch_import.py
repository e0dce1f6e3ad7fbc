"""The authors'-checkpoint importer: a torch-free reader of ``torch.save`` files, and the
mapping of the authors' ``rnn_ac`` onto ``ActorCritic`` checked against an independent
NumPy transcription of the authors' forward pass (PyTorch's GRU and LayerNorm
equations, their ``[proprio, gru]`` feature order)."""

from __future__ import annotations

import collections
import io
import os
import pickle
import sys
import types
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import torch_import as ti
from rvojax.observation import Observation
from rvojax.policy import CheckpointError, load_policy, policy_from_params

H, F = 256, 262


def authors_tensors(seed: int = 0) -> dict[str, np.ndarray]:
    """Random tensors with the names and shapes of the authors' rnn_ac state."""
    rng = np.random.default_rng(seed)

    def t(*shape):
        return rng.normal(0.0, 0.2, shape).astype(np.float32)

    gru = {}
    for sfx in ("", "_reverse"):
        gru |= {
            f"weight_ih_l0{sfx}": t(3 * H, 8),
            f"weight_hh_l0{sfx}": t(3 * H, H) * 0.3,
            f"bias_ih_l0{sfx}": t(3 * H),
            f"bias_hh_l0{sfx}": t(3 * H),
        }
    reader = {f"rnn_net.{k}": v for k, v in gru.items()}
    reader |= {"ln.weight": 1 + t(F), "ln.bias": t(F)}
    out = {"pi.log_std": np.float32([-1.1, -1.2])}
    for head in ("pi", "v"):
        out |= {f"{head}.rnn_reader.{k}": v for k, v in reader.items()}
    for head, n_out in (("pi.net_out", 2), ("v.v_net", 1)):
        for i, (n_in, n) in zip((0, 2, 4), ((F, H), (H, H), (H, n_out)), strict=True):
            out |= {f"{head}.{i}.weight": t(n, n_in) * 0.2, f"{head}.{i}.bias": t(n)}
    return out


def reference_action(tensors, proprio: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """The authors' actor on one robot, written from PyTorch's documented equations."""
    w = {k: v.astype(np.float64) for k, v in tensors.items()}

    def sigmoid(x):
        return 1.0 / (1.0 + np.exp(-x))

    def gru(sequence, sfx):
        g = f"pi.rnn_reader.rnn_net.{{}}_l0{sfx}"
        h = np.zeros(H)
        for x in sequence:
            gi = w[g.format("weight_ih")] @ x + w[g.format("bias_ih")]
            gh = w[g.format("weight_hh")] @ h + w[g.format("bias_hh")]
            r = sigmoid(gi[:H] + gh[:H])
            z = sigmoid(gi[H : 2 * H] + gh[H : 2 * H])
            n = np.tanh(gi[2 * H :] + r * gh[2 * H :])
            h = (1 - z) * n + z * h
        return h

    hidden = gru(neighbours, "") + gru(neighbours[::-1], "_reverse")
    f = np.concatenate([proprio, hidden])
    f = (f - f.mean()) / np.sqrt(f.var() + 1e-5)
    f = f * w["pi.rnn_reader.ln.weight"] + w["pi.rnn_reader.ln.bias"]
    x = np.maximum(w["pi.net_out.0.weight"] @ f + w["pi.net_out.0.bias"], 0.0)
    x = np.maximum(w["pi.net_out.2.weight"] @ x + w["pi.net_out.2.bias"], 0.0)
    return np.tanh(w["pi.net_out.4.weight"] @ x + w["pi.net_out.4.bias"])


class _Storage:
    def __init__(self, key: str, numel: int) -> None:
        self.key, self.numel = key, numel


@pytest.fixture
def fake_torch(monkeypatch):
    """Just enough of a ``torch`` module for pickle to write references to it."""
    torch = types.ModuleType("torch")
    utils = types.ModuleType("torch._utils")

    def _rebuild_tensor_v2(*args):
        raise AssertionError("never called while writing")

    _rebuild_tensor_v2.__module__ = "torch._utils"
    _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
    utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    storage_type = type("FloatStorage", (), {"__module__": "torch", "__qualname__": "FloatStorage"})
    torch.FloatStorage, torch._utils = storage_type, utils
    monkeypatch.setitem(sys.modules, "torch", torch)
    monkeypatch.setitem(sys.modules, "torch._utils", utils)
    return torch


def write_checkpoint(path, obj, torch) -> None:
    """``torch.save``'s zip layout: ``archive/data.pkl`` plus one raw file per storage."""
    storages: dict[str, np.ndarray] = {}

    class Writer(pickle.Pickler):
        def persistent_id(self, obj):
            if isinstance(obj, _Storage):
                return ("storage", torch.FloatStorage, obj.key, "cpu", obj.numel)
            return None

        def reducer_override(self, obj):
            if not isinstance(obj, np.ndarray):
                return NotImplemented
            key = str(len(storages))
            storages[key] = np.ascontiguousarray(obj, np.float32)
            stride = tuple(s // 4 for s in storages[key].strides)
            args = (_Storage(key, obj.size), 0, obj.shape, stride, False, collections.OrderedDict())
            return torch._utils._rebuild_tensor_v2, args

    buffer = io.BytesIO()
    Writer(buffer, protocol=2).dump(obj)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/data.pkl", buffer.getvalue())
        for key, array in storages.items():
            archive.writestr(f"archive/data/{key}", array.tobytes())


def test_reader_returns_a_state_dicts_tensors(tmp_path, fake_torch):
    weight = np.arange(6, dtype=np.float32).reshape(2, 3)
    tensors = {"a.weight": weight, "b": np.array(7, np.float32)}
    state = collections.OrderedDict(tensors)
    state["a.weight_t"] = tensors["a.weight"].T  # a non-contiguous view
    write_checkpoint(tmp_path / "m.pt", state, fake_torch)
    got = ti.read_torch_checkpoint(tmp_path / "m.pt")
    assert set(got) == {"a.weight", "b", "a.weight_t"}
    np.testing.assert_array_equal(got["a.weight"], tensors["a.weight"])
    np.testing.assert_array_equal(got["a.weight_t"], tensors["a.weight"].T)
    assert got["b"].shape == () and got["b"] == 7  # a 0-d tensor


def test_reader_walks_a_pickled_module_without_importing_its_classes(
    tmp_path, fake_torch, monkeypatch
):
    authors = types.ModuleType("authors_policy")
    module_type = type("rnn_ac", (), {"__module__": "authors_policy", "__qualname__": "rnn_ac"})
    authors.rnn_ac = module_type
    monkeypatch.setitem(sys.modules, "authors_policy", authors)
    child, root = module_type(), module_type()
    child.__dict__.update(_parameters={"weight": np.ones((2, 2), np.float32)}, _modules={})
    root.__dict__.update(_parameters={"log_std": np.float32([-1, -1])}, _modules={"pi": child})
    write_checkpoint(tmp_path / "m.pt", root, fake_torch)
    monkeypatch.delitem(sys.modules, "authors_policy")  # the reader must not need it
    got = ti.read_torch_checkpoint(tmp_path / "m.pt")
    assert set(got) == {"log_std", "pi.weight"}
    assert "authors_policy" not in sys.modules


class _Exploit:
    def __reduce__(self):
        return os.system, ("touch EXPLOITED",)


def test_reader_never_calls_what_the_file_names(tmp_path, fake_torch, monkeypatch):
    monkeypatch.chdir(tmp_path)
    state = collections.OrderedDict(w=np.ones(2, np.float32), x=_Exploit())
    write_checkpoint(tmp_path / "m.pt", state, fake_torch)
    assert set(ti.read_torch_checkpoint(tmp_path / "m.pt")) == {"w"}
    assert not (tmp_path / "EXPLOITED").exists()


@pytest.mark.parametrize("content", [b"not a zip", None])
def test_reader_names_the_file_it_cannot_read(tmp_path, content):
    path = tmp_path / "bad.pt"
    if content is None:
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("archive/other", b"")
    else:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"bad\.pt"):
        ti.read_torch_checkpoint(path)


def test_mapping_matches_the_authors_forward_pass(tmp_path):
    tensors = authors_tensors()
    policy = policy_from_params(ti.authors_config(), ti.authors_params(tensors))
    rng = np.random.default_rng(1)
    for count in (0, 1, 3, 5):
        proprio = rng.normal(size=6)
        neighbours = rng.normal(size=(count, 8))
        slots = np.zeros((5, 8))
        slots[5 - count :] = neighbours
        obs = Observation(
            proprio=jnp.asarray(proprio[None], jnp.float32),
            neighbours=jnp.asarray(slots[None], jnp.float32),
            neighbour_mask=jnp.asarray((np.arange(5) >= 5 - count)[None]),
        )
        ours = np.asarray(policy.act(obs))[0]
        np.testing.assert_allclose(ours, reference_action(tensors, proprio, neighbours), atol=1e-4)


def test_mapping_refuses_a_foreign_checkpoint():
    tensors = authors_tensors()
    with pytest.raises(CheckpointError, match=r"pi\.net_out\.2\.weight"):
        ti.authors_params({k: v for k, v in tensors.items() if k != "pi.net_out.2.weight"})
    tensors["pi.net_out.0.weight"] = np.zeros((256, 100), np.float32)
    with pytest.raises(CheckpointError, match=r"pi.net_out.0.weight.*\(256, 100\)"):
        ti.authors_params(tensors)
    tensors = authors_tensors()
    tensors["v.rnn_reader.ln.bias"] = tensors["v.rnn_reader.ln.bias"] + 1
    with pytest.raises(CheckpointError, match="not shared"):
        ti.authors_params(tensors)


def test_cli_writes_a_loadable_policy(tmp_path, fake_torch, capsys):
    write_checkpoint(
        tmp_path / "pre_train.pt", collections.OrderedDict(authors_tensors()), fake_torch
    )
    ti.main([str(tmp_path / "pre_train.pt"), "--out", str(tmp_path / "authors-pretrained")])
    assert capsys.readouterr().out.strip().endswith("policy.npz")
    policy = load_policy(tmp_path / "authors-pretrained")
    assert policy.config.network.gru_hidden == 256
    assert policy.extra["imported_from"] == "pre_train.pt"


def test_shipped_authors_policy_is_the_paper_network():
    policy = load_policy("authors-pretrained")
    assert policy.config.network == ti.authors_config().network
    assert policy.config.env.action_scale == 0.5


def test_python_dash_m_help_and_a_clear_error(tmp_path):
    import subprocess

    run = [sys.executable, "-m", "rvojax.torch_import"]
    proc = subprocess.run([*run, "--help"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "--out" in proc.stdout and "PyTorch" in proc.stdout
    (tmp_path / "x.pt").write_bytes(b"junk")
    proc = subprocess.run(
        [*run, str(tmp_path / "x.pt"), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "x.pt" in proc.stderr
    assert not (tmp_path / "o").exists()
