"""NumPy-only runtime of an exported RL-RVO policy: load it, act, and drive one robot.

This module imports nothing but NumPy and the standard library, so the directory that
``python -m rvojax.export POLICY OUT_DIR`` writes (docs/deployment.md) runs on a robot's
computer without JAX. The export copies this file into that directory as
``rvojax_runtime.py``::

    import rvojax_runtime as rt               # or: from rvojax import runtime as rt
    policy = rt.load("OUT_DIR")               # every file checked before any is used
    action = policy.act(proprio, neighbours, mask)        # (..., 2), the JAX policy's
    controller = rt.Controller(policy)
    v, omega = controller.step(position, heading, velocity, goal,
                               neighbour_position=..., neighbour_velocity=...)

Three layers, each usable alone:

* :func:`load` -> :class:`ExportedPolicy`, whose :meth:`~ExportedPolicy.act` is the
  network (the bidirectional masked GRU, LayerNorm, MLP and tanh of
  ``rvojax/networks.py``) on a batch of observations.
* :func:`observe`: the observation of one robot from world-frame states, computed as
  ``rvojax/observation.py`` computes it for every robot of a simulated scene (RVO/VO
  cones, expected collision time, danger order, the ``kappa`` most dangerous kept).
* :func:`control` (pure) and :class:`Controller` (which carries the previous command
  between calls): observation, network, then ``v_cmd = v + mu a`` with the velocity
  limits and the omni-to-unicycle conversion of ``rvojax/kinematics.py``, giving the
  ``(v, omega)`` a differential-drive base tracks for one control period.

What decides (which neighbours are sensed, their distances, which break ties of the
danger order) is computed in float32 in the simulator's order of operations, the rest
of the observation and the command conversion in Python floats (float64, equal to the
simulator's float32 to its round-off) and the network in float32, so the actions
equal the JAX policy's to float32 round-off and a robot driven by this runtime follows
the simulated trajectory (tests/test_runtime.py). Units: m, s, m/s, rad, rad/s.

One robot's control action is about a hundred NumPy calls on arrays of at most a few
hundred values, each of which costs more than its arithmetic: the single-robot path is
written to make few calls (the network laid out at load for one observation, its
buffers made once per thread, the per-robot and per-neighbour scalars in Python floats).

Nothing read from an export directory is executed: ``policy.json`` is parsed as JSON,
the parameters are ``.npy`` arrays read with ``allow_pickle=False``, and every file is
checked against its SHA-256 in ``policy.json``. Every problem with the directory raises
:class:`ExportError`, every bad argument :class:`InputError`, each naming what is wrong.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import struct
import threading
import types
import zipfile
import zlib
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

FORMAT = "rvojax-export"
FORMAT_VERSION = 1
POLICY_JSON = "policy.json"
PARAMS_FILE = "params.npz"
RUNTIME_FILE = "rvojax_runtime.py"
# Python writes this beside an imported rvojax_runtime.py; it is not part of the export.
IGNORED_ENTRIES = ("__pycache__",)

PROPRIO_FIELDS = ("v_x", "v_y", "v_des_x", "v_des_y", "theta", "R_c")
NEIGHBOUR_FIELDS = ("apex_x", "apex_y", "left_x", "left_y", "right_x", "right_y", "d", "r_e")
ACTIVATIONS = ("relu", "tanh", "elu", "gelu")

# policy.json is a few KB; a far larger file is not one (and is refused before reading).
_MAX_JSON_BYTES = 1 << 20
_MAX_WIDTH, _MAX_LAYERS, _MAX_KAPPA = 4096, 16, 64

_F32 = np.float32
# The simulator's thresholds (rvojax/geometry.py): squared lengths below 1e-12 m^2 and
# lengths below 1e-6 m count as zero.
_TINY_SQ = _F32(1e-12)
_TINY = _F32(1e-6)


def _operand(value: float) -> np.ndarray:
    """A read-only 0-d float32 array: as the operand of an operation on arrays it costs
    about half of what a scalar does (whose type NumPy resolves at every call)."""
    array = np.array(value, _F32)
    array.flags.writeable = False
    return array


_ZERO, _HALF, _ONE, _INF = map(_operand, (0.0, 0.5, 1.0, math.inf))
_TINY_SQ_0D, _TINY_0D = _operand(_TINY_SQ), _operand(_TINY)
_PI = _F32(math.pi)
_PI_FLOAT = float(_PI)
# C floats: packing a Python float rounds it to float32 as NumPy does (or overflows).
_FLOAT32, _FLOAT32_PAIR = struct.Struct("f"), struct.Struct("2f")
_TWO_PI = _F32(2.0 * math.pi)
_LAYER_NORM_EPSILON = _F32(1e-6)  # flax.linen.LayerNorm's default
_LAYER_NORM_EPSILON_FLOAT = float(_LAYER_NORM_EPSILON)
_GELU_C = _F32(math.sqrt(2.0 / math.pi))


class ExportError(ValueError):
    """An export directory that cannot be used: missing, extra or corrupt files, a format
    this runtime does not read, or parameters that do not fit the network."""


class InputError(ValueError):
    """An argument of :meth:`ExportedPolicy.act`, :func:`observe`, :func:`control` or
    :class:`Controller` of the wrong shape, type or range; the message names it."""


# --------------------------------------------------------------------------- constants

# The EnvParams fields the observation and the command conversion read, with the range
# EnvParams itself accepts (low, high, low end open).
CONTROL_FIELDS: dict[str, tuple[float, float, bool]] = {
    "dt": (0.0, 1.0, True),
    "safety_margin": (0.0, 10.0, False),
    "sensing_range": (0.0, 1e4, True),
    "desired_speed": (0.0, 1e4, True),
    "goal_tolerance": (0.0, 1e4, True),
    "disc_horizon": (0.0, 1e4, True),
    "segment_horizon": (0.0, 1e4, True),
    "inverse_time_offset": (0.0, 1e4, True),
    "action_scale": (0.0, 1e4, True),
    "max_velocity_component": (0.0, 1e4, True),
    "max_speed": (0.0, 1e4, True),
    "max_angular_speed": (0.0, 1e4, True),
    "turn_time_constant": (0.0, 1e4, True),
    "heading_deadband": (0.0, 3.14159266, False),
    "stop_speed": (0.0, 10.0, False),
}
# The EnvParams switches (true or false) the observation reads.
CONTROL_SWITCHES = ("observation_judges_velocity",)
# EnvParams fields that only the simulator reads (collisions, integration, episodes,
# reward): a robot's controller does not depend on them.
SIMULATOR_FIELDS = (
    "collision_margin",
    "arc_threshold",
    "max_steps",
    "reset_on_collision",
    "remove_collided",
    "respawn",
    "respawn_horizon",
    "reward",
)


@dataclasses.dataclass(frozen=True)
class EnvConstants:
    """The simulator constants a controller needs, as float32 (see ``EnvParams``).

    Attributes:
      dt: the control period the policy was trained for (s); call the controller once
        per period.
      safety_margin: ``R_c = body radius + safety_margin`` (m).
      sensing_range: neighbours and discs count when their centre is within this range;
        segments are clipped to it (m).
      desired_speed: speed of the desired velocity toward the goal (m/s).
      goal_tolerance: the robot has arrived within this distance of its goal (m).
      disc_horizon, segment_horizon: collision times at or beyond these count as none (s).
      inverse_time_offset: the 0.2 of ``r_e = 1 / (t_e + 0.2)`` (s).
      action_scale: ``mu`` of ``v_cmd = v + mu a``.
      max_velocity_component, max_speed: the box on each component of ``v_cmd``, then the
        speed limit (m/s).
      max_angular_speed, turn_time_constant, heading_deadband, stop_speed: paper eq. 4's
        ``omega_max`` (rad/s), ``tau`` (s), the deadband (rad) and the stop speed (m/s).
      observation_judges_velocity: ``r_e`` judges the robot's velocity instead of its
        previous period's command (the policy was trained so).
    """

    dt: np.float32
    safety_margin: np.float32
    sensing_range: np.float32
    desired_speed: np.float32
    goal_tolerance: np.float32
    disc_horizon: np.float32
    segment_horizon: np.float32
    inverse_time_offset: np.float32
    action_scale: np.float32
    max_velocity_component: np.float32
    max_speed: np.float32
    max_angular_speed: np.float32
    turn_time_constant: np.float32
    heading_deadband: np.float32
    stop_speed: np.float32
    observation_judges_velocity: bool = False

    @functools.cached_property
    def floats(self) -> types.SimpleNamespace:
        """The same constants as Python floats, for the controller's scalar arithmetic
        (an operation on a NumPy scalar costs several on a Python float), and
        ``sensing_range_operand``, the sensing range as a 0-d array (the cheapest
        operand of a NumPy call)."""
        fields = {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self)}
        return types.SimpleNamespace(**fields, sensing_range_operand=_operand(self.sensing_range))


def _env_constants(env: Any, defaults: Any) -> EnvConstants:
    """:class:`EnvConstants` from policy.json's ``env_params``.

    Every field of ``env`` outside :data:`CONTROL_FIELDS`, :data:`CONTROL_SWITCHES` and
    :data:`SIMULATOR_FIELDS` (a simulator option newer than this runtime) must hold its
    default value from ``env_defaults``: a runtime that does not implement an option
    cannot honour it.
    """
    if not isinstance(env, dict) or not isinstance(defaults, dict):
        raise ExportError(f"{POLICY_JSON}: env_params and env_defaults must be JSON objects")
    values = {}
    for name, (low, high, low_open) in CONTROL_FIELDS.items():
        value = env.get(name)
        if not _is_number(value):
            raise ExportError(f"{POLICY_JSON}: env_params.{name} must be a number, got {value!r}")
        above = value > low if low_open else value >= low
        if not (math.isfinite(value) and above and value <= high):
            bracket = "(" if low_open else "["
            raise ExportError(
                f"{POLICY_JSON}: env_params.{name} = {value!r} is outside the allowed range "
                f"{bracket}{low}, {high}]"
            )
        values[name] = _F32(value)
    for name in CONTROL_SWITCHES:
        value = env.get(name, defaults.get(name, False))
        if not isinstance(value, bool):
            raise ExportError(
                f"{POLICY_JSON}: env_params.{name} must be true or false, got {value!r}"
            )
        values[name] = value
    known = set(CONTROL_FIELDS) | set(CONTROL_SWITCHES) | set(SIMULATOR_FIELDS)
    for name in sorted(set(env) - known):
        if name not in defaults or env[name] != defaults[name]:
            raise ExportError(
                f"{POLICY_JSON}: env_params.{name} = {env[name]!r} (default "
                f"{defaults.get(name)!r}) is a simulator option this runtime does not "
                "implement; export with that option at its default"
            )
    return EnvConstants(**values)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


# ------------------------------------------------------------------------------ network


@dataclasses.dataclass(frozen=True, eq=False)
class Network:
    """The actor of ``rvojax/networks.py`` as float32 arrays, ``H = gru_hidden``.

    The forward and the backward GRU are stacked on a leading axis of 2, gates in
    PyTorch's order ``[r, z, n]``. The ``r`` and ``z`` columns of the GRU weights and
    biases are stored halved (exact in binary floating point), so that a gate
    ``sigmoid(u) = (1 + tanh(u / 2)) / 2`` costs one ``tanh`` of the halved sum.

    Attributes:
      gru_input_kernel: ``(2, 8, 3H)`` input weights.
      gru_input_bias: ``(2, 1, 1, 3H)``.
      gru_hidden_kernel: ``(2, H, 3H)`` recurrent weights.
      gru_hidden_bias: ``(2, 1, 3H)``.
      norm_scale, norm_bias: ``(H + 6,)`` LayerNorm scale and offset.
      layers: the actor MLP's ``(kernel (in, out), bias (out,))`` pairs, the last one the
        2-wide output layer.
      activation: hidden activation, one of :data:`ACTIVATIONS`.
      single: the same weights laid out once, at construction, for one robot's
        observation (:class:`SingleRobotLayout`).
    """

    gru_input_kernel: np.ndarray
    gru_input_bias: np.ndarray
    gru_hidden_kernel: np.ndarray
    gru_hidden_bias: np.ndarray
    norm_scale: np.ndarray
    norm_bias: np.ndarray
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    activation: str
    single: SingleRobotLayout = dataclasses.field(init=False, repr=False)
    # Each thread's _Scratch (one robot's GRU buffers), made on its first use.
    _threads: threading.local = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "single", SingleRobotLayout.of(self))
        object.__setattr__(self, "_threads", threading.local())

    @property
    def hidden(self) -> int:
        return self.gru_hidden_kernel.shape[1]

    def __getstate__(self) -> dict[str, Any]:  # pickling: a thread-local is not data
        return {k: v for k, v in self.__dict__.items() if k != "_threads"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state, _threads=threading.local())

    def scratch(self) -> _Scratch:
        """The calling thread's :class:`_Scratch` for this network."""
        try:
            return self._threads.scratch
        except AttributeError:
            self._threads.scratch = _Scratch(self.single, self.hidden)
            return self._threads.scratch


