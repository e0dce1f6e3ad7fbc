"""The policy's batched ``act`` as an ONNX model (``act.onnx``), for ONNX Runtime, TensorRT
or any other ONNX consumer on a robot.

The graph is built node by node from the arrays of ``params.npz``
(:func:`rvojax.export.artifacts.actor_arrays`) and computes what
``rvojax.networks.ActorCritic.action_mean`` computes, with the same operations in the
same order:

* each GRU direction is unrolled over the ``kappa`` neighbour slots (the forward one in
  slot order, the backward one in reverse) with PyTorch's gate equations, and a masked
  slot leaves the state as it is (``Where``), as ``MaskedGRU`` does, so any mask
  pattern gives the JAX policy's result;
* the summed final states, concatenated with ``proprio``, go through flax's LayerNorm
  (the "fast" variance ``E[x^2] - E[x]^2`` clipped at zero, epsilon 1e-6), the actor
  MLP and ``tanh``.

Inputs ``proprio (batch, 6)`` float32, ``neighbours (batch, kappa, 8)`` float32,
``neighbour_mask (batch, kappa)`` bool; output ``action (batch, 2)`` float32, with
``batch`` symbolic. Opset 17 and IR version 8, which ONNX Runtime has read since 1.14:
a robot's older runtime loads it. The model holds nothing but standard operators and
its weights (no custom ops, no functions).

The ``onnx`` package builds it and ``onnxruntime`` runs the export check; both come
with ``pip install 'rvojax[onnx]'`` and neither is needed by anything else in rvojax.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from rvojax import runtime
from rvojax.runtime import ExportError

ONNX_FILE = "act.onnx"
OPSET = 17
IR_VERSION = 8
# The NumPy runtime's constants, so that the three implementations share them: flax's
# gelu (its tanh approximation) and LayerNorm epsilon.
_GELU_C = runtime._GELU_C
_LAYER_NORM_EPSILON = runtime._LAYER_NORM_EPSILON


def _require(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ExportError(
            f"act.onnx needs the {module} package: pip install 'rvojax[onnx]'"
        ) from None


class _Graph:
    """Nodes and initializers with generated names: ``op`` adds a node and returns its
    output's name, ``const`` adds a float32 (or int64) initializer and returns its name."""

    def __init__(self, onnx: Any):
        self.onnx, self.nodes, self.initializers = onnx, [], []
        self._count = 0

    def _name(self, hint: str) -> str:
        self._count += 1
        return f"{hint}_{self._count}"

    def const(self, value: Any, hint: str = "c") -> str:
        array = np.asarray(value)
        array = array.astype(np.int64 if array.dtype.kind in "iu" else np.float32)
        name = self._name(hint)
        self.initializers.append(self.onnx.numpy_helper.from_array(array, name))
        return name

    def op(self, op_type: str, *inputs: str, output: str | None = None, **attrs: Any) -> str:
        output = output or self._name(op_type.lower())
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), [output], **attrs))
        return output


def _gru(g: _Graph, arrays: dict[str, np.ndarray], direction: str, kappa: int) -> str:
    """One masked GRU direction over the slots: ``(batch, H)`` final state's name."""
    prefix = f"encoder/{direction}_gru"
    w_input, b_input = arrays[f"{prefix}/w_input"], arrays[f"{prefix}/b_input"]
    w_hidden, b_hidden = arrays[f"{prefix}/w_hidden"], arrays[f"{prefix}/b_hidden"]
    h_dim = w_hidden.shape[0]
    gates = [slice(i * h_dim, (i + 1) * h_dim) for i in range(3)]  # r, z, n
    # Every slot's input projection of each gate, (batch, kappa, H), before the recurrence.
    projected = [
        g.op("Add", g.op("MatMul", "neighbours", g.const(w_input[:, s])), g.const(b_input[s]))
        for s in gates
    ]
    w_gate = [g.const(w_hidden[:, s], f"{direction}_w_hidden") for s in gates]
    b_gate = [g.const(b_hidden[s], f"{direction}_b_hidden") for s in gates]
    one, zero, axis_1 = g.const(1.0), g.const(0.0), g.const([1])
    slots = list(range(kappa))
    h = None  # the zero state
    for k in reversed(slots) if direction == "backward" else slots:
        index = g.const(k)
        x_r, x_z, x_n = (g.op("Gather", p, index, axis=1) for p in projected)
        if h is None:  # the first recurrent product is just the bias
            h_r, h_z, h_n = b_gate
        else:
            recurrent = zip(w_gate, b_gate, strict=True)
            h_r, h_z, h_n = (g.op("Add", g.op("MatMul", h, w), b) for w, b in recurrent)
        r = g.op("Sigmoid", g.op("Add", x_r, h_r))
        z = g.op("Sigmoid", g.op("Add", x_z, h_z))
        n = g.op("Tanh", g.op("Add", x_n, g.op("Mul", r, h_n)))
        new_h = g.op("Mul", g.op("Sub", one, z), n)
        if h is not None:
            new_h = g.op("Add", new_h, g.op("Mul", z, h))
        live = g.op("Unsqueeze", g.op("Gather", "neighbour_mask", index, axis=1), axis_1)
        h = g.op("Where", live, new_h, zero if h is None else h)
    return h


