"""Write and check an export directory (docs/deployment.md has its schema).

:func:`export_policy` writes, for one policy and the simulator constants it is deployed
with (by default its evaluation setting, :meth:`rvojax.policy.Policy.evaluation_params`):

* ``params.npz``: the parameters the action depends on (the encoder the actor reads and
  the actor MLP; not the critic), float32, one plain array per name, no pickles.
* ``act.stablehlo``: ``jax.export`` of the policy's own batched ``act`` function
  (:func:`rvojax.policy.make_inference_fn`, parameters baked in) for CPU and CUDA, with a
  symbolic batch dimension. The neighbour count is fixed at ``kappa``: the GRU is
  unrolled over its ``kappa`` slots in Python, which needs a concrete length.
* ``rvojax_runtime.py``: a copy of :mod:`rvojax.runtime`, the NumPy-only runtime.
* ``act.onnx`` (with ``onnx=True``): the same function as an ONNX model
  (:mod:`rvojax.export.onnx_model`), batch symbolic, neighbour count ``kappa``.
* ``policy.json``, written last: format version, network config, observation layout,
  every ``EnvParams`` field (serialized generically, so new fields are recorded without
  a change here), ``kappa``, versions, the source policy file's SHA-256 and every other
  file's size and SHA-256.

:func:`check_export` then loads the directory with the NumPy runtime and compares its
actions, the StableHLO artifact's and the ONNX model's, with the JAX policy's.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import rvojax
from rvojax import runtime
from rvojax.env import EnvParams
from rvojax.export.onnx_model import ONNX_FILE, build_onnx_model, onnx_session, run_onnx
from rvojax.observation import NEIGHBOUR_DIM, PROPRIO_DIM, Observation
from rvojax.policy import CheckpointError, Policy, load_policy, resolve_policy_path
from rvojax.serialization import to_dict

ExportError = runtime.ExportError

STABLEHLO_FILE = "act.stablehlo"
# One set of artifacts runs on a CPU or an NVIDIA GPU; lowering for CUDA needs no GPU.
STABLEHLO_PLATFORMS = ("cpu", "cuda")
EXPORT_FILES = (runtime.PARAMS_FILE, STABLEHLO_FILE, runtime.RUNTIME_FILE)
OPTIONAL_FILES = (ONNX_FILE,)
# Largest action difference check_export accepts between the three implementations;
# float32 round-off is ~1e-6 (tests/test_export.py holds them to 1e-5 on episodes).
CHECK_TOLERANCE = 1e-4
# Observations check_export also runs one at a time through the single-robot path.
SINGLE_CHECKS = 16

_PROPRIO_DOC = (
    "world frame: actual velocity (m/s), desired velocity desired_speed * unit(goal - p), "
    "zero within goal_tolerance (m/s), heading wrapped to (-pi, pi] (rad), R_c = body "
    "radius + safety_margin (m)"
)
_NEIGHBOUR_DOC = (
    "per sensed robot, static disc or segment: cone apex (RVO (v_i + v_j) / 2 for moving "
    "robots, VO v_j for static robots and discs, the origin for segments; m/s), unit left "
    "and right rays, d = centre distance minus the neighbour's radius (point-to-segment "
    "distance for segments; m), r_e = 1 / (t_e + inverse_time_offset) of the expected "
    "collision time t_e of the previous period's command (0: none expected; 1/s). "
    "Ordered by ascending danger (ascending r_e, ties descending d), the last kappa kept: "
    "the most dangerous neighbour is in the last slot; unused slots come first, all zero"
)
_ACTION_DOC = (
    "deterministic action (tanh of the actor's mean) a in [-1, 1]^2: v_cmd = v + "
    "action_scale * a, clipped per component to max_velocity_component and to max_speed, "
    "then tracked by the omni-to-unicycle conversion (paper eq. 4)"
)


def actor_arrays(policy: Policy) -> dict[str, np.ndarray]:
    """The parameters ``act`` reads, named as ``params.npz`` names them.

    ``encoder/...`` is the encoder the actor reads (``encoder`` with a shared encoder,
    ``actor_encoder`` otherwise) and ``actor/layers/<i>/{kernel,bias}`` the actor MLP's
    layers in order, the 2-wide output layer last. Float32 NumPy arrays.
    """
    tree = policy.params["params"]
    network = policy.config.network
    encoder = tree["encoder" if network.shared_encoder else "actor_encoder"]
    arrays = {}
    for module in ("forward_gru", "backward_gru", "layer_norm"):
        for name, value in encoder[module].items():
            arrays[f"encoder/{module}/{name}"] = value
    layers = [f"dense_{i}" for i in range(len(network.actor_hidden))] + ["out"]
    for i, layer in enumerate(layers):
        for name in ("kernel", "bias"):
            arrays[f"actor/layers/{i}/{name}"] = tree["actor"][layer][name]
    return {name: np.asarray(value, np.float32) for name, value in arrays.items()}


def _act_function(policy: Policy):
    """``act(proprio (B, 6), neighbours (B, K, 8), neighbour_mask (B, K)) -> (B, 2)``:
    the policy's own inference function with its parameters closed over."""

    def act(proprio: jax.Array, neighbours: jax.Array, neighbour_mask: jax.Array) -> jax.Array:
        return policy.act_fn(policy.params, Observation(proprio, neighbours, neighbour_mask))

    return act


