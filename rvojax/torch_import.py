"""Import the RL-RVO authors' released PyTorch policy, without PyTorch.

The authors (github hanruihua/rl_rvo_nav, MIT licence) release one trained network,
``pre_trained_model/pre_trained/pre_train.pt``: their ``rnn_ac`` module (a BiGRU of 256
per direction, summed, LayerNorm, actor and critic MLPs 256-256) pickled whole by
``torch.save``. This module reads such a file with NumPy only and maps it onto
:class:`~rvojax.networks.ActorCritic` with :meth:`NetworkConfig.paper
<rvojax.networks.NetworkConfig.paper>`, so the paper's own policy runs in rvojax's
simulator under either condition: the like-for-like reference for every comparison
with the paper's Table III. It ships as the ``authors-pretrained`` policy (``python
eval.py --policy authors-pretrained``).

The mapping is exact: PyTorch's GRU equations are :class:`~rvojax.networks.MaskedGRU`'s
(``w_input = weight_ih.T`` with the gates in PyTorch's ``r, z, n`` order, biases
unchanged), the encoder is shared, and the only rearrangement is the feature order: the
authors concatenate ``[proprio (6), gru (256)]``, rvojax ``[gru, proprio]``, so the
LayerNorm's scale and offset and the rows of both heads' first kernels are permuted
(LayerNorm itself is permutation-equivariant). PyTorch's LayerNorm epsilon is 1e-5,
Flax's 1e-6: actions agree with a NumPy transcription of the authors' forward pass to
1e-4 (tests).

A ``.pt`` file is a zip of a pickle plus raw tensor storages. Unpickling runs code, so
the reader resolves no global but the handful a tensor needs; every other class the
pickle names (the authors' modules, ``torch.nn`` layers, anything else) becomes an inert
record of its attributes, so no code the file names ever runs.

Command line::

    python -m rvojax.torch_import pre_train.pt --out my_policies/authors-pretrained
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from rvojax.config import TrainConfig
from rvojax.networks import NetworkConfig
from rvojax.observation import NEIGHBOUR_DIM, PROPRIO_DIM
from rvojax.policy import CheckpointError, save_policy

_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "BoolStorage": np.bool_,
}


class _Record:
    """Stand-in for any class a checkpoint names: keeps the attributes, runs nothing."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        del args, kwargs

    def __setstate__(self, state: Any) -> None:
        self.__dict__.update(state if isinstance(state, dict) else {"_state": state})


@dataclasses.dataclass(frozen=True)
class _StorageType:
    name: str


def _rebuild_tensor(storage: np.ndarray, offset: int, size: tuple, stride: tuple, *_: Any):
    if not size:  # as_strided refuses an empty shape
        return np.array(storage[offset])
    view = np.lib.stride_tricks.as_strided(
        storage[offset:], shape=size, strides=[s * storage.itemsize for s in stride]
    )
    return np.array(view)


def _record_class(module: str, name: str) -> type:
    return type(name, (_Record,), {"origin": f"{module}.{name}"})


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: Any, archive: zipfile.ZipFile, prefix: str) -> None:
        super().__init__(file)
        self.archive, self.prefix = archive, prefix

    def find_class(self, module: str, name: str) -> Any:
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return lambda data, requires_grad, hooks: data
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "copyreg" and name == "_reconstructor":
            return lambda cls, base, state: cls()
        if module == "builtins" and name == "object":
            return object
        if module == "torch" and name.endswith("Storage"):
            return _StorageType(name)
        return _record_class(module, name)

    def persistent_load(self, pid: Any) -> np.ndarray:
        kind, storage_type, key, _location, _numel = pid
        if kind != "storage" or storage_type.name not in _STORAGE_DTYPES:
            raise pickle.UnpicklingError(f"unsupported tensor storage {pid!r}")
        raw = self.archive.read(f"{self.prefix}/data/{key}")
        return np.frombuffer(raw, _STORAGE_DTYPES[storage_type.name])