def _activation(g: _Graph, x: str, activation: str) -> str:
    if activation == "relu":
        return g.op("Relu", x)
    if activation == "tanh":
        return g.op("Tanh", x)
    if activation == "elu":
        return g.op("Elu", x, alpha=1.0)
    if activation == "gelu":
        cube = g.op("Mul", g.op("Mul", x, x), x)
        inner = g.op("Mul", g.const(_GELU_C), g.op("Add", x, g.op("Mul", g.const(0.044715), cube)))
        half = g.op("Mul", g.const(0.5), g.op("Add", g.const(1.0), g.op("Tanh", inner)))
        return g.op("Mul", x, half)
    raise ValueError(f"activation {activation!r} has no ONNX form here")


def _layer_norm(g: _Graph, x: str, scale: np.ndarray, bias: np.ndarray) -> str:
    mean = g.op("ReduceMean", x, axes=[-1], keepdims=1)
    mean_sq = g.op("ReduceMean", g.op("Mul", x, x), axes=[-1], keepdims=1)
    variance = g.op("Max", g.op("Sub", mean_sq, g.op("Mul", mean, mean)), g.const(0.0))
    inverse = g.op("Reciprocal", g.op("Sqrt", g.op("Add", variance, g.const(_LAYER_NORM_EPSILON))))
    scaled = g.op("Mul", g.op("Sub", x, mean), g.op("Mul", inverse, g.const(scale)))
    return g.op("Add", scaled, g.const(bias))


def build_onnx_model(
    arrays: dict[str, np.ndarray], activation: str, kappa: int, doc: str = ""
) -> Any:
    """The ``onnx.ModelProto`` of ``act`` for the actor's ``arrays`` (``params.npz``'s
    names), the MLP's hidden ``activation`` and ``kappa`` neighbour slots."""
    onnx = _require("onnx")
    g = _Graph(onnx)
    h = g.op("Add", _gru(g, arrays, "forward", kappa), _gru(g, arrays, "backward", kappa))
    x = g.op("Concat", h, "proprio", axis=-1)
    x = _layer_norm(g, x, arrays["encoder/layer_norm/scale"], arrays["encoder/layer_norm/bias"])
    layers = sum(name.startswith("actor/layers/") and name.endswith("/kernel") for name in arrays)
    for i in range(layers):
        if i:
            x = _activation(g, x, activation)
        kernel, bias = arrays[f"actor/layers/{i}/kernel"], arrays[f"actor/layers/{i}/bias"]
        x = g.op("Add", g.op("MatMul", x, g.const(kernel)), g.const(bias))
    g.op("Tanh", x, output="action")

    helper, F = onnx.helper, onnx.TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("proprio", F, ["batch", 6]),
        helper.make_tensor_value_info("neighbours", F, ["batch", kappa, 8]),
        helper.make_tensor_value_info("neighbour_mask", onnx.TensorProto.BOOL, ["batch", kappa]),
    ]
    outputs = [helper.make_tensor_value_info("action", F, ["batch", 2])]
    graph = helper.make_graph(g.nodes, "rvojax_act", inputs, outputs, g.initializers, doc)
    model = helper.make_model(
        graph,
        producer_name="rvojax",
        opset_imports=[helper.make_opsetid("", OPSET)],
        ir_version=IR_VERSION,
    )
    onnx.checker.check_model(model, full_check=True)
    return model


def onnx_session(model: Any, threads: int | None = None) -> Any:
    """An ``onnxruntime.InferenceSession`` on the CPU of ``model``: the path of an
    ``act.onnx`` or a serialized model's bytes; ``threads`` caps its thread pools
    (None: ONNX Runtime's default, one thread per core)."""
    ort = _require("onnxruntime")
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = options.inter_op_num_threads = threads
    model = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def run_onnx(session: Any, proprio: Any, neighbours: Any, neighbour_mask: Any) -> np.ndarray:
    """``action (batch, 2)`` of :func:`onnx_session`'s model on a batch of observations."""
    feeds = {
        "proprio": np.asarray(proprio, np.float32),
        "neighbours": np.asarray(neighbours, np.float32),
        "neighbour_mask": np.asarray(neighbour_mask, bool),
    }
    return session.run(["action"], feeds)[0]
