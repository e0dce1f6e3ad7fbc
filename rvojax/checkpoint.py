"""Checkpoints and policies on disk.

Two formats:

- **Training checkpoints** (orbax, ``RUN/checkpoints/<iteration>/``): the whole
  :class:`~rvojax.ppo.Runner` (parameters, both optimiser states, environments, PRNG key,
  counters) plus a JSON record of the config and progress, so ``--resume`` continues
  bit-exactly. Orbax writes each step to a temporary directory and renames it, so an
  interrupted save never damages an existing checkpoint.
- **Policies** (``policy.npz``): parameters and the training config in one NumPy file,
  written to a temporary file and atomically renamed. This is what ships in
  ``rvojax/policies/<name>/``, what ``RUN/best/`` holds, and what :func:`load_policy`
  reads; it needs only NumPy to read.

Every failure to read (missing, corrupt, incompatible) raises :class:`CheckpointError`
with the path and the reason.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rvojax.config import TrainConfig
from rvojax.env import EnvParams, EnvState
from rvojax.networks import ActorCritic, init_params
from rvojax.observation import Observation
from rvojax.serialization import from_dict, to_dict
from rvojax.validation import ConfigError

Array = jax.Array

POLICY_FILE = "policy.npz"
POLICY_FORMAT = 1
# Version of the training-checkpoint layout (the runner's leaves). 2: the learning-rate
# anneal moved out of the optax state (rvojax.ppo.learning_rate_factor). Checkpoints
# without the field are version 1.
TRAINING_STATE_FORMAT = 2
PACKAGE_POLICIES = Path(__file__).parent / "policies"


class CheckpointError(RuntimeError):
    """A checkpoint or policy that cannot be used: missing, corrupt or incompatible."""


# ----------------------------------------------------------------------------- policies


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
    """Write ``params`` and ``config`` to ``path/policy.npz`` atomically; returns the file."""
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    header = {"format": POLICY_FORMAT, "config": to_dict(config), "extra": extra or {}}
    arrays = {f"param:{k}": v for k, v in _flatten(params).items()}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".policy-", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, directory / POLICY_FILE)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return directory / POLICY_FILE


def shipped_policies() -> list[str]:
    """Names of the policies shipped in ``rvojax/policies/``."""
    return sorted(d.name for d in PACKAGE_POLICIES.glob("*") if (d / POLICY_FILE).is_file())


def resolve_policy_path(path_or_name: str | os.PathLike) -> Path:
    """A policy file from a name shipped in the package, a policy directory, a
    ``policy.npz`` file, or a training run directory (its ``best/`` policy)."""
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
        f"with {POLICY_FILE}, a {POLICY_FILE} file, or a training run directory with best/"
    )


def read_policy(path_or_name: str | os.PathLike) -> tuple[Any, TrainConfig, dict[str, Any]]:
    """``(params, config, extra)`` of a policy, checked against its own architecture."""
    file = resolve_policy_path(path_or_name)
    try:
        with np.load(file, allow_pickle=False) as data:
            header = json.loads(bytes(data["header"]).decode())
            flat = {k[len("param:") :]: data[k] for k in data.files if k.startswith("param:")}
    except Exception as error:  # zip, json and key errors all mean the same to a user
        raise CheckpointError(f"{file}: corrupt or unreadable policy file ({error})") from error
    if header.get("format") != POLICY_FORMAT:
        raise CheckpointError(
            f"{file}: policy format {header.get('format')!r}, this rvojax reads {POLICY_FORMAT}"
        )
    try:
        config = from_dict(TrainConfig, header["config"])
    except (ConfigError, KeyError, TypeError) as error:
        raise CheckpointError(f"{file}: incompatible config ({error})") from error
    params = _unflatten(flat)
    check_params_match(params, config, str(file))
    return jax.tree.map(jnp.asarray, params), config, header.get("extra", {})


def check_params_match(params: Any, config: TrainConfig, where: str) -> None:
    """Raise :class:`CheckpointError` unless ``params`` fit ``config.network``."""
    expected = jax.eval_shape(lambda: init_params(config.network, jax.random.key(0), config.kappa))
    # Shapes straight from the ShapeDtypeStructs (np.asarray would wrap each in a 0-d
    # object array, of shape ()).
    want = {k: tuple(v.shape) for k, v in _named_leaves(expected).items()}
    got = {k: tuple(np.shape(v)) for k, v in _named_leaves(params).items()}
    if want != got:
        missing = sorted(set(want) - set(got))
        extra = sorted(set(got) - set(want))
        wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])
        raise CheckpointError(
            f"{where}: parameters do not match the network config "
            f"(missing {missing[:3]}, unexpected {extra[:3]}, wrong shapes "
            f"{[(k, got[k], want[k]) for k in wrong[:3]]})"
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A trained RL-RVO policy ready to act.

    Attributes:
      name: the name or path it was loaded from.
      config: the training config (network, env parameters it was trained with).
      params: the network parameters (plain nested dict).
      act: jitted ``act(obs) -> action``: the deterministic (mean) action for any batch
        of observations, ``(..., N, ...) -> (..., N, 2)``.
      extra: metadata stored with the policy (e.g. its validation results).
    """

    name: str
    config: TrainConfig
    params: Any
    act: Callable[[Observation], Array]
    extra: dict[str, Any]

    def evaluation_params(self, **overrides: Any) -> EnvParams:
        """The paper's evaluation setting with this policy's action scale ``mu``."""
        values = dict(action_scale=self.config.env.action_scale)
        values.update(overrides)
        return EnvParams.evaluation(**values)

    @property
    def controller(self) -> PolicyController:
        return PolicyController(self)


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyController:
    """A :class:`Policy` behind the :class:`~rvojax.controller.Controller` interface."""

    policy: Policy

    @property
    def name(self) -> str:
        return self.policy.name

    def __call__(self, key: Array, obs: Observation, state: EnvState, params: EnvParams) -> Array:
        del key, state, params  # deterministic, observation only
        return self.policy.act(obs)