class SingleRobotLayout(NamedTuple):
    """:class:`Network`'s weights for one observation, both GRU directions fused.

    One robot's GRU step is a dozen NumPy calls on arrays of a few hundred values, where
    each call costs far more than its arithmetic; this layout makes every step one
    matrix product and ten calls on contiguous one-dimensional arrays. Gate values of
    both directions sit side by side, gate-major: ``[r_f, r_b, z_f, z_b, n_f, n_b]``
    (``6H``), so the ``r`` and ``z`` gates of both directions are one ``4H`` slice and
    the state is ``[h_f, h_b]``. The GRU values are :class:`Network`'s (``r`` and ``z``
    halved), only rearranged.

    Attributes:
      input_kernel: ``(17, 6H)``: the input projections of both directions and their
        biases in one product with ``[x_t, x_(T-1-t), 1]``, the forward GRU's input
        weights in rows 0-7 (its columns), the backward GRU's in rows 8-15 (its
        columns), the biases in row 16; zero elsewhere.
      hidden_kernel: ``(3, 2, H + 1, H)``: gate ``g`` of direction ``d`` at ``[g, d]``,
        its bias as an extra row, first for the forward direction and last for the
        backward one. The state lives in ``[1, h_f, h_b, 1]``, whose overlapping views
        ``[1, h_f]`` and ``[h_b, 1]`` as ``(2, 1, H + 1)`` times it are the recurrent
        products with their biases, ``(3, 2, 1, H)``, i.e. ``6H`` in order.
      hidden_bias: ``(6H,)`` (the product from the zero state).
      half: ``(4H,)`` of 0.5 (an array operand costs less than a scalar one).
      ones: ``(64, 1)`` of 1, the last input column.
      first_kernel, first_bias: the actor's first layer with the LayerNorm folded in
        but for the division by the standard deviation: ``C @ (norm_scale[:, None] *
        kernel)`` with the centring ``C = I - 1/(H + 6)``, and ``norm_bias @ kernel +
        bias``, so that the normalisation costs two moments and one scaling.
    """

    input_kernel: np.ndarray
    hidden_kernel: np.ndarray
    hidden_bias: np.ndarray
    half: np.ndarray
    ones: np.ndarray
    first_kernel: np.ndarray
    first_bias: np.ndarray

    @classmethod
    def of(cls, net: Network) -> SingleRobotLayout:
        h = net.hidden

        def gate_major(x: np.ndarray) -> np.ndarray:  # (2, ..., 3H) -> (..., 6H)
            x = np.moveaxis(x.reshape(*x.shape[:-1], 3, h), 0, -2)
            return np.ascontiguousarray(x.reshape(*x.shape[:-3], 6 * h))

        features = len(NEIGHBOUR_FIELDS)
        input_kernel = np.zeros((2, 2 * features + 1, 3, 2, h), _F32)  # (direction, ...)
        for d in range(2):
            rows = net.gru_input_kernel[d].reshape(features, 3, h)
            input_kernel[d, d * features : (d + 1) * features, :, d] = rows
            input_kernel[d, -1, :, d] = net.gru_input_bias[d].reshape(3, h)
        kernel = net.gru_hidden_kernel.reshape(2, h, 3, h).transpose(2, 0, 1, 3)  # (3,2,H,H)
        bias = net.gru_hidden_bias.reshape(2, 3, 1, h).transpose(1, 0, 2, 3)  # (3, 2, 1, H)
        forward = np.concatenate([bias[:, 0], kernel[:, 0]], axis=1)
        backward_rows = np.concatenate([kernel[:, 1], bias[:, 1]], axis=1)
        first_kernel, first_bias = net.layers[0]
        layout = cls(
            # The two directions' blocks are disjoint: their sum is either one, exactly.
            input_kernel=(input_kernel[0] + input_kernel[1]).reshape(2 * features + 1, 6 * h),
            hidden_kernel=np.ascontiguousarray(np.stack([forward, backward_rows], axis=1)),
            hidden_bias=gate_major(net.gru_hidden_bias.reshape(2, -1)),
            half=np.full(4 * h, 0.5, _F32),
            ones=np.ones((_MAX_KAPPA, 1), _F32),
            first_kernel=_centred(net.norm_scale[:, None] * first_kernel),
            first_bias=net.norm_bias @ first_kernel + first_bias,
        )
        for array in layout:  # shared by every call (and thread) that uses the network
            array.flags.writeable = False
        return layout


def _centred(kernel: np.ndarray) -> np.ndarray:
    """``C @ kernel`` with ``C = I - 1/F`` (``F`` rows), in float64: ``x @ C @ kernel``
    is ``(x - mean(x)) @ kernel``, the LayerNorm's centring inside the product."""
    kernel = kernel.astype(np.float64)
    return (kernel - kernel.mean(axis=0)).astype(_F32)


class _Scratch:
    """The buffers of one robot's GRU run and their views, made once per thread and
    network (:meth:`Network.scratch`): making them anew for each call would cost about
    as much as a GRU step. Shapes as in :class:`SingleRobotLayout`."""

    def __init__(self, layout: SingleRobotLayout, h: int):
        two, four = 2 * h, 4 * h
        # [1, h_f, h_b, 1] and its (2, 1, H + 1) views [1, h_f] and [h_b, 1].
        self.buffer = np.ones(2 * h + 2, _F32)
        self.h = self.buffer[1:-1]
        self.h_f, self.h_b = self.h[:h], self.h[h:]
        step = self.buffer.itemsize
        self.state = np.ndarray((2, 1, h + 1), _F32, self.buffer, 0, ((h + 1) * step, 0, step))
        self.g = np.empty(6 * h, _F32)  # the recurrent product
        self.g_gates, self.g_rz, self.g_n = self.g.reshape(3, 2, 1, h), self.g[:four], self.g[four:]
        self.bias_rz, self.bias_n = layout.hidden_bias[:four], layout.hidden_bias[four:]
        self.rz = np.empty(four, _F32)
        self.r, self.z = self.rz[:two], self.rz[two:]
        self.n, self.update = np.empty(two, _F32), np.empty(two, _F32)


def expected_param_shapes(gru_hidden: int, actor_hidden: tuple[int, ...]) -> dict[str, tuple]:
    """``{name: shape}`` of the parameters an export of this architecture holds: the
    encoder the actor reads and the actor MLP (``layers/<i>`` output layer last)."""
    h, features = gru_hidden, gru_hidden + len(PROPRIO_FIELDS)
    shapes = {}
    for direction in ("forward_gru", "backward_gru"):
        shapes[f"encoder/{direction}/w_input"] = (len(NEIGHBOUR_FIELDS), 3 * h)
        shapes[f"encoder/{direction}/b_input"] = (3 * h,)
        shapes[f"encoder/{direction}/w_hidden"] = (h, 3 * h)
        shapes[f"encoder/{direction}/b_hidden"] = (3 * h,)
    shapes["encoder/layer_norm/scale"] = (features,)
    shapes["encoder/layer_norm/bias"] = (features,)
    widths = (features, *actor_hidden, 2)
    for i, (fan_in, fan_out) in enumerate(itertools.pairwise(widths)):
        shapes[f"actor/layers/{i}/kernel"] = (fan_in, fan_out)
        shapes[f"actor/layers/{i}/bias"] = (fan_out,)
    return shapes


def _network(arrays: dict[str, np.ndarray], num_layers: int, activation: str) -> Network:
    """Assemble :class:`Network` from checked parameter arrays."""
    h = arrays["encoder/forward_gru/w_hidden"].shape[0]
    # Halve the r and z gate columns (see Network).
    gate_scale = np.concatenate([np.full(2 * h, 0.5, _F32), np.ones(h, _F32)])

    def both(name: str) -> np.ndarray:
        stacked = [arrays[f"encoder/{d}/{name}"] for d in ("forward_gru", "backward_gru")]
        return np.stack(stacked) * gate_scale

    layers = tuple(
        (arrays[f"actor/layers/{i}/kernel"], arrays[f"actor/layers/{i}/bias"])
        for i in range(num_layers)
    )
    return Network(
        gru_input_kernel=both("w_input"),
        gru_input_bias=both("b_input")[:, None, None, :],
        gru_hidden_kernel=both("w_hidden"),
        gru_hidden_bias=both("b_hidden")[:, None, :],
        norm_scale=arrays["encoder/layer_norm/scale"],
        norm_bias=arrays["encoder/layer_norm/bias"],
        layers=layers,
        activation=activation,
    )