def _signature(k: int) -> dict[str, Any]:
    """What both compiled artifacts' policy.json entries share: inputs and outputs
    (names, shapes, dtypes) and which dimensions are symbolic or fixed."""
    return {
        "inputs": [
            {"name": "proprio", "shape": ["batch", PROPRIO_DIM], "dtype": "float32"},
            {"name": "neighbours", "shape": ["batch", k, NEIGHBOUR_DIM], "dtype": "float32"},
            {"name": "neighbour_mask", "shape": ["batch", k], "dtype": "bool"},
        ],
        "outputs": [{"name": "action", "shape": ["batch", 2], "dtype": "float32"}],
        "symbolic_dimensions": ["batch"],
        "fixed_dimensions": {"kappa": k},
    }


def _export_stablehlo(policy: Policy) -> tuple[bytes, dict[str, Any]]:
    """The serialized ``jax.export`` artifact of ``act`` and its policy.json entry."""
    (batch,) = jax.export.symbolic_shape("batch")
    k = policy.config.kappa
    args = (
        jax.ShapeDtypeStruct((batch, PROPRIO_DIM), jnp.float32),
        jax.ShapeDtypeStruct((batch, k, NEIGHBOUR_DIM), jnp.float32),
        jax.ShapeDtypeStruct((batch, k), jnp.bool_),
    )
    exported = jax.export.export(jax.jit(_act_function(policy)), platforms=STABLEHLO_PLATFORMS)(
        *args
    )
    entry = {
        "file": STABLEHLO_FILE,
        "call": "jax.export.deserialize(data).call(proprio, neighbours, neighbour_mask)",
        **_signature(k),
        "platforms": list(exported.platforms),
        "calling_convention_version": exported.calling_convention_version,
        "jax_version": jax.__version__,
    }
    return bytes(exported.serialize()), entry


def load_stablehlo(directory: str | os.PathLike) -> jax.export.Exported:
    """The deserialized ``act.stablehlo`` of an export directory; call it with
    ``.call(proprio, neighbours, neighbour_mask)``."""
    return jax.export.deserialize(bytearray((Path(directory) / STABLEHLO_FILE).read_bytes()))


def _training_body_radius(policy: Policy) -> float | None:
    """The body radius of every training scenario, or None if they differ."""
    radii = set()
    for stage in policy.config.stages:
        scenario = stage.scenario()
        for member in getattr(scenario, "scenarios", (scenario,)):
            radii.add(getattr(member, "body_radius", None))
    return float(radii.pop()) if len(radii) == 1 and None not in radii else None


