"""Policies: the one inference function, and the ``policy.npz`` file format.

Every consumer of a trained network (evaluation, the trainer's validation, notebooks,
export) acts through :func:`make_inference_fn`, brax-style::

    policy = load_policy("default")          # or a run directory / policy.npz
    act = policy.act_fn                      # pure: act(params, obs) -> (..., N, 2)
    action = act(policy.params, obs)         # traceable: jit, vmap, grad all work
    action = policy.act(obs)                 # the same, jitted, with its own params

``act`` is the deterministic RL-RVO action ``tanh(actor(encoder(obs)))`` (the Gaussian's
mean), scaled to the environment's action box by the environment, not here.

A policy file (``policy.npz``) holds the parameters and the training config in one NumPy
archive, written to a temporary file and atomically renamed; it needs only NumPy to read
and is never unpickled. This is what ships in ``rvojax/policies/<name>/``, what a run's
``best/`` and ``final/`` hold, and what :func:`load_policy` reads. Every failure to read
(missing, corrupt, incompatible) raises :class:`CheckpointError` with the path and the
reason.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.config import TrainConfig
from rvojax.env import EnvParams, EnvState
from rvojax.networks import ActorCritic, NetworkConfig, gaussian_sample, init_params
from rvojax.observation import Observation
from rvojax.serialization import from_dict, to_dict
from rvojax.validation import ConfigError

Array = jax.Array
ActFn = Callable[[Any, Observation], Array]

POLICY_FILE = "policy.npz"
POLICY_FORMAT = 1
PACKAGE_POLICIES = Path(__file__).parent / "policies"
_PARAM_PREFIX = "param:"
_TEMP_PREFIX = ".policy-"
# A policy's JSON header (config and metadata) is a few KB; anything far larger is not one.
_MAX_HEADER_BYTES = 1 << 20


class CheckpointError(RuntimeError):
    """A checkpoint or policy that cannot be used: missing, corrupt or incompatible."""


# ------------------------------------------------------------------------- inference


@functools.cache
def make_inference_fn(network: NetworkConfig) -> ActFn:
    """The pure policy function of an architecture: ``act(params, obs) -> action``.

    ``obs`` is an :class:`~rvojax.observation.Observation` with any leading batch axes
    ``(..., N, ...)``; the action is ``(..., N, 2)`` in ``[-1, 1]`` (the deterministic
    mean action). Not jitted, so it traces inline into the caller's program; cached per
    architecture, so equal configs share one function (and one jit cache entry).
    """
    model = ActorCritic(network)

    def act(params: Any, obs: Observation) -> Array:
        return model.apply(params, obs, method=ActorCritic.action_mean)

    return act


@functools.cache
def _jitted(act: ActFn) -> ActFn:
    return jax.jit(act)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyController:
    """``act(params, ·)`` behind the :class:`~rvojax.controller.Controller` interface.

    ``params`` is an ordinary (possibly traced) pytree field, so a program compiled with
    one policy's parameters as an argument serves every policy of the same architecture.

    ``sample``: act with a draw of the policy's Gaussian, ``mean + exp(log_std) N(0, 1)``
    (what training acts with, :func:`rvojax.ppo.sample_action`), from ``key``, instead of
    the deterministic mean. The paper's protocol acts with the mean; sampling is a probe
    of how much the mean's own failure modes cost (``python eval.py --policy
    NAME:sampled``).
    """

    act_fn: ActFn
    params: Any
    name: str = "policy"
    sample: bool = False

    def __call__(self, key: Array, obs: Observation, state: EnvState, params: EnvParams) -> Array:
        del state, params  # observation only
        mean = self.act_fn(self.params, obs)
        if not self.sample:
            return mean
        return gaussian_sample(mean, self.params["params"]["log_std"], key)


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A trained RL-RVO policy ready to act.

    Attributes:
      name: the name or path it was loaded from.
      config: the training config (network, env parameters it was trained with).
      params: the network parameters (plain nested dict of arrays).
      act_fn: the pure ``act(params, obs) -> action`` of :func:`make_inference_fn`.
      extra: metadata stored with the policy (e.g. its validation results).
    """

    name: str
    config: TrainConfig
    params: Any
    act_fn: ActFn
    extra: dict[str, Any]

    def act(self, obs: Observation) -> Array:
        """Jitted ``act_fn(self.params, obs)``: ``(..., N, ...) -> (..., N, 2)``."""
        return _jitted(self.act_fn)(self.params, obs)

    def evaluation_params(self, **overrides: Any) -> EnvParams:
        """The paper's evaluation setting with this policy's action scale ``mu`` and the
        other fields it was trained for (:data:`rvojax.env.POLICY_FIELDS`)."""
        values = self.config.env.policy_fields()
        values.update(overrides)
        return EnvParams.evaluation(**values)

    @property
    def controller(self) -> PolicyController:
        return PolicyController(self.act_fn, self.params, self.name)