def _named_tensors(obj: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """``name -> array`` of a state dict or of a pickled ``nn.Module``'s parameters."""
    if isinstance(obj, dict):
        return {prefix + k: v for k, v in obj.items() if isinstance(v, np.ndarray)}
    out: dict[str, np.ndarray] = {}
    for slot in ("_parameters", "_buffers"):
        for k, v in getattr(obj, slot, {}).items():
            if isinstance(v, np.ndarray):
                out[prefix + k] = v
    for k, child in getattr(obj, "_modules", {}).items():
        out.update(_named_tensors(child, f"{prefix}{k}."))
    return out


def read_torch_checkpoint(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The tensors of a PyTorch zip checkpoint (``torch.save`` of a module or a state
    dict), by their dotted PyTorch names, as NumPy arrays. Raises
    :class:`~rvojax.policy.CheckpointError` naming the file for anything unreadable."""
    file = Path(path)
    try:
        with zipfile.ZipFile(file) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("/data.pkl")]
            if not pickles:
                raise CheckpointError(f"{file}: no data.pkl inside; not a PyTorch checkpoint")
            prefix = pickles[0][: -len("/data.pkl")]
            with archive.open(pickles[0]) as f:
                tensors = _named_tensors(_Unpickler(f, archive, prefix).load())
    except (OSError, zipfile.BadZipFile, pickle.UnpicklingError, EOFError, KeyError) as e:
        raise CheckpointError(f"{file}: unreadable PyTorch checkpoint ({e})") from e
    if not tensors:
        raise CheckpointError(f"{file}: holds no tensors")
    return tensors


def _take(tensors: dict[str, np.ndarray], name: str, shape: tuple[int, ...]) -> np.ndarray:
    if name not in tensors:
        raise CheckpointError(f"the checkpoint has no tensor {name!r}; not the authors' rnn_ac")
    value = np.asarray(tensors[name], np.float32)
    if value.shape != shape:
        raise CheckpointError(f"tensor {name!r} has shape {value.shape}, expected {shape}")
    return value


def authors_params(tensors: dict[str, np.ndarray]) -> dict[str, Any]:
    """Map the authors' ``rnn_ac`` tensors onto ``ActorCritic(NetworkConfig.paper())``
    parameters ``{"params": ...}``. The encoder is read from the actor's reader (the
    authors share one between actor and critic; a checkpoint whose two readers differ
    is refused)."""
    net = NetworkConfig.paper()
    h, width = net.gru_hidden, net.actor_hidden[0]
    features = h + PROPRIO_DIM
    # The authors' feature order is [proprio, gru]; rvojax's is [gru, proprio].
    order = np.r_[PROPRIO_DIM:features, 0:PROPRIO_DIM]
    for name, value in tensors.items():
        if name.startswith("v.rnn_reader."):
            shared = tensors.get("pi.rnn_reader." + name[len("v.rnn_reader.") :])
            if shared is None or not np.array_equal(shared, value):
                raise CheckpointError(f"{name} differs from the actor's; encoder not shared")

    def gru(suffix: str) -> dict[str, np.ndarray]:
        def t(kind: str, shape: tuple[int, ...]) -> np.ndarray:
            return _take(tensors, f"pi.rnn_reader.rnn_net.{kind}_l0{suffix}", shape)

        return {
            "w_input": t("weight_ih", (3 * h, NEIGHBOUR_DIM)).T,
            "b_input": t("bias_ih", (3 * h,)),
            "w_hidden": t("weight_hh", (3 * h, h)).T,
            "b_hidden": t("bias_hh", (3 * h,)),
        }

    def mlp(prefix: str, out: int) -> dict[str, Any]:
        def dense(index: int, n_in: int, n_out: int) -> dict[str, np.ndarray]:
            kernel = _take(tensors, f"{prefix}.{index}.weight", (n_out, n_in)).T
            return {"kernel": kernel, "bias": _take(tensors, f"{prefix}.{index}.bias", (n_out,))}

        first = dense(0, features, width)
        first["kernel"] = first["kernel"][order]
        return {"dense_0": first, "dense_1": dense(2, width, width), "out": dense(4, width, out)}

    layer_norm = {
        "scale": _take(tensors, "pi.rnn_reader.ln.weight", (features,))[order],
        "bias": _take(tensors, "pi.rnn_reader.ln.bias", (features,))[order],
    }
    return {
        "params": {
            "encoder": {
                "forward_gru": gru(""),
                "backward_gru": gru("_reverse"),
                "layer_norm": layer_norm,
            },
            "actor": mlp("pi.net_out", 2),
            "critic": mlp("v.v_net", 1),
            "log_std": _take(tensors, "pi.log_std", (2,)),
        }
    }


def authors_config() -> TrainConfig:
    """The config stored with the imported policy: the paper's network, and rvojax's
    training environment, whose μ = 0.5 and 0.1 m margin are the authors' training
    values (so ``physical`` evaluation uses μ = 0.5 like rvojax's own policies)."""
    return dataclasses.replace(
        TrainConfig(), name="authors-pretrained", network=NetworkConfig.paper()
    )


def import_authors_policy(checkpoint: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Read the authors' ``.pt`` file and write ``out/policy.npz``; returns the file."""
    params = authors_params(read_torch_checkpoint(checkpoint))
    extra = {
        "source": "hanruihua/rl_rvo_nav pre_trained_model (MIT licence)",
        "imported_from": Path(checkpoint).name,
    }
    return save_policy(out, params, authors_config(), extra)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m rvojax.torch_import",
        description="Convert the RL-RVO authors' released PyTorch policy (their "
        "pre_train.pt, a pickled rnn_ac module) into an rvojax policy.npz, without "
        "PyTorch; evaluate it with `python eval.py --policy DIR`.",
    )
    parser.add_argument("checkpoint", help="the authors' .pt file")
    parser.add_argument("--out", required=True, help="output directory for policy.npz")
    args = parser.parse_args(argv)
    try:
        print(import_authors_policy(args.checkpoint, args.out))
    except CheckpointError as e:
        parser.exit(2, f"error: {e}\n")


if __name__ == "__main__":
    main()