def policy_metadata(
    policy: Policy,
    env_params: EnvParams,
    source: dict[str, Any],
    stablehlo: dict[str, Any],
    files: dict[str, dict[str, Any]],
    onnx: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``policy.json`` object of an export (schema in docs/deployment.md)."""
    k = policy.config.kappa
    arrays = actor_arrays(policy)
    return {
        "format": runtime.FORMAT,
        "format_version": runtime.FORMAT_VERSION,
        "rvojax_version": rvojax.__version__,
        "source": source,
        "network": to_dict(policy.config.network),
        "kappa": k,
        "observation": {
            "proprio": {
                "shape": ["batch", PROPRIO_DIM],
                "dtype": "float32",
                "fields": list(runtime.PROPRIO_FIELDS),
                "description": _PROPRIO_DOC,
            },
            "neighbours": {
                "shape": ["batch", k, NEIGHBOUR_DIM],
                "dtype": "float32",
                "fields": list(runtime.NEIGHBOUR_FIELDS),
                "description": _NEIGHBOUR_DOC,
            },
            "neighbour_mask": {
                "shape": ["batch", k],
                "dtype": "bool",
                "description": "true where a neighbour slot holds a neighbour",
            },
        },
        "action": {"shape": ["batch", 2], "dtype": "float32", "description": _ACTION_DOC},
        "env_params": to_dict(env_params),
        "env_defaults": to_dict(EnvParams()),
        "training_env_params": to_dict(policy.config.env),
        "robot": {"body_radius": _training_body_radius(policy)},
        "params": {
            "file": runtime.PARAMS_FILE,
            "count": int(sum(a.size for a in arrays.values())),
            "arrays": {name: list(a.shape) for name, a in sorted(arrays.items())},
        },
        "stablehlo": stablehlo,
        "onnx": onnx,
        "files": files,
    }


def _source(policy: Policy | str | os.PathLike) -> tuple[Policy, dict[str, Any]]:
    """The policy and its ``source`` entry: the name, the file and its SHA-256 (None for
    a policy that no file backs, e.g. one built from in-memory parameters)."""
    if isinstance(policy, Policy):
        loaded, name = policy, policy.name
    else:
        loaded, name = load_policy(policy), str(policy)
    try:
        file = resolve_policy_path(name)
    except CheckpointError:
        file = None
    return loaded, {
        "name": name,
        "config_name": loaded.config.name,
        "file": None if file is None else str(file),
        "sha256": None if file is None else runtime.sha256_file(file),
    }


def _prepare_out_dir(out_dir: Path) -> None:
    """Create ``out_dir``, or accept an existing one that is empty or holds only an
    earlier export's files (which are replaced)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"{out_dir}: exists and is not a directory")
    if out_dir.is_dir():
        known = {runtime.POLICY_JSON, *EXPORT_FILES, *OPTIONAL_FILES, *runtime.IGNORED_ENTRIES}
        others = sorted(p.name for p in out_dir.iterdir() if p.name not in known)
        if others:
            raise ExportError(
                f"{out_dir}: holds files that are not an export's ({others[:3]}); export into "
                "a new or empty directory"
            )
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ExportError(f"{out_dir}: cannot create the directory ({error})") from error


def _write_atomic(file: Path, data: bytes) -> dict[str, Any]:
    """Write ``data`` to a temporary file beside ``file`` and rename it into place;
    returns its ``files`` entry (size and SHA-256)."""
    fd, tmp = tempfile.mkstemp(dir=file.parent, prefix=f".{file.name}-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, file)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return {"bytes": len(data), "sha256": runtime.sha256_file(file)}


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    with tempfile.TemporaryFile() as f:
        np.savez(f, **arrays)
        f.seek(0)
        return f.read()


def _onnx_model(policy: Policy, arrays: dict[str, np.ndarray]) -> tuple[bytes, dict[str, Any]]:
    """The serialized ``act.onnx`` of ``policy``, built from its ``params.npz`` arrays,
    and its policy.json entry."""
    k = policy.config.kappa
    model = build_onnx_model(arrays, policy.config.network.activation, k, doc=_ACTION_DOC)
    entry = {
        "file": ONNX_FILE,
        "call": "onnxruntime.InferenceSession(path).run(['action'], {'proprio': ..., "
        "'neighbours': ..., 'neighbour_mask': ...})",
        **_signature(k),
        "opset": model.opset_import[0].version,
        "ir_version": model.ir_version,
    }
    return model.SerializeToString(), entry


def export_policy(
    policy: Policy | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    env_params: EnvParams | None = None,
    check: bool = True,
    onnx: bool = False,
) -> Path:
    """Write the export directory of ``policy``; returns ``out_dir`` as a Path.

    Args:
      policy: a :class:`~rvojax.policy.Policy`, or what :func:`rvojax.policy.load_policy`
        reads: a shipped name (``"default"``), a policy directory or ``policy.npz``, or a
        training run directory (its ``best/`` policy).
      out_dir: a new or empty directory, or an earlier export (its files are replaced).
      env_params: the simulator constants the policy is deployed with; default the
        policy's evaluation setting (``policy.evaluation_params()``: the paper's test
        protocol with the policy's own ``mu``).
      check: afterwards, load the directory with the NumPy runtime and compare its
        actions, the StableHLO artifact's and the ONNX model's with the JAX policy's
        (:func:`check_export`).
      onnx: also write ``act.onnx`` (needs ``pip install 'rvojax[onnx]'``).

    Raises:
      ExportError: an unusable ``out_dir``, a missing ONNX package, or a failed check.
      rvojax.policy.CheckpointError: a missing, corrupt or incompatible policy.
    """
    loaded, source = _source(policy)
    env_params = loaded.evaluation_params() if env_params is None else env_params
    if not isinstance(env_params, EnvParams):
        raise ExportError(f"env_params must be EnvParams, got {type(env_params).__name__}")
    out = Path(out_dir)
    arrays = actor_arrays(loaded)
    onnx_bytes, onnx_entry = _onnx_model(loaded, arrays) if onnx else (None, None)
    _prepare_out_dir(out)
    serialized, stablehlo = _export_stablehlo(loaded)
    files = {
        runtime.PARAMS_FILE: _write_atomic(out / runtime.PARAMS_FILE, _npz_bytes(arrays)),
        STABLEHLO_FILE: _write_atomic(out / STABLEHLO_FILE, serialized),
        runtime.RUNTIME_FILE: _write_atomic(
            out / runtime.RUNTIME_FILE, Path(runtime.__file__).read_bytes()
        ),
    }
    if onnx_bytes is not None:
        files[ONNX_FILE] = _write_atomic(out / ONNX_FILE, onnx_bytes)
    elif (out / ONNX_FILE).exists():  # an earlier export's: it would not match this one
        (out / ONNX_FILE).unlink()
    # policy.json last: a directory whose writing was interrupted fails the runtime's
    # checks (its files do not match the listing) instead of loading half an export.
    meta = policy_metadata(loaded, env_params, source, stablehlo, files, onnx_entry)
    _write_atomic(out / runtime.POLICY_JSON, (json.dumps(meta, indent=2) + "\n").encode())
    if check:
        check_export(out, loaded)
    return out


def sample_observations(kappa: int, count: int = 64, seed: int = 0) -> tuple[np.ndarray, ...]:
    """``(proprio (count, 6), neighbours (count, K, 8), mask (count, K))``: synthetic
    observations in the simulator's ranges, every neighbour count from 0 to ``kappa``
    (padding first), for a quick agreement check."""
    rng = np.random.default_rng(seed)
    proprio = rng.uniform(-1.5, 1.5, (count, PROPRIO_DIM)).astype(np.float32)
    proprio[:, 4] = rng.uniform(-np.pi, np.pi, count)
    proprio[:, 5] = 0.4
    neighbours = rng.uniform(-1.5, 1.5, (count, kappa, NEIGHBOUR_DIM)).astype(np.float32)
    neighbours[..., 6] = rng.uniform(0.0, 4.0, (count, kappa))
    neighbours[..., 7] = rng.uniform(0.0, 5.0, (count, kappa))
    used = np.arange(count) % (kappa + 1)
    mask = np.arange(kappa)[None, :] >= kappa - used[:, None]
    return proprio, np.where(mask[..., None], neighbours, 0.0).astype(np.float32), mask


def check_export(out_dir: str | os.PathLike, policy: Policy) -> dict[str, float]:
    """Load ``out_dir`` with the NumPy runtime and compare, on :func:`sample_observations`,
    its actions and the StableHLO artifact's with ``policy``'s JAX actions.

    The NumPy runtime acts on them as a batch and, for the first 16, one observation at a
    time: a single observation (a robot's controller) takes its own path through the
    network (``rvojax.runtime.SingleRobotLayout``).

    With an ``act.onnx`` in the directory, ONNX Runtime's actions are compared too.

    Returns:
      ``{"numpy": max |difference|, "numpy_single": ..., "stablehlo": ...}``, and
      ``"onnx"`` with an ONNX model.

    Raises:
      ExportError: the directory does not load, or a difference exceeds
        :data:`CHECK_TOLERANCE`.
    """
    exported = runtime.load(out_dir)
    proprio, neighbours, mask = sample_observations(policy.config.kappa)
    reference = np.asarray(policy.act(Observation(*map(jnp.asarray, (proprio, neighbours, mask)))))
    first = (proprio[:SINGLE_CHECKS], neighbours[:SINGLE_CHECKS], mask[:SINGLE_CHECKS])
    actions = {
        "numpy": exported.act(proprio, neighbours, mask),
        "numpy_single": np.stack([exported.act(*one) for one in zip(*first, strict=True)]),
        "stablehlo": np.asarray(load_stablehlo(out_dir).call(proprio, neighbours, mask)),
    }
    if ONNX_FILE in exported.metadata["files"]:
        session = onnx_session(Path(out_dir) / ONNX_FILE)
        actions["onnx"] = run_onnx(session, proprio, neighbours, mask)
    errors = {name: float(np.max(np.abs(a - reference[: len(a)]))) for name, a in actions.items()}
    bad = {name: e for name, e in errors.items() if not e <= CHECK_TOLERANCE}
    if bad:
        raise ExportError(
            f"{out_dir}: exported actions differ from the JAX policy's by {bad} (allowed "
            f"{CHECK_TOLERANCE})"
        )
    return errors