def make_act(config: TrainConfig, params: Any) -> Callable[[Observation], Array]:
    network = ActorCritic(config.network)
    return jax.jit(lambda obs: network.apply(params, obs, method=ActorCritic.action_mean))


def load_policy(path_or_name: str | os.PathLike = "default") -> Policy:
    """Load a policy by shipped name (``"default"``), directory, file or run directory."""
    params, config, extra = read_policy(path_or_name)
    return Policy(str(path_or_name), config, params, make_act(config, params), extra)


# ------------------------------------------------------------------ training checkpoints


def _checkpoint_manager(directory: Path, keep: int | None = 2, read_only: bool = False):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=not read_only,
        read_only=read_only,
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(directory.absolute(), options=options)


def _to_storable(runner: Any) -> dict[str, Any]:
    """The runner's leaves as a flat ``{index: array}`` dict: PRNG keys as raw data, and
    zero-size arrays (absent obstacles) left out, since orbax cannot store them."""
    storable = {}
    for index, leaf in enumerate(jax.tree.leaves(runner)):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        if leaf.size > 0:
            storable[f"{index:05d}"] = leaf
    return storable


def _from_storable(template: Any, storable: dict[str, Any]) -> Any:
    leaves, treedef = jax.tree.flatten(template)
    restored = []
    for index, leaf in enumerate(leaves):
        value = storable.get(f"{index:05d}")
        if value is None:
            restored.append(leaf)
            continue
        # Through NumPy: orbax returns arrays committed to a device, and committed inputs
        # change jit's cache key and lowering, so the resumed run would recompile every
        # program (twice per stage) instead of reusing the fresh run's.
        value = jnp.asarray(np.asarray(value))
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            value = jax.random.wrap_key_data(value, impl=jax.random.key_impl(leaf))
        restored.append(value)
    return jax.tree.unflatten(treedef, restored)


def save_training_checkpoint(
    directory: str | os.PathLike,
    step: int,
    runner: Any,
    record: dict[str, Any],
    keep: int | None = 2,
) -> None:
    """Save the full training state at ``step`` under ``directory``, keeping the latest
    ``keep`` steps (None: all of them)."""
    import orbax.checkpoint as ocp

    manager = _checkpoint_manager(Path(directory), keep=keep)
    try:
        manager.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(_to_storable(runner)),
                record=ocp.args.JsonSave({**record, "state_format": TRAINING_STATE_FORMAT}),
            ),
            force=True,
        )
        manager.wait_until_finished()
    finally:
        manager.close()


def latest_checkpoint_step(directory: str | os.PathLike) -> int | None:
    path = Path(directory)
    if not path.is_dir():
        return None
    manager = _checkpoint_manager(path, read_only=True)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def read_checkpoint_record(
    directory: str | os.PathLike, step: int | None = None
) -> tuple[int, dict[str, Any]]:
    """``(step, record)`` of the training checkpoint ``step`` (None: the latest)."""
    import orbax.checkpoint as ocp

    path = Path(directory)
    if step is None:
        step = latest_checkpoint_step(path)
        if step is None:
            raise CheckpointError(f"{path}: no training checkpoint found")
    elif not (path / str(step)).is_dir():
        raise CheckpointError(f"{path}: no training checkpoint {step}")
    manager = _checkpoint_manager(path, read_only=True)
    try:
        restored = manager.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))
    except Exception as error:
        raise CheckpointError(f"{path}/{step}: corrupt checkpoint record ({error})") from error
    finally:
        manager.close()
    record = dict(restored["record"])
    found = record.pop("state_format", 1)
    if found != TRAINING_STATE_FORMAT:
        raise CheckpointError(
            f"{path}/{step}: training-state format {found}, this rvojax resumes format "
            f"{TRAINING_STATE_FORMAT} only (the optimiser state's layout changed); start a new "
            "run, or resume it with the rvojax version that wrote it"
        )
    return step, record


def restore_training_checkpoint(
    directory: str | os.PathLike, template: Any, step: int | None = None
) -> tuple[Any, dict]:
    """Restore the training state of checkpoint ``step`` (None: the latest) into the
    structure of ``template`` (a Runner built from the same config, or whatever pytree
    was saved). Returns ``(state, record)``."""
    import orbax.checkpoint as ocp

    path = Path(directory)
    step, record = read_checkpoint_record(path, step)
    storable = _to_storable(template)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), storable)
    manager = _checkpoint_manager(path, read_only=True)
    try:
        restored = manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
        )["state"]
    except Exception as error:
        raise CheckpointError(
            f"{path}/{step}: cannot restore the training state, corrupt or written by an "
            f"incompatible config ({error})"
        ) from error
    finally:
        manager.close()

    return _from_storable(template, restored), record