def policy_from_params(
    config: TrainConfig, params: Any, name: str = "trained", extra: dict[str, Any] | None = None
) -> Policy:
    """Wrap in-memory parameters (e.g. a training run's) as a :class:`Policy`."""
    return Policy(name, config, params, make_inference_fn(config.network), extra or {})


def load_policy(path_or_name: str | os.PathLike = "default") -> Policy:
    """Load a policy by shipped name (``"default"``), directory, file or run directory."""
    params, config, extra = read_policy(path_or_name)
    return policy_from_params(config, params, str(path_or_name), extra)


# ----------------------------------------------------------------------- policy files


def _named_leaves(tree: Any) -> dict[str, Any]:
    return {
        "/".join(str(getattr(p, "key", p)) for p in path): leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
    }


def _flatten(tree: Any) -> dict[str, np.ndarray]:
    return {name: np.asarray(leaf) for name, leaf in _named_leaves(tree).items()}


def _unflatten(flat: dict[str, np.ndarray]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def save_policy(
    path: str | os.PathLike, params: Any, config: TrainConfig, extra: dict[str, Any] | None = None
) -> Path:
    """Write ``params`` and ``config`` to ``path/policy.npz`` atomically; returns the file.

    The file is written to a hidden temporary file beside it and renamed into place, so
    a reader never sees half a policy. A writer killed outright (SIGKILL, power loss)
    cannot clean up after itself: such leftovers are removed by the next save into the
    same directory. The file gets the usual permissions (``0666`` less the umask).
    """
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    for stale in directory.glob(f"{_TEMP_PREFIX}*.npz"):
        stale.unlink(missing_ok=True)
    header = {"format": POLICY_FORMAT, "config": to_dict(config), "extra": extra or {}}
    arrays = {f"{_PARAM_PREFIX}{k}": v for k, v in _flatten(params).items()}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=_TEMP_PREFIX, suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide it from other users
        os.replace(tmp, directory / POLICY_FILE)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return directory / POLICY_FILE


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def shipped_policies() -> list[str]:
    """Names of the policies shipped in ``rvojax/policies/``."""
    return sorted(d.name for d in PACKAGE_POLICIES.glob("*") if (d / POLICY_FILE).is_file())


def resolve_policy_path(path_or_name: str | os.PathLike) -> Path:
    """A policy file from a name shipped in the package, a policy directory, a
    ``policy.npz`` file, or a training run directory (its ``best/`` policy, else its
    ``final/`` one)."""
    text = str(path_or_name)
    candidates = []
    if os.sep not in text and not text.endswith(".npz"):
        candidates.append(PACKAGE_POLICIES / text / POLICY_FILE)
    p = Path(text)
    candidates += [p, p / POLICY_FILE, p / "best" / POLICY_FILE, p / "final" / POLICY_FILE]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise CheckpointError(
        f"no policy found at {text!r}: expected a shipped policy name {shipped_policies()}, a "
        "directory "
        f"with {POLICY_FILE}, a {POLICY_FILE} file, or a training run directory with best/ "
        "or final/"
    )


def read_policy(path_or_name: str | os.PathLike) -> tuple[Any, TrainConfig, dict[str, Any]]:
    """``(params, config, extra)`` of a policy, checked against its own architecture.

    Every array's shape and dtype is checked from its ``.npy`` header before any data is
    read (a small file cannot expand into gigabytes), and every parameter must be finite
    and of a real floating type.
    """
    file = resolve_policy_path(path_or_name)
    if not zipfile.is_zipfile(file):
        raise CheckpointError(f"{file}: corrupt or unreadable policy file (not an .npz archive)")
    try:
        with zipfile.ZipFile(file) as archive:
            members = _npy_members(archive)
            header = _read_header(archive, members, file)
            config = _header_config(header, file)
            flat = _read_params(archive, members, config, file)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as error:
        raise CheckpointError(f"{file}: corrupt or unreadable policy file ({error})") from error
    return jax.tree.map(jnp.asarray, _unflatten(flat)), config, header.get("extra", {})


def _npy_members(archive: zipfile.ZipFile) -> dict[str, str]:
    """``{array name: member name}`` of the archive's ``.npy`` members."""
    return {n[: -len(".npy")]: n for n in archive.namelist() if n.endswith(".npy")}


def _npy_header(archive: zipfile.ZipFile, member: str) -> tuple[tuple[int, ...], np.dtype]:
    with archive.open(member) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return tuple(shape), dtype


def _npy_data(archive: zipfile.ZipFile, member: str) -> np.ndarray:
    with archive.open(member) as f:
        return np.lib.format.read_array(f, allow_pickle=False)


def _read_header(archive: zipfile.ZipFile, members: dict[str, str], file: Path) -> dict:
    if "header" not in members:
        raise CheckpointError(f"{file}: corrupt or unreadable policy file (no header)")
    shape, dtype = _npy_header(archive, members["header"])
    if dtype != np.uint8 or len(shape) != 1 or shape[0] > _MAX_HEADER_BYTES:
        raise CheckpointError(
            f"{file}: corrupt or unreadable policy file (header: {dtype} array of shape "
            f"{shape}, expected at most {_MAX_HEADER_BYTES} bytes of JSON)"
        )
    header = json.loads(_npy_data(archive, members["header"]).tobytes().decode())
    if not isinstance(header, dict):
        raise CheckpointError(
            f"{file}: corrupt or unreadable policy file (header is a JSON "
            f"{type(header).__name__}, expected an object)"
        )
    return header


def _header_config(header: dict, file: Path) -> TrainConfig:
    if header.get("format") != POLICY_FORMAT:
        raise CheckpointError(
            f"{file}: policy format {header.get('format')!r}, this rvojax reads {POLICY_FORMAT}"
        )
    try:
        return from_dict(TrainConfig, header["config"])
    except (ConfigError, KeyError, TypeError) as error:
        raise CheckpointError(f"{file}: incompatible config ({error})") from error


def _read_params(
    archive: zipfile.ZipFile, members: dict[str, str], config: TrainConfig, file: Path
) -> dict[str, np.ndarray]:
    """The parameter arrays, each checked by shape and dtype before it is read, then for
    finite values; cast to the network's dtype."""
    names = {k[len(_PARAM_PREFIX) :]: m for k, m in members.items() if k.startswith(_PARAM_PREFIX)}
    want = _expected_params(config)
    got = {name: _npy_header(archive, member) for name, member in names.items()}
    _check_shapes({k: v[0] for k, v in got.items()}, {k: v.shape for k, v in want.items()}, file)
    flat = {}
    for name, (_, dtype) in sorted(got.items()):
        if dtype.kind != "f":
            raise CheckpointError(
                f"{file}: parameter {name} has dtype {dtype}, expected a real floating type"
            )
        value = _npy_data(archive, names[name])
        if not np.all(np.isfinite(value)):
            raise CheckpointError(f"{file}: parameter {name} holds NaN or infinite values")
        flat[name] = value.astype(want[name].dtype, copy=False)
    return flat


def _expected_params(config: TrainConfig) -> dict[str, Any]:
    """``{name: ShapeDtypeStruct}`` of the parameters ``config.network`` defines."""
    expected = jax.eval_shape(lambda: init_params(config.network, jax.random.key(0), config.kappa))
    return _named_leaves(expected)


def _check_shapes(got: dict[str, tuple], want: dict[str, tuple], where: Any) -> None:
    # Shapes as plain tuples (np.asarray of a ShapeDtypeStruct would be a 0-d object array).
    want = {k: tuple(v) for k, v in want.items()}
    got = {k: tuple(v) for k, v in got.items()}
    if want != got:
        missing = sorted(set(want) - set(got))
        extra = sorted(set(got) - set(want))
        wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])
        raise CheckpointError(
            f"{where}: parameters do not match the network config "
            f"(missing {missing[:3]}, unexpected {extra[:3]}, wrong shapes "
            f"{[(k, got[k], want[k]) for k in wrong[:3]]})"
        )


def check_params_match(params: Any, config: TrainConfig, where: str) -> None:
    """Raise :class:`CheckpointError` unless ``params`` fit ``config.network``."""
    want = {k: v.shape for k, v in _expected_params(config).items()}
    _check_shapes({k: np.shape(v) for k, v in _named_leaves(params).items()}, want, where)