def _activate(x: np.ndarray, activation: str) -> np.ndarray:
    """The hidden activations of ``rvojax.networks.ACTIVATIONS`` (flax's definitions)."""
    if activation == "relu":
        return np.maximum(x, _ZERO)
    if activation == "tanh":
        return np.tanh(x)
    if activation == "elu":
        return np.where(x > 0, x, np.expm1(np.minimum(x, _ZERO)))
    # flax's gelu is the tanh approximation.
    return x * (_HALF * (_ONE + np.tanh(_GELU_C * (x + _F32(0.044715) * x * x * x))))


def _sequences(neighbours: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inputs each GRU direction reads: ``(2, B, K, 8)`` with each row's unmasked
    slots first, in order (forward) and in reverse order (backward), and the ``(B,)``
    counts of unmasked slots.

    A masked GRU step leaves the state unchanged, so running a GRU over the unmasked
    slots alone gives its exact result, in as many steps as the row has neighbours.
    """
    count = np.add.reduce(mask, axis=1)
    order = np.argsort(~mask, axis=1, kind="stable")
    backward = np.maximum(count[:, None] - 1 - np.arange(mask.shape[1]), 0)
    backward = np.take_along_axis(order, backward, axis=1)
    gather = lambda index: np.take_along_axis(neighbours, index[..., None], axis=1)
    return np.stack([gather(order), gather(backward)]), count


def _encode(net: Network, proprio: np.ndarray, neighbours: np.ndarray, mask: np.ndarray):
    """Summed final states of both GRUs, concatenated with ``proprio``, layer-normalised.

    ``(B, 6), (B, K, 8), (B, K) bool -> (B, H + 6)``. Both directions run as one stacked
    batch of two over :func:`_sequences`; a row whose neighbours are used up keeps its
    state. The state starts at zero, so the first recurrent product is just the bias.
    """
    h_dim = net.hidden
    inputs, count = _sequences(neighbours, mask)
    # (2, B, T, 3H): every input projection of both directions in one product.
    projected = np.matmul(inputs, net.gru_input_kernel[:, None]) + net.gru_input_bias
    h = np.zeros((2, proprio.shape[0], h_dim), _F32)
    shortest, longest = count.min(), count.max()
    for t in range(longest):
        x = projected[:, :, t]
        bias = net.gru_hidden_bias
        g = bias if t == 0 else np.matmul(h, net.gru_hidden_kernel) + bias
        # tanh of the halved r and z pre-activations (the weights are halved): the gates.
        rz = _F32(0.5) * np.tanh(x[..., : 2 * h_dim] + g[..., : 2 * h_dim]) + _F32(0.5)
        n = np.tanh(x[..., 2 * h_dim :] + rz[..., :h_dim] * g[..., 2 * h_dim :])
        new_h = n + rz[..., h_dim:] * (h - n)
        h = new_h if t < shortest else np.where((t < count)[:, None], new_h, h)
    return _layer_norm(net, np.concatenate([h[0] + h[1], proprio], axis=-1))


def _layer_norm(net: Network, features: np.ndarray) -> np.ndarray:
    """flax.linen.LayerNorm over the last axis: the "fast" variance E[x^2] - E[x]^2,
    clipped at zero."""
    width = _F32(features.shape[-1])
    mean = np.add.reduce(features, axis=-1, keepdims=True) / width
    mean_sq = np.add.reduce(features * features, axis=-1, keepdims=True) / width
    variance = np.maximum(mean_sq - mean * mean, _ZERO)
    scale = _ONE / np.sqrt(variance + _LAYER_NORM_EPSILON) * net.norm_scale
    return (features - mean) * scale + net.norm_bias


def _encode_one(net: Network, proprio: np.ndarray, live: np.ndarray) -> np.ndarray:
    """:func:`_encode` of one observation before its LayerNorm, ``(6,), (T, 8) -> (H +
    6,)``, from its ``T`` unmasked neighbour rows in slot order (a masked GRU step
    leaves the state as it is, so the masked slots need no step).

    The same operations in the same order on :attr:`Network.single`'s one-dimensional
    layout, but for the biases, which are added inside the products (so the result may
    differ from the batched one in the last bit of a gate).
    """
    h_dim = net.hidden
    features = np.empty(h_dim + len(PROPRIO_FIELDS), _F32)
    features[h_dim:] = proprio
    if len(live):
        scratch = net.scratch()
        _run_gru(net.single, scratch, live)
        np.add(scratch.h_f, scratch.h_b, out=features[:h_dim])
    else:  # no neighbour: both GRUs keep their zero state
        features[:h_dim] = 0.0
    return features


def _run_gru(layout: SingleRobotLayout, s: _Scratch, live: np.ndarray) -> None:
    """Run the forward GRU over ``live`` ``(T, 8)`` and the backward GRU over it reversed,
    both at once, leaving their final states in ``s.h = [h_f, h_b]``.

    Every input projection of both directions comes from one product before the
    recurrence; each step is then one recurrent product and ten elementwise calls, each
    writing into ``s``'s buffers (its views bound to local names: the loop body is
    nothing but NumPy calls, and attribute lookups would add a tenth to them).
    """
    inputs = np.concatenate((live, live[::-1], layout.ones[: len(live)]), axis=1)
    projected = np.dot(inputs, layout.input_kernel)  # (T, 6H)
    four = len(layout.half)
    state, kernel, half, g_gates = s.state, layout.hidden_kernel, layout.half, s.g_gates
    h, rz, r, z, n, update = s.h, s.rz, s.r, s.z, s.n, s.update
    add, multiply, subtract, tanh, matmul = np.add, np.multiply, np.subtract, np.tanh, np.matmul
    g_rz, g_n = s.bias_rz, s.bias_n  # the recurrent product of the zero state: the bias
    for t, (x_rz, x_n) in enumerate(zip(projected[:, :four], projected[:, four:], strict=True)):
        if t:
            matmul(state, kernel, out=g_gates)
            g_rz, g_n = s.g_rz, s.g_n
        # sigmoid(u) = (1 + tanh(u / 2)) / 2, the r and z weights halved (Network).
        add(x_rz, g_rz, rz)
        tanh(rz, rz)
        rz *= half
        rz += half
        multiply(r, g_n, n)
        n += x_n
        tanh(n, n)
        # h = n + z (h - n); from the zero state that is n + z (-n) = n - z n exactly.
        if t:
            subtract(h, n, update)
            update *= z
            add(n, update, h)
        else:
            multiply(z, n, update)
            subtract(n, update, h)


def _act_one(net: Network, proprio: np.ndarray, live: np.ndarray) -> np.ndarray:
    """:func:`_forward` of one observation, ``(6,), (T, 8) -> (2,)``, from its unmasked
    neighbour rows in slot order.

    The LayerNorm's two moments are Python floats (their arithmetic is scalar); its
    centring, scale and offset are folded into the first layer, leaving one scaling by
    the inverse standard deviation (:attr:`SingleRobotLayout.first_kernel`).
    """
    features = _encode_one(net, proprio, live)
    width = len(features)
    mean = float(np.add.reduce(features)) / width
    mean_sq = float(np.dot(features, features)) / width
    variance = max(mean_sq - mean * mean, 0.0)  # flax's "fast" variance
    layout = net.single
    # np.dot: two-dimensional products cost less through it than through np.matmul.
    x = np.dot(features, layout.first_kernel)  # centred, scaled by norm_scale
    x *= 1.0 / math.sqrt(variance + _LAYER_NORM_EPSILON_FLOAT)
    x += layout.first_bias
    for w, b in net.layers[1:]:
        if net.activation == "relu":
            np.maximum(x, _ZERO, out=x)
        else:
            x = _activate(x, net.activation)
        x = np.dot(x, w)
        x += b
    return np.tanh(x, out=x)


def _forward(net: Network, proprio: np.ndarray, neighbours: np.ndarray, mask: np.ndarray):
    """The deterministic action ``tanh(actor(encoder(obs)))``, ``(B, ...) -> (B, 2)``;
    one observation (``B = 1``, a controller's case) goes through :func:`_encode_one`."""
    if proprio.shape[0] == 0:
        return np.zeros((0, 2), _F32)
    if proprio.shape[0] == 1:
        return _act_one(net, proprio[0], neighbours[0][mask[0]])[None]
    return _actor(net, _encode(net, proprio, neighbours, mask))


def _actor(net: Network, x: np.ndarray) -> np.ndarray:
    """The actor MLP and tanh on encoded features, ``(..., H + 6) -> (..., 2)``."""
    *hidden, (kernel, bias) = net.layers
    for w, b in hidden:
        x = _activate(x @ w + b, net.activation)
    return np.tanh(x @ kernel + bias)


# ------------------------------------------------------------------------------ loading


@dataclasses.dataclass(frozen=True, eq=False)
class ExportedPolicy:
    """A loaded, checked export directory.

    Attributes:
      path: the export directory.
      metadata: ``policy.json`` as parsed (the schema is in docs/deployment.md).
      network: the actor's parameters.
      constants: the simulator constants of the controller.
      kappa: neighbour slots ``K`` of the observation.
      body_radius: the body radius the policy was trained with (m), or None when the
        training mixed radii.
    """

    path: Path
    metadata: dict[str, Any]
    network: Network
    constants: EnvConstants
    kappa: int
    body_radius: float | None

    def act(self, proprio: Any, neighbours: Any, neighbour_mask: Any) -> np.ndarray:
        """Deterministic actions (the Gaussian's tanh-squashed mean) of a batch.

        Args:
          proprio: ``(..., 6)`` ``[v_x, v_y, v_des_x, v_des_y, theta, R_c]``.
          neighbours: ``(..., K, 8)`` ``[apex_x, apex_y, l_x, l_y, r_x, r_y, d, r_e]``,
            most dangerous neighbour last, unused slots first.
          neighbour_mask: ``(..., K)`` bool (or 0/1), which slots hold a neighbour.

        Returns:
          ``(..., 2)`` float32 actions in ``[-1, 1]``: velocity increments, ``v_cmd = v +
          mu a`` (:func:`command_velocity`).

        Raises:
          InputError: a shape that does not fit ``K``, mismatched leading axes, a
            non-finite value or a mask that is not boolean.
        """
        proprio, neighbours, mask, batch = self._check_observation(
            proprio, neighbours, neighbour_mask
        )
        action = _forward(
            self.network,
            proprio.reshape(-1, len(PROPRIO_FIELDS)),
            neighbours.reshape(-1, self.kappa, len(NEIGHBOUR_FIELDS)),
            mask.reshape(-1, self.kappa),
        )
        return action.reshape(*batch, 2)

    def _check_observation(self, proprio: Any, neighbours: Any, mask: Any):
        k = self.kappa
        proprio = _float_array("proprio", proprio)
        neighbours = _float_array("neighbours", neighbours)
        mask = np.asarray(mask)
        batch = proprio.shape[:-1]
        if proprio.ndim < 1 or proprio.shape[-1] != len(PROPRIO_FIELDS):
            raise InputError(f"proprio must have shape (..., 6), got {proprio.shape}")
        if neighbours.shape != (*batch, k, len(NEIGHBOUR_FIELDS)):
            raise InputError(
                f"neighbours must have shape {(*batch, k, 8)} (proprio's leading axes, "
                f"kappa = {k}, 8 features), got {neighbours.shape}"
            )
        if mask.shape != (*batch, k):
            raise InputError(f"neighbour_mask must have shape {(*batch, k)}, got {mask.shape}")
        if mask.dtype != bool:
            if mask.dtype.kind not in "iuf" or not np.all((mask == 0) | (mask == 1)):
                raise InputError(f"neighbour_mask must be boolean (or 0/1), got {mask.dtype}")
            mask = mask.astype(bool)
        return proprio, neighbours, mask, batch


def _as_float32(name: str, value: Any) -> np.ndarray:
    try:
        return np.asarray(value, dtype=_F32)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be an array of numbers ({error})") from None


def _float_array(name: str, value: Any) -> np.ndarray:
    array = _as_float32(name, value)
    # A finite sum proves every entry finite in one cheap call (a controller checks a
    # dozen tiny arrays per period); only an infinite one needs the entry-wise test.
    if not math.isfinite(np.add.reduce(array, axis=None)) and not np.isfinite(array).all():
        raise InputError(f"{name} holds NaN or infinite values")
    return array


def load(path: str | Path) -> ExportedPolicy:
    """Load and check an export directory written by ``python -m rvojax.export``.

    Checks, before any parameter is used: ``policy.json`` parses and has this runtime's
    format version; every file it lists exists with its SHA-256, and no other file is
    there; the network config, ``kappa``, the observation layout and the simulator
    constants are ones this runtime implements; every parameter has the shape the config
    implies, a floating dtype and finite values.

    Raises:
      ExportError: the first problem found, naming the file and the field.
    """
    directory = Path(path)
    if not directory.is_dir():
        raise ExportError(f"{directory}: not a directory (expected an export directory)")
    meta = _read_json(directory / POLICY_JSON)
    _check_format(meta)
    _check_files(directory, meta)
    gru_hidden, actor_hidden, activation = _network_config(meta.get("network"))
    kappa = meta.get("kappa")
    if not (isinstance(kappa, int) and not isinstance(kappa, bool) and 1 <= kappa <= _MAX_KAPPA):
        raise ExportError(f"{POLICY_JSON}: kappa = {kappa!r}, expected an integer in [1, 64]")
    _check_layout(meta.get("observation"), kappa)
    constants = _env_constants(meta.get("env_params"), meta.get("env_defaults"))
    shapes = expected_param_shapes(gru_hidden, actor_hidden)
    arrays = _read_params(directory / PARAMS_FILE, shapes)
    robot = meta.get("robot") or {}
    body_radius = robot.get("body_radius") if isinstance(robot, dict) else None
    if body_radius is not None and not (_is_number(body_radius) and 0 < body_radius < 1e3):
        raise ExportError(f"{POLICY_JSON}: robot.body_radius = {body_radius!r}, expected > 0")
    return ExportedPolicy(
        path=directory,
        metadata=meta,
        network=_network(arrays, len(actor_hidden) + 1, activation),
        constants=constants,
        kappa=kappa,
        body_radius=None if body_radius is None else float(body_radius),
    )


def _read_json(file: Path) -> dict[str, Any]:
    if not file.is_file():
        raise ExportError(f"{file}: missing (an export directory holds {POLICY_JSON})")
    if file.stat().st_size > _MAX_JSON_BYTES:
        raise ExportError(f"{file}: {file.stat().st_size} bytes, too large for {POLICY_JSON}")
    try:
        meta = json.loads(file.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ExportError(f"{file}: not valid JSON ({error})") from None
    if not isinstance(meta, dict):
        raise ExportError(f"{file}: a JSON {type(meta).__name__}, expected an object")
    return meta


def _check_format(meta: dict[str, Any]) -> None:
    if meta.get("format") != FORMAT:
        raise ExportError(f"{POLICY_JSON}: format {meta.get('format')!r}, expected {FORMAT!r}")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise ExportError(
            f"{POLICY_JSON}: unknown format_version {version!r}; this runtime reads version "
            f"{FORMAT_VERSION} (use the rvojax_runtime.py exported with the policy)"
        )


def _check_files(directory: Path, meta: dict[str, Any]) -> None:
    """Every listed file present with its size and SHA-256; nothing else in the directory."""
    files = meta.get("files")
    if not isinstance(files, dict) or PARAMS_FILE not in files:
        raise ExportError(f"{POLICY_JSON}: 'files' must be an object listing {PARAMS_FILE}")
    present = {p.name for p in directory.iterdir()} - {POLICY_JSON, *IGNORED_ENTRIES}
    extra = sorted(present - set(files))
    if extra:
        raise ExportError(
            f"{directory}: unexpected file(s) {extra} not listed in {POLICY_JSON} (an export "
            "directory holds only the files it lists)"
        )
    for name, entry in sorted(files.items()):
        file = directory / name
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            raise ExportError(f"{POLICY_JSON}: files.{name} must be an object with a sha256")
        if not file.is_file():
            raise ExportError(f"{file}: missing (listed in {POLICY_JSON})")
        if file.stat().st_size != entry.get("bytes"):
            raise ExportError(
                f"{file}: {file.stat().st_size} bytes, {POLICY_JSON} lists {entry.get('bytes')} "
                "(truncated, replaced or edited)"
            )
        if sha256_file(file) != entry["sha256"]:
            raise ExportError(
                f"{file}: SHA-256 does not match {POLICY_JSON} (corrupt, replaced or edited)"
            )


def sha256_file(file: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _network_config(network: Any) -> tuple[int, tuple[int, ...], str]:
    """``(gru_hidden, actor_hidden, activation)`` of policy.json's ``network``, checked."""
    where = f"{POLICY_JSON}: network"
    if not isinstance(network, dict):
        raise ExportError(f"{where} must be a JSON object")
    gru = network.get("gru_hidden")
    if not _is_width(gru):
        raise ExportError(f"{where}.gru_hidden = {gru!r}, expected an integer in [1, 4096]")
    widths = network.get("actor_hidden")
    if (
        not isinstance(widths, list)
        or len(widths) > _MAX_LAYERS
        or not all(_is_width(w) for w in widths)
    ):
        raise ExportError(
            f"{where}.actor_hidden = {widths!r}, expected a list of at most {_MAX_LAYERS} "
            "integers in [1, 4096]"
        )
    activation = network.get("activation")
    if activation not in ACTIVATIONS:
        raise ExportError(f"{where}.activation = {activation!r}, expected one of {ACTIVATIONS}")
    return gru, tuple(widths), activation


def _is_width(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= _MAX_WIDTH


def _check_layout(observation: Any, kappa: int) -> None:
    """The observation layout must be the one :func:`observe` builds."""
    want = {
        "proprio": (list(PROPRIO_FIELDS), [len(PROPRIO_FIELDS)]),
        "neighbours": (list(NEIGHBOUR_FIELDS), [kappa, len(NEIGHBOUR_FIELDS)]),
        "neighbour_mask": (None, [kappa]),
    }
    if not isinstance(observation, dict) or set(observation) != set(want):
        keys = sorted(observation) if isinstance(observation, dict) else observation
        raise ExportError(f"{POLICY_JSON}: observation must describe {sorted(want)}, got {keys!r}")
    for name, (fields, shape) in want.items():
        entry = observation[name]
        got_shape = entry.get("shape", [None])[1:] if isinstance(entry, dict) else None
        got_fields = entry.get("fields") if isinstance(entry, dict) else None
        if got_shape != shape or (fields is not None and got_fields != fields):
            raise ExportError(
                f"{POLICY_JSON}: observation.{name} is {entry!r}; this runtime builds "
                f"shape [batch, {', '.join(map(str, shape))}]"
                + (f" with fields {fields}" if fields else "")
            )


def _read_params(file: Path, shapes: dict[str, tuple]) -> dict[str, np.ndarray]:
    """The parameter arrays of ``params.npz``, each checked by its ``.npy`` header (name,
    shape, dtype) before its data is read, then for finite values; as float32."""
    if not zipfile.is_zipfile(file):
        raise ExportError(f"{file}: not an .npz archive")
    try:
        with zipfile.ZipFile(file) as archive:
            members = {n[: -len(".npy")]: n for n in archive.namelist() if n.endswith(".npy")}
            if len(members) != len(archive.namelist()):
                raise ExportError(f"{file}: holds members that are not .npy arrays")
            _check_param_names(file, set(members), set(shapes))
            arrays = {}
            for name in sorted(members):
                arrays[name] = _read_param(archive, members[name], name, shapes[name], file)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as error:
        raise ExportError(f"{file}: corrupt archive ({error})") from None
    return arrays


def _check_param_names(file: Path, got: set[str], want: set[str]) -> None:
    missing, extra = sorted(want - got), sorted(got - want)
    if missing or extra:
        raise ExportError(
            f"{file}: parameters do not match the network in {POLICY_JSON} (missing "
            f"{missing[:3]}, unexpected {extra[:3]})"
        )


def _read_param(
    archive: zipfile.ZipFile, member: str, name: str, shape: tuple, file: Path
) -> np.ndarray:
    with archive.open(member) as f:
        try:
            version = np.lib.format.read_magic(f)
            read_header = (
                np.lib.format.read_array_header_1_0
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0
            )
            got_shape, _, dtype = read_header(f)
        except ValueError as error:
            raise ExportError(f"{file}: parameter {name}: bad .npy header ({error})") from None
    if tuple(got_shape) != shape:
        raise ExportError(
            f"{file}: parameter {name} has shape {tuple(got_shape)}, the network in "
            f"{POLICY_JSON} needs {shape}"
        )
    if dtype.kind != "f":
        raise ExportError(f"{file}: parameter {name} has dtype {dtype}, expected float32")
    with archive.open(member) as f:
        try:
            value = np.lib.format.read_array(f, allow_pickle=False)
        except ValueError as error:
            raise ExportError(f"{file}: parameter {name}: unreadable ({error})") from None
    if not np.all(np.isfinite(value)):
        raise ExportError(f"{file}: parameter {name} holds NaN or infinite values")
    return value.astype(_F32, copy=False)


# -------------------------------------------------------------------------- geometry
# NumPy twins of rvojax/geometry.py on float32 arrays, same formulas and thresholds.


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    product = a * b  # a_x b_x + a_y b_y, in two NumPy calls rather than three
    return product[..., 0] + product[..., 1]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _safe_sqrt(x: np.ndarray) -> np.ndarray:
    # sqrt(x) above 1e-12, else 0 (negative x included): the product zeroes the rest.
    return np.sqrt(x * (x > _TINY_SQ_0D))


def _norm(x: np.ndarray) -> np.ndarray:
    return _safe_sqrt(_dot(x, x))


def _safe_unit(x: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    length_sq = _dot(x, x)
    nonzero = length_sq > _TINY_SQ_0D
    inverse = _ONE / np.sqrt(np.where(nonzero, length_sq, _ONE))
    if fallback is None:
        fallback = np.array([1.0, 0.0], _F32)
    return np.where(nonzero[..., None], x * inverse[..., None], fallback)


def _perpendicular(x: np.ndarray) -> np.ndarray:
    return np.stack([-x[..., 1], x[..., 0]], axis=-1)


def _rotate_by_sin(unit: np.ndarray, sin_angle: np.ndarray) -> np.ndarray:
    cos_angle = _safe_sqrt(_ONE - sin_angle * sin_angle)
    return cos_angle[..., None] * unit + sin_angle[..., None] * _perpendicular(unit)


def wrap_angle(angle: Any) -> np.ndarray:
    """Angles (rad) wrapped to ``(-pi, pi]``, float32."""
    angle = np.asarray(angle, _F32)
    return _PI - np.mod(_PI - angle, _TWO_PI)


def _in_cone(offset: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Paper eq. 6 for ``offset = v_cmd - apex``; boundaries count as inside."""
    return (_cross(offset, left) >= _ZERO) & (_cross(offset, right) <= _ZERO)


def _disc_collision_time(position: np.ndarray, velocity: np.ndarray, radius: np.ndarray):
    """First ``t >= 0`` with ``|position + velocity t| = radius``; 0 inside, inf never."""
    closing = -_dot(position, velocity)
    return _collision_time(
        closing, _dot(velocity, velocity), _dot(position, position) - radius * radius
    )


def _collision_time(closing: np.ndarray, speed_sq: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """:func:`_disc_collision_time` from ``closing = -position . velocity``, ``speed_sq =
    |velocity|^2`` and ``gap = |position|^2 - radius^2``."""
    discriminant = closing * closing - speed_sq * gap
    hits = (speed_sq > _TINY_SQ_0D) & (closing > _ZERO) & (discriminant >= _ZERO)
    t = gap / np.where(hits, closing + _safe_sqrt(discriminant), _ONE)
    t = np.where(hits, np.maximum(t, _ZERO), _INF)
    return np.where(gap <= _ZERO, _ZERO, t)


def _closest_on_segment(point: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    direction = end - start
    length_sq = _dot(direction, direction)
    nonzero = length_sq > _TINY_SQ_0D
    s = _dot(point - start, direction) / np.where(nonzero, length_sq, _ONE)
    s = np.where(nonzero, np.clip(s, _ZERO, _ONE), _ZERO)
    return start + s[..., None] * direction


def _segment_distance(point: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    return _norm(point - _closest_on_segment(point, start, end))


def _segment_collision_time(position, velocity, start, end, radius) -> np.ndarray:
    """First contact (s) of the moving ego disc with each static segment: the earliest
    hit of the two end caps and the two sides; 0 when touching, inf never."""
    cap_start = _disc_collision_time(position - start, velocity, radius)
    cap_end = _disc_collision_time(position - end, velocity, radius)
    direction = end - start
    length = _norm(direction)
    tangent = _safe_unit(direction)
    normal = _perpendicular(tangent)
    offset = _dot(position - start, normal)
    approach = _dot(velocity, normal)
    side = np.where(offset >= _ZERO, radius, -radius)
    towards = (offset * approach < _ZERO) & (np.abs(approach) > _TINY_0D)
    t_side = (side - offset) / np.where(towards, approach, _ONE)
    along = _dot(position + t_side[..., None] * velocity - start, tangent)
    side_hit = (
        towards & (t_side >= _ZERO) & (along >= _ZERO) & (along <= length) & (length > _TINY_0D)
    )
    t_side = np.where(side_hit, t_side, _INF)
    t = np.minimum(np.minimum(cap_start, cap_end), t_side)
    touching = _segment_distance(position, start, end) <= radius
    return np.where(touching, _ZERO, t)


def _clip_segments(start, end, centre, radius):
    """The parts of the segments inside the sensing disc, and which are nonempty."""
    direction = end - start
    rel = start - centre
    aa = _dot(direction, direction)
    bb = _dot(rel, direction)
    cc = _dot(rel, rel) - radius * radius
    nonzero = aa > _TINY_SQ_0D
    safe_aa = np.where(nonzero, aa, _ONE)
    discriminant = bb * bb - aa * cc
    root = _safe_sqrt(discriminant)
    s_lo = np.where(nonzero, np.clip((-bb - root) / safe_aa, _ZERO, _ONE), _ZERO)
    s_hi = np.where(nonzero, np.clip((-bb + root) / safe_aa, _ZERO, _ONE), _ZERO)
    crossing = ((discriminant >= _ZERO) & (s_lo < s_hi)) | (cc <= _ZERO)
    nonempty = np.where(nonzero, crossing, cc <= _ZERO)
    return start + s_lo[..., None] * direction, start + s_hi[..., None] * direction, nonempty


def _segment_cone(position, start, end, radius) -> tuple[np.ndarray, np.ndarray]:
    """Left and right unit rays toward the endpoints, each widened by the ego radius."""
    to_start = start - position
    to_end = end - position
    end_is_left = (_cross(to_start, to_end) > _ZERO)[..., None]
    to_left = np.where(end_is_left, to_end, to_start)
    to_right = np.where(end_is_left, to_start, to_end)
    across = _safe_unit(_perpendicular(end - start))

    def widened(to_point: np.ndarray, sign: float) -> np.ndarray:
        distance = _norm(to_point)
        sin_angle = radius / np.maximum(np.maximum(distance, radius), _TINY_0D)
        return _rotate_by_sin(_safe_unit(to_point, across), _F32(sign) * sin_angle)

    return widened(to_left, 1.0), widened(to_right, -1.0)


# ---------------------------------------------------------------------- observation


class Observation(NamedTuple):
    """One robot's observation, the layout :meth:`ExportedPolicy.act` reads.

    Attributes:
      proprio: ``(6,)`` ``[v_x, v_y, v_des_x, v_des_y, theta, R_c]``.
      neighbours: ``(K, 8)`` ``[apex_x, apex_y, l_x, l_y, r_x, r_y, d, r_e]``, the most
        dangerous neighbour in the last slot, unused slots first and zero.
      neighbour_mask: ``(K,)`` bool.
    """

    proprio: np.ndarray
    neighbours: np.ndarray
    neighbour_mask: np.ndarray


@dataclasses.dataclass(frozen=True)
class RobotState:
    """The controlled robot, world frame (build with :meth:`make`, which checks).

    Attributes:
      position: ``(2,)`` (m).
      heading: ``()`` (rad).
      velocity: ``(2,)`` actual velocity, ``v (cos theta, sin theta)`` for a
        differential-drive base (m/s).
      goal: ``(2,)`` (m).
      radius: ``()`` body radius (m).
      command: ``(2,)`` the velocity commanded at the previous control period (m/s),
        zero at the start: the observation's ``r_e`` judges it against the current
        cones, as the simulator does.
    """

    position: np.ndarray
    heading: np.float32
    velocity: np.ndarray
    goal: np.ndarray
    radius: np.float32
    command: np.ndarray

    @classmethod
    def make(cls, position, heading, velocity, goal, radius, command=(0.0, 0.0)) -> RobotState:
        """Checked float32 state; raises :class:`InputError` naming a bad argument."""
        return cls(
            position=_vector("position", position),
            heading=_heading(heading),
            velocity=_vector("velocity", velocity),
            goal=_vector("goal", goal),
            radius=_scalar("radius", radius, 0.0, 1e3, low_open=True),
            command=_vector("command", command),
        )


@dataclasses.dataclass(frozen=True)
class Surroundings:
    """What the robot senses, world frame (build with :meth:`make`, which checks).

    Attributes:
      neighbour_position: ``(n, 2)`` other robots' centres (m).
      neighbour_velocity: ``(n, 2)`` their velocities (m/s).
      neighbour_radius: ``(n,)`` their body radii (m).
      neighbour_static: ``(n,)`` bool: robots that no longer move (arrived, stopped for
        good) are seen with a velocity-obstacle apex at their velocity, the others with
        the reciprocal apex ``(v_i + v_j) / 2`` (they take half the avoidance).
      disc_position, disc_radius: ``(m, 2)`` and ``(m,)`` static disc obstacles (m).
      segments: ``(s, 2, 2)`` static line obstacles ``[[x0, y0], [x1, y1]]`` (m).

    Everything may lie outside the sensing range: :func:`observe` keeps what the
    simulator would sense. The order of the neighbours only breaks exact ties of danger
    and distance, as the robot slots' order does in the simulator.
    """

    neighbour_position: np.ndarray
    neighbour_velocity: np.ndarray
    neighbour_radius: np.ndarray
    neighbour_static: np.ndarray
    disc_position: np.ndarray
    disc_radius: np.ndarray
    segments: np.ndarray

    @classmethod
    def make(
        cls,
        neighbour_position=(),
        neighbour_velocity=None,
        neighbour_radius=0.2,
        neighbour_static=False,
        disc_position=(),
        disc_radius=(),
        segments=(),
    ) -> Surroundings:
        """Checked float32 arrays; scalars broadcast over the neighbours. Velocities
        default to zero. Raises :class:`InputError` naming a bad argument."""
        position = _points("neighbour_position", neighbour_position, finite=False)
        n = position.shape[0]
        if neighbour_velocity is None:
            velocity = np.zeros((n, 2), _F32)
        else:
            velocity = _as_float32("neighbour_velocity", neighbour_velocity)
            if velocity.shape != (n, 2):
                raise InputError(
                    f"neighbour_velocity must have shape {(n, 2)}, got {velocity.shape}"
                )
        # One product proves both finite (a NaN or an infinity in either makes it so);
        # otherwise the checks of each, which name the culprit (or find an overflow).
        if n and not math.isfinite(np.vdot(position, velocity)):
            _float_array("neighbour_position", position)
            _float_array("neighbour_velocity", velocity)
        discs = _points("disc_position", disc_position)
        return cls(
            neighbour_position=position,
            neighbour_velocity=velocity,
            neighbour_radius=_radii("neighbour_radius", neighbour_radius, n),
            neighbour_static=_flags("neighbour_static", neighbour_static, n),
            disc_position=discs,
            disc_radius=_radii("disc_radius", disc_radius, discs.shape[0]),
            segments=_segments(segments),
        )


def _scalar(name: str, value: Any, low: float, high: float, low_open: bool = False):
    if isinstance(value, (float, np.floating)) and math.isfinite(value):
        v = _F32(value)  # the common case, without an array round trip
    else:
        array = _float_array(name, value)
        if array.shape != ():
            raise InputError(f"{name} must be a number, got shape {array.shape}")
        v = _F32(array)
    if not ((v > low if low_open else v >= low) and v <= high):
        bracket = "(" if low_open else "["
        raise InputError(
            f"{name} = {float(v)!r} is outside the allowed range {bracket}{low}, {high}]"
        )
    return v


def _vector(name: str, value: Any) -> np.ndarray:
    return np.array(_pair(name, value), _F32)


def _pair(name: str, value: Any) -> tuple[float, float]:
    """A checked ``(2,)`` vector as two Python floats holding float32 values."""
    # The common cases, a (2,) float array or a pair of numbers, without a NumPy call:
    # packing as C floats rounds to float32 as NumPy does, and raises where it would
    # overflow (then the general path below names the problem).
    pair = value
    if type(value) is np.ndarray:
        pair = value.tolist() if value.shape == (2,) and value.dtype.kind == "f" else None
    if type(pair) in (list, tuple) and len(pair) == 2:
        try:
            x, y = _FLOAT32_PAIR.unpack(_FLOAT32_PAIR.pack(*pair))
        except (struct.error, OverflowError, TypeError):
            pass
        else:
            if math.isfinite(x + y):
                return x, y
    x, y = _rows(name, _as_float32(name, value), (2,)).tolist()  # raises, naming the fault
    return x, y


def _heading(value: Any) -> np.float32:
    theta = _scalar("heading", value, -1e6, 1e6)
    # The simulator's headings are wrapped to (-pi, pi]; wrapping one that already is
    # would move it by a rounding step.
    if not -_PI < theta <= _PI:
        theta = _F32(wrap_angle(theta))
    return theta


def _heading_float(value: Any) -> float:
    """:func:`_heading` as a Python float; a float within (-pi, pi] without NumPy."""
    if type(value) is float:
        (theta,) = _FLOAT32.unpack(_FLOAT32.pack(value))
        if -_PI_FLOAT < theta <= _PI_FLOAT:
            return theta
    return float(_heading(value))


def _checked_ego(position, heading, velocity, goal, radius: float, command) -> _Ego:
    """:class:`_Ego` from :meth:`Controller.step`'s arguments, with the checks of
    :meth:`RobotState.make` (``radius`` and ``command`` are already checked floats)."""
    x, y = _pair("position", position)
    theta = _heading_float(heading)
    vx, vy = _pair("velocity", velocity)
    gx, gy = _pair("goal", goal)
    return _Ego(x, y, theta, vx, vy, gx, gy, radius, *command)


def _rows(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    array = _float_array(name, value)
    if array.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {array.shape}")
    return array


def _segments(value: Any) -> np.ndarray:
    if _is_empty_default(value):
        return _NO_SEGMENTS
    segments = _float_array("segments", value)
    if segments.size == 0:
        segments = segments.reshape(0, 2, 2)
    if segments.ndim != 3 or segments.shape[1:] != (2, 2):
        raise InputError(f"segments must have shape (s, 2, 2), got {segments.shape}")
    return segments


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


# What Surroundings.make holds for an argument left at its () default: shared, read-only.
_NO_POINTS = _read_only(np.empty((0, 2), _F32))
_NO_RADII = _read_only(np.empty(0, _F32))
_NO_SEGMENTS = _read_only(np.empty((0, 2, 2), _F32))


def _is_empty_default(value: Any) -> bool:
    """The ``()`` default of an optional argument (nothing sensed of that kind)."""
    return type(value) is tuple and not value


def _points(name: str, value: Any, finite: bool = True) -> np.ndarray:
    """``(n, 2)`` float32 points, checked finite unless ``finite`` is False (the caller
    checks them)."""
    if _is_empty_default(value):
        return _NO_POINTS
    array = _float_array(name, value) if finite else _as_float32(name, value)
    if array.size == 0:
        return array.reshape(0, 2)
    if array.ndim != 2 or array.shape[1] != 2:
        raise InputError(f"{name} must have shape (n, 2), got {array.shape}")
    return array


def _radii(name: str, value: Any, n: int) -> np.ndarray:
    if _is_number(value) and math.isfinite(value) and value >= 0.0:  # one radius for all
        array = np.empty(n, _F32)
        array.fill(value)
        return array
    if _is_empty_default(value) and n == 0:
        return _NO_RADII
    array = _float_array(name, value)
    if array.ndim == 0:
        array = np.full(n, array, _F32)
    if array.shape != (n,):
        raise InputError(f"{name} must be a number or have shape ({n},), got {array.shape}")
    if n and np.minimum.reduce(array) < 0.0:
        raise InputError(f"{name} must be >= 0, got {array.min()}")
    return array


def _flags(name: str, value: Any, n: int) -> np.ndarray:
    if type(value) is bool:  # one flag for all
        array = np.empty(n, bool)
        array.fill(value)
        return array
    array = np.asarray(value)
    if array.dtype != bool:
        raise InputError(f"{name} must be boolean, got {array.dtype}")
    array = np.broadcast_to(array, (n,)) if array.ndim == 0 else array
    if array.shape != (n,):
        raise InputError(f"{name} must be a bool or have shape ({n},), got {array.shape}")
    return array


class _Ego(NamedTuple):
    """The observing robot as Python floats holding float32 values (the per-robot
    arithmetic is scalar, where Python floats cost a tenth of a NumPy call): position
    ``(x, y)`` (m), heading (rad), velocity (m/s), goal (m), body radius (m) and the
    previous period's command ``(cx, cy)`` (m/s)."""

    x: float
    y: float
    heading: float
    vx: float
    vy: float
    gx: float
    gy: float
    radius: float
    cx: float
    cy: float

    @classmethod
    def of(cls, robot: RobotState) -> _Ego:
        x, y = robot.position.tolist()
        vx, vy = robot.velocity.tolist()
        gx, gy = robot.goal.tolist()
        cx, cy = robot.command.tolist()
        return cls(x, y, float(robot.heading), vx, vy, gx, gy, float(robot.radius), cx, cy)


# Up to this many disc candidates (robots and discs) the observation computes most of
# each one at a time in Python floats, about 1 us each; beyond it, all at once on
# float32 arrays (_disc_rows), whose ~40 NumPy calls cost as much as 35-40 of them.
_SCALAR_CANDIDATES = 32


def _disc_candidates(ego: _Ego, ego_radius: float, s: Surroundings, constants: EnvConstants):
    """The sensed disc candidates (neighbour robots, then static discs) as ``(-r_e, d,
    index, row)``: :func:`_observe`'s ranking key and the 8 features.

    The distances, which decide what is sensed and break most ties of the ranking, are
    computed on float32 arrays in the simulator's order of operations; the rest one
    candidate at a time in Python floats (float64, so equal to the simulator's float32
    to its round-off), which costs less than the ~40 NumPy calls of :func:`_disc_rows`
    for all candidates at once up to about 35 of them.
    """
    if len(s.neighbour_radius) + len(s.disc_radius) > _SCALAR_CANDIDATES:
        return _keyed(*_disc_rows(ego, ego_radius, s, constants), first=0)
    f = constants.floats
    sensing = f.sensing_range
    own_x, own_y, command_x, command_y = ego.vx, ego.vy, ego.cx, ego.cy
    # The relative velocity is v_cmd - v_j for a static neighbour, 2 v_cmd - v_i - v_j
    # for a moving one (each robot takes half the avoidance): its part without v_j.
    reciprocal_x, reciprocal_y = 2.0 * command_x - own_x, 2.0 * command_y - own_y
    candidates = []
    for i, ((rel_x, rel_y), distance_sq, distance, d, (vx, vy), radius, static) in enumerate(
        _disc_inputs(ego, s)
    ):
        if not distance <= sensing:  # the float32 comparison: both are float32 values
            continue
        combined = radius + ego_radius
        left_x, left_y, right_x, right_y = _cone_rays(rel_x, rel_y, distance, combined)
        if static:  # VO apex v_j
            apex_x, apex_y = vx, vy
            closing_x, closing_y = command_x - vx, command_y - vy
        else:  # RVO apex (v_i + v_j) / 2
            apex_x, apex_y = (own_x + vx) * 0.5, (own_y + vy) * 0.5
            closing_x, closing_y = reciprocal_x - vx, reciprocal_y - vy
        # Paper eq. 6 with offset = v_cmd - apex: cross(offset, left) >= 0 and
        # cross(offset, right) <= 0, a cross o_x l_y - o_y l_x compared as o_x l_y
        # >= o_y l_x (the same test: a difference is zero exactly when o_x l_y = o_y l_x).
        offset_x, offset_y = command_x - apex_x, command_y - apex_y
        inverse_time = 0.0
        if offset_x * left_y >= offset_y * left_x and offset_x * right_y <= offset_y * right_x:
            # disc_collision_time(-relative, closing, combined); -(-relative . v) is
            # relative . v.
            closing = rel_x * closing_x + rel_y * closing_y
            speed_sq = closing_x * closing_x + closing_y * closing_y
            gap = distance_sq - combined * combined
            inverse_time = _inverse_time(_scalar_collision_time(closing, speed_sq, gap), f)
        row = [apex_x, apex_y, left_x, left_y, right_x, right_y, d, inverse_time]
        candidates.append((-inverse_time, d, i, row))
    return candidates


def _disc_inputs(ego: _Ego, s: Surroundings):
    """Each disc candidate's ``(p_j - p_i, |p_j - p_i|^2, |p_j - p_i|, d, v_j, r_j,
    static)`` as Python values, the distances computed on float32 arrays as
    ``rvojax/observation.py`` computes them."""
    position, velocity, radius, static = _disc_arrays(s)
    relative = position - np.array([ego.x, ego.y], _F32)
    squared = relative * relative
    distance_sq = squared[:, 0] + squared[:, 1]
    distance = np.sqrt(distance_sq * (distance_sq > _TINY_SQ_0D))  # _safe_sqrt
    columns = (relative, distance_sq, distance, distance - radius, velocity, radius, static)
    return zip(*(column.tolist() for column in columns), strict=True)


def _cone_rays(rel_x: float, rel_y: float, distance: float, combined: float):
    """``geometry.disc_cone`` of one disc in Python floats: the unit left and right rays
    ``(l_x, l_y, r_x, r_y)`` at the bearing of ``relative`` +- ``asin(combined / max(
    distance, combined))``; coincident centres face the +x axis."""
    reach = distance if distance > combined else combined  # max(distance, combined, 1e-6)
    sin_half = combined / (reach if reach > 1e-6 else 1e-6)
    cos_sq = 1.0 - sin_half * sin_half
    cos_half = math.sqrt(cos_sq) if cos_sq > 1e-12 else 0.0
    axis_x, axis_y = (rel_x / distance, rel_y / distance) if distance > 0.0 else (1.0, 0.0)
    # rotate_by_sin(axis, +-sin_half) = cos * axis +- sin * perpendicular(axis).
    cos_x, cos_y = cos_half * axis_x, cos_half * axis_y
    sin_x, sin_y = sin_half * axis_x, sin_half * axis_y
    return cos_x - sin_y, cos_y + sin_x, cos_x + sin_y, cos_y - sin_x


def _keyed(rows: np.ndarray, sensed: np.ndarray, first: int):
    """:func:`_disc_candidates`' ``(-r_e, d, index, row)`` of the sensed columns of
    ``rows`` ``(8, C)``, candidate indices counted from ``first``."""
    index = np.flatnonzero(sensed)
    kept = rows[:, index].T.tolist()
    return [(-row[7], row[6], first + i, row) for i, row in zip(index.tolist(), kept, strict=True)]


def _disc_arrays(s: Surroundings):
    """``(position (C, 2), velocity (C, 2), radius (C,), static (C,))`` of the disc
    candidates: the neighbour robots, then the static discs (at rest, VO apex)."""
    if not len(s.disc_radius):
        return s.neighbour_position, s.neighbour_velocity, s.neighbour_radius, s.neighbour_static
    discs = len(s.disc_radius)
    return (
        np.concatenate([s.neighbour_position, s.disc_position]),
        np.concatenate([s.neighbour_velocity, np.zeros((discs, 2), _F32)]),
        np.concatenate([s.neighbour_radius, s.disc_radius]),
        np.concatenate([s.neighbour_static, np.ones(discs, bool)]),
    )


def _disc_columns(s: Surroundings):
    """``(x, y, v_x, v_y, radius, static)``, each ``(C,)``, of the disc candidates."""
    position, velocity, radius, static = _disc_arrays(s)
    return position[:, 0], position[:, 1], velocity[:, 0], velocity[:, 1], radius, static


def _disc_rows(ego: _Ego, ego_radius: float, s: Surroundings, constants: EnvConstants):
    """``(rows (8, C), sensed (C,))``: the observation rows ``[apex, left ray, right
    ray, d, r_e]`` of the disc candidates as ``rvojax/observation.py`` computes them,
    one row per feature, and which lie within the sensing range.

    Per coordinate on ``(C,)`` float32 arrays, in the simulator's order of operations
    (two-dimensional broadcasts cost NumPy several times a one-dimensional call).
    """
    px, py, vx, vy, radius, static = _disc_columns(s)
    rows = np.empty((len(NEIGHBOUR_FIELDS), len(radius)), _F32)
    apex_x, apex_y, left_x, left_y, right_x, right_y, distance_row, _ = rows
    # What the collision times need, gathered at once for the candidates inside a cone.
    hit_inputs = np.empty((6, len(radius)), _F32)
    rel_x, rel_y, closing_x, closing_y, combined, distance_sq = hit_inputs
    np.subtract(px, ego.x, out=rel_x)
    np.subtract(py, ego.y, out=rel_y)
    np.add(rel_x * rel_x, rel_y * rel_y, out=distance_sq)
    apart = distance_sq > _TINY_SQ_0D
    distance = np.sqrt(distance_sq * apart)  # _safe_sqrt, its mask kept
    sensed = distance <= constants.floats.sensing_range_operand
    np.add(radius, ego_radius, out=combined)
    sin_half = combined / np.maximum(np.maximum(distance, combined), _TINY_0D)
    cos_half = _safe_sqrt(_ONE - sin_half * sin_half)
    axis_x, axis_y = _axis(rel_x, rel_y, distance, distance_sq, apart)
    # rotate_by_sin(axis, +-sin_half) = cos * axis +- sin * perpendicular(axis): the left
    # ray (cos a_x - sin a_y, cos a_y + sin a_x) and the right one, sign for sign.
    cos_x, cos_y = cos_half * axis_x, cos_half * axis_y
    sin_x, sin_y = sin_half * axis_x, sin_half * axis_y
    np.subtract(cos_x, sin_y, out=left_x)
    np.add(cos_y, sin_x, out=left_y)
    np.add(cos_x, sin_y, out=right_x)
    np.subtract(cos_y, sin_x, out=right_y)
    np.subtract(distance, radius, out=distance_row)
    _apex_and_closing(ego, vx, vy, static, (apex_x, apex_y), (closing_x, closing_y))
    # Paper eq. 6 with offset = v_cmd - apex: cross(offset, left) >= 0 and cross(offset,
    # right) <= 0, each cross o_x l_y - o_y l_x compared as o_x l_y >= o_y l_x (the
    # same test: a float difference is zero exactly when its operands are equal).
    offset_x, offset_y = ego.cx - apex_x, ego.cy - apex_y
    inside = offset_x * left_y >= offset_y * left_x
    inside &= offset_x * right_y <= offset_y * right_x
    inside &= sensed
    hit = inside.nonzero()[0]
    rows[7] = 0.0
    if len(hit):
        rows[7, hit] = _inverse_times(hit_inputs[:, hit], constants)
    return rows, sensed


def _axis(rel_x, rel_y, distance, distance_sq, apart):
    """``safe_unit(relative)`` per coordinate: coincident centres face the +x axis."""
    if np.count_nonzero(apart) == len(apart):  # then distance is sqrt(distance_sq) itself
        inverse = _ONE / distance
        return rel_x * inverse, rel_y * inverse
    inverse = _ONE / np.sqrt(np.where(apart, distance_sq, _ONE))
    return np.where(apart, rel_x * inverse, _ONE), np.where(apart, rel_y * inverse, _ZERO)


def _apex_and_closing(ego: _Ego, vx, vy, static, apex, closing) -> None:
    """Write the cone apexes and the relative velocities of the collision times: RVO
    apex ``(v_i + v_j) / 2`` and ``2 v_cmd - v_i - v_j`` for moving neighbours (each
    takes half the avoidance), VO apex ``v_j`` and ``v_cmd - v_j`` for static ones."""
    for v, own, command, apex_row, closing_row in zip(
        (vx, vy), (ego.vx, ego.vy), (ego.cx, ego.cy), apex, closing, strict=True
    ):
        np.add(v, own, out=apex_row)  # (v_i + v_j) / 2, the simulator's operands
        apex_row *= _HALF
        # (2 v_cmd - v_i) - v_j: NumPy rounds the scalar part to float32, as the
        # simulator does (the float64 difference of two float32 values is exact).
        np.subtract(2.0 * command - own, v, out=closing_row)
        if np.count_nonzero(static):
            np.copyto(apex_row, v, where=static)
            np.copyto(closing_row, command - v, where=static)


def _inverse_times(hit_inputs: np.ndarray, constants: EnvConstants) -> list[float]:
    """``r_e`` of the disc candidates inside their cone, from their ``(6, h)`` relative
    positions, relative velocities, combined radii and squared distances.

    Only a few candidates lie inside their cone, so their collision times are computed
    one by one in Python floats (:func:`_collision_time`'s formula, in float64): a few
    scalar operations each instead of twenty NumPy calls for all of them.
    """
    inverse_times = []
    for rel_x, rel_y, velocity_x, velocity_y, reach, distance_sq in hit_inputs.T.tolist():
        # disc_collision_time(-relative, velocity, reach): -(-relative . v) = relative . v
        # and |-relative|^2 = distance_sq.
        time = _scalar_collision_time(
            rel_x * velocity_x + rel_y * velocity_y,
            velocity_x * velocity_x + velocity_y * velocity_y,
            distance_sq - reach * reach,
        )
        inverse_times.append(_inverse_time(time, constants.floats))
    return inverse_times


def _inverse_time(time: float, f: types.SimpleNamespace) -> float:
    """``r_e = 1 / (t_e + 0.2)`` of a collision time of a disc candidate (0 at or beyond
    the horizon), rounded to float32: candidates are ranked by the float32 value, as the
    simulator ranks them (``f``: :attr:`EnvConstants.floats`)."""
    if not time < f.disc_horizon:
        return 0.0
    return _FLOAT32.unpack(_FLOAT32.pack(1.0 / (time + f.inverse_time_offset)))[0]


def _scalar_collision_time(closing: float, speed_sq: float, gap: float) -> float:
    """:func:`_collision_time` of one pair, in Python floats (s; inf for none)."""
    if gap <= 0.0:
        return 0.0
    discriminant = closing * closing - speed_sq * gap
    if not (speed_sq > 1e-12 and closing > 0.0 and discriminant >= 0.0):
        return math.inf
    root = math.sqrt(discriminant) if discriminant > 1e-12 else 0.0
    return max(gap / (closing + root), 0.0)


def _segment_rows(ego: _Ego, ego_radius: float, segments: np.ndarray, constants: EnvConstants):
    """``(rows (8, S), nonempty (S,))`` of the segments, clipped to the sensing disc
    (rows as :func:`_disc_rows`'); ``nonempty`` marks those that reach into it. The
    general two-dimensional geometry: walls are few and rarer than neighbours."""
    position = np.array([ego.x, ego.y], _F32)
    command = np.array([ego.cx, ego.cy], _F32)
    radius = _F32(ego_radius)
    start, end, nonempty = _clip_segments(
        segments[:, 0], segments[:, 1], position, constants.sensing_range
    )
    left, right = _segment_cone(position, start, end, radius)
    inside = _in_cone(command, left, right)  # the apex is the origin
    time = _segment_collision_time(position, command, start, end, radius)
    time = np.where(inside, time, _INF)
    time = np.where(time < constants.segment_horizon, time, _INF)
    inverse_time = _ONE / (time + constants.inverse_time_offset)
    distance = _segment_distance(position, start, end)
    apex = np.zeros_like(left)
    columns = [apex, left, right, distance[:, None], inverse_time[:, None]]
    return np.concatenate(columns, axis=1).T, nonempty


def _length(x: float, y: float) -> float:
    """``norm`` of one vector (0 below 1e-6 m), in Python floats."""
    length_sq = x * x + y * y
    return math.sqrt(length_sq) if length_sq > 1e-12 else 0.0


def _desired_velocity(ego: _Ego, constants: EnvConstants) -> tuple[float, float]:
    """``v_des = desired_speed * unit(goal - p)``, zero within the goal tolerance."""
    dx, dy = ego.gx - ego.x, ego.gy - ego.y
    length = _length(dx, dy)
    if not length > constants.floats.goal_tolerance:
        return 0.0, 0.0
    speed = constants.floats.desired_speed
    return speed * (dx / length), speed * (dy / length)


def desired_velocity(position, goal, constants: EnvConstants) -> np.ndarray:
    """``v_des = desired_speed * unit(goal - p)``, zero within the goal tolerance; ``(2,)``
    float32 (m/s) from ``position`` and ``goal`` ``(2,)`` (m)."""
    x, y = (float(v) for v in np.asarray(position, _F32))
    gx, gy = (float(v) for v in np.asarray(goal, _F32))
    ego = _Ego(x, y, 0.0, 0.0, 0.0, gx, gy, 0.0, 0.0, 0.0)
    return np.array(_desired_velocity(ego, constants), _F32)


def observe(
    robot: RobotState, surroundings: Surroundings, constants: EnvConstants, kappa: int
) -> Observation:
    """The observation the simulator gives ``robot`` among ``surroundings``.

    Candidates are the neighbour robots and discs whose centre lies within the sensing
    range and the segments that reach into it, in that order; each yields ``[apex, left
    ray, right ray, d, r_e]`` with ``r_e = 1 / (t_e + 0.2)`` of the expected collision
    time of ``robot.command`` (of ``robot.velocity`` under
    ``constants.observation_judges_velocity``; 0 when outside the cone or beyond the
    horizon). They are
    ranked by descending ``r_e``, then ascending ``d``, then candidate order, and the
    ``kappa`` most dangerous are kept, the most dangerous in the last slot.

    Args:
      robot: :class:`RobotState` (its ``command`` is the previous period's).
      surroundings: :class:`Surroundings`.
      constants: :class:`EnvConstants` (e.g. ``policy.constants``).
      kappa: neighbour slots ``K`` (e.g. ``policy.kappa``).

    Returns:
      :class:`Observation` with ``(6,)``, ``(K, 8)`` and ``(K,)`` arrays.
    """
    return _observe(_Ego.of(robot), surroundings, constants, kappa)[0]


def _observe(ego: _Ego, surroundings: Surroundings, constants: EnvConstants, kappa: int):
    """``(observation, live)``: :func:`observe`'s result, and its ``(T, 8)`` rows that
    hold a neighbour (the last ``T`` slots), which the GRU reads."""
    if constants.observation_judges_velocity:
        ego = ego._replace(cx=ego.vx, cy=ego.vy)
    s = surroundings
    ego_radius = ego.radius + constants.floats.safety_margin
    candidates = []
    if len(s.neighbour_radius) or len(s.disc_radius):  # nobody around: no geometry
        candidates = _disc_candidates(ego, ego_radius, s, constants)
    if len(s.segments):
        rows, nonempty = _segment_rows(ego, ego_radius, s.segments, constants)
        candidates += _keyed(rows, nonempty, first=len(s.neighbour_radius) + len(s.disc_radius))
    # Most dangerous first: descending r_e, then ascending d, then candidate order (the
    # simulator's tie-break); the kappa most dangerous are kept, reversed, so that the
    # most dangerous is in the last slot.
    candidates.sort()
    count = min(kappa, len(candidates))
    neighbours = np.zeros((kappa, len(NEIGHBOUR_FIELDS)), _F32)
    mask = np.zeros(kappa, bool)
    if count:
        neighbours[kappa - count :] = [row for *_, row in candidates[count - 1 :: -1]]
        mask[kappa - count :] = True
    v_des = _desired_velocity(ego, constants)
    proprio = np.array([ego.vx, ego.vy, *v_des, ego.heading, ego_radius], _F32)
    return Observation(proprio, neighbours, mask), neighbours[kappa - count :]


# ------------------------------------------------------------------- command to motion


def _command(vx: float, vy: float, ax: float, ay: float, c: EnvConstants) -> tuple[float, float]:
    """``v_cmd = v + mu a`` clipped to the per-component box, then to the speed limit
    (``rvojax.kinematics.command_velocity``), in Python floats (m/s)."""
    c = c.floats
    mu, limit = c.action_scale, c.max_velocity_component
    x = min(max(vx + mu * ax, -limit), limit)
    y = min(max(vy + mu * ay, -limit), limit)
    speed = _length(x, y)
    if speed > c.max_speed:
        scale = c.max_speed / max(speed, 1e-6)
        x, y = x * scale, y * scale
    return x, y


def command_velocity(velocity, action, constants: EnvConstants) -> np.ndarray:
    """``v_cmd = v + mu a`` clipped to the per-component box, then to the speed limit;
    ``(2,)`` float32 m/s (``rvojax.kinematics.command_velocity``) from ``velocity`` (m/s)
    and ``action``, ``(2,)`` each."""
    vx, vy = (float(v) for v in np.asarray(velocity, _F32))
    ax, ay = (float(a) for a in np.asarray(action, _F32))
    return np.array(_command(vx, vy, ax, ay, constants), _F32)


def omni_to_unicycle(command, heading, constants: EnvConstants) -> tuple[float, float]:
    """Paper eq. 4: the ``(v, omega)`` (m/s, rad/s) that track ``command`` (``(2,)``)
    from ``heading`` (``rvojax.kinematics.omni_to_unicycle``): turn at ``-delta / tau``
    within ``+-omega_max`` (not inside the deadband), drive at ``max(0, |v_cmd| cos
    delta)``, and stand still at or below the stop speed. In Python floats."""
    x, y = float(command[0]), float(command[1])
    speed = _length(x, y)
    c = constants.floats
    if not speed > c.stop_speed:
        return 0.0, 0.0
    # wrap(heading - atan2(v_y, v_x)) to (-pi, pi], as geometry.wrap_angle.
    delta = math.pi - (math.pi - (float(heading) - math.atan2(y, x))) % (2.0 * math.pi)
    limit = c.max_angular_speed
    omega = min(max(-delta / c.turn_time_constant, -limit), limit)
    if abs(delta) < c.heading_deadband:
        omega = 0.0
    return max(0.0, speed * math.cos(delta)), omega


class Control(NamedTuple):
    """The outcome of one control period.

    Attributes:
      linear: forward speed ``v`` to track (m/s, never negative).
      angular: turn rate ``omega`` (rad/s, counter-clockwise positive).
      command: ``(2,)`` the commanded world-frame velocity (m/s); pass it as the next
        period's ``RobotState.command``.
      action: ``(2,)`` the network's action in ``[-1, 1]`` (zero once arrived).
      observation: the :class:`Observation` the network read (None once arrived).
      arrived: the robot is within the goal tolerance and stands still.
    """

    linear: float
    angular: float
    command: np.ndarray
    action: np.ndarray
    observation: Observation | None
    arrived: bool


def control(policy: ExportedPolicy, robot: RobotState, surroundings: Surroundings) -> Control:
    """One control period of ``robot``: observation, network, command, ``(v, omega)``.

    A robot within the goal tolerance has arrived and is commanded to stand still, as
    the simulator stops a robot for good the step it arrives. Pure: the caller carries
    ``Control.command`` into the next period's :class:`RobotState` (:class:`Controller`
    does that).
    """
    return _control(policy, _Ego.of(robot), surroundings)


def _control(policy: ExportedPolicy, ego: _Ego, surroundings: Surroundings) -> Control:
    c = policy.constants
    if not _length(ego.gx - ego.x, ego.gy - ego.y) > c.floats.goal_tolerance:
        zero = np.zeros(2, _F32)
        return Control(0.0, 0.0, zero, zero, None, True)
    obs, live = _observe(ego, surroundings, c, policy.kappa)
    action = _act_one(policy.network, obs.proprio, live)
    command = np.array(_command(ego.vx, ego.vy, *action.tolist(), c), _F32)
    # The conversion reads the float32 command, as the simulator's does.
    linear, angular = omni_to_unicycle(command.tolist(), ego.heading, c)
    return Control(linear, angular, command, action, obs, False)


class Controller:
    """A policy driving one robot, called once per control period (``constants.dt``).

    It carries the command of the previous call, which the observation judges against
    the current cones (``r_e``, unless ``constants.observation_judges_velocity``),
    exactly as the simulator carries it from step to step.
    Call :meth:`reset` when the robot starts a new run (or after it was driven by
    something else), so the next observation sees a zero previous command.

    Args:
      policy: an :class:`ExportedPolicy` (:func:`load`) or an export directory.
      radius: this robot's body radius (m); default the policy's training radius.
    """

    def __init__(self, policy: ExportedPolicy | str | Path, radius: float | None = None):
        self.policy = policy if isinstance(policy, ExportedPolicy) else load(policy)
        radius = self.policy.body_radius if radius is None else radius
        if radius is None:
            raise InputError("radius is required: the export records no single body radius")
        self.radius = _scalar("radius", radius, 0.0, 1e3, low_open=True)
        self.last: Control | None = None
        self._command = (0.0, 0.0)  # the previous period's, as Python floats

    def reset(self) -> None:
        """Forget the previous command (a new run starts from rest)."""
        self.last = None
        self._command = (0.0, 0.0)

    def step(
        self,
        position,
        heading,
        velocity,
        goal,
        *,
        neighbour_position=(),
        neighbour_velocity=None,
        neighbour_radius=0.2,
        neighbour_static=False,
        disc_position=(),
        disc_radius=(),
        segments=(),
    ) -> tuple[float, float]:
        """The ``(v, omega)`` (m/s, rad/s) to track for the next control period.

        Args: the robot's ``position (2,)`` (m), ``heading`` (rad), world-frame
        ``velocity (2,)`` (m/s) and ``goal (2,)`` (m), and its surroundings as in
        :meth:`Surroundings.make`. The full outcome is kept in :attr:`last`.

        Raises:
          InputError: an argument of the wrong shape, non-finite or out of range.
        """
        ego = _checked_ego(position, heading, velocity, goal, float(self.radius), self._command)
        surroundings = Surroundings.make(
            neighbour_position,
            neighbour_velocity,
            neighbour_radius,
            neighbour_static,
            disc_position,
            disc_radius,
            segments,
        )
        self.last = _control(self.policy, ego, surroundings)
        self._command = tuple(self.last.command.tolist())
        return self.last.linear, self.last.angular
