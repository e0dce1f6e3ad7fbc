"""Policies as the evaluation runs them: the three baselines and trained networks.

A network policy acts through :mod:`rvojax.policy`'s one inference function
(``PolicyController(policy.act_fn, params)``), with the parameters passed to the
compiled programs as an argument, so one program serves every policy of an architecture.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rvojax.baselines import DesiredVelocityController, NHOrcaController, OrcaController
from rvojax.controller import Controller
from rvojax.env import EnvParams
from rvojax.evaluation.protocol import EvaluationError, condition_params
from rvojax.policy import CheckpointError, PolicyController, load_policy, shipped_policies
from rvojax.serialization import to_dict
from rvojax.validation import ConfigError

BUILTIN_POLICIES = ("desired", "orca", "nh-orca")
# Suffix of a network policy's name that makes it act with draws of its Gaussian instead
# of the mean (PolicyController.sample).
SAMPLED_SUFFIX = ":sampled"
# Episodes stepped together. XLA on this CPU runs these programs on one core and gets
# the same time per environment step from 1 to 100 episodes in a batch, so small groups
# win by stopping when their own episodes end instead of the slowest of all (measured
# 2x for ORCA at 20 robots, whose episodes last 70 to 300 steps). The network keeps
# groups of 10 for its matrix products.
BASELINE_CHUNK = 1
NETWORK_CHUNK = 10


@dataclasses.dataclass(frozen=True, eq=False)
class EvalPolicy:
    """A policy resolved for evaluation.

    Attributes:
      name: what the user asked for (builtin name, shipped name or path).
      kind: ``desired``, ``orca``, ``nh-orca`` or ``network``.
      env_params: the evaluation :class:`EnvParams` (with the policy's ``mu``).
      kappa: neighbour slots of the observation the policy reads.
      params: network parameters passed to the compiled programs (``None`` for baselines).
      make_controller: ``params -> Controller`` (called inside the traced programs).
      program_key: hashable identity of the compiled programs apart from array shapes.
      description: one line for logs and the JSON metadata.
      chunk_size: episodes stepped together (see
        :func:`rvojax.rollout.run_from_states`).
      uses_observation: the controller reads the observation (False: it gets zeros,
        and the observation is never computed).
      conditions: the conditions ``env_params`` belong to (``physical`` or ``authors``,
        see :mod:`rvojax.evaluation.protocol`).
    """

    name: str
    kind: str
    env_params: EnvParams
    kappa: int
    params: Any
    make_controller: Callable[[Any], Controller]
    program_key: tuple
    description: str
    chunk_size: int | None = None
    uses_observation: bool = True
    conditions: str = "physical"

    def under(self, conditions: str) -> EvalPolicy:
        """This (physically evaluated) policy under ``conditions``."""
        if conditions == self.conditions:
            return self
        env_params = condition_params(conditions, self.env_params)
        return dataclasses.replace(self, env_params=env_params, conditions=conditions)

    def with_max_steps(self, max_steps: int | None) -> EvalPolicy:
        """This policy with the step limit ``max_steps`` (``None``: unchanged).

        Raises:
          EvaluationError: a limit the environment rejects.
        """
        if max_steps is None:
            return self
        try:
            env_params = self.env_params.replace(max_steps=max_steps)
        except ConfigError as error:
            raise EvaluationError(f"--max-steps {max_steps}: {error}") from error
        return dataclasses.replace(self, env_params=env_params)


def _builtin(name: str, controller: Controller, description: str) -> EvalPolicy:
    return EvalPolicy(
        name=name,
        kind=name,
        env_params=EnvParams.evaluation(),
        kappa=5,
        params=None,
        make_controller=lambda _: controller,
        program_key=(name, repr(controller)),
        description=description,
        chunk_size=BASELINE_CHUNK,
        uses_observation=False,
    )


def split_sampled(name: str) -> tuple[str, bool]:
    """``(name without its :sampled suffix, whether it had one)``."""
    base = name.removesuffix(SAMPLED_SUFFIX)
    return base, base != name


def resolve_policy(name: str) -> EvalPolicy:
    """``desired``, ``orca``, ``nh-orca``, or a shipped policy name / policy path
    (anything :func:`rvojax.policy.load_policy` reads); a network policy's name followed
    by ``:sampled`` acts with draws of its Gaussian (its trained ``log_std``, keyed by the
    episode seeds, so as reproducible as the mean) instead of the mean.

    Raises:
      EvaluationError: unknown name, a missing, corrupt or incompatible policy file, or
        ``:sampled`` on a baseline.
    """
    name = name.strip()
    if not name:
        raise EvaluationError("empty policy name")
    base, sampled = split_sampled(name)
    if sampled:
        if not base or base in BUILTIN_POLICIES:
            raise EvaluationError(
                f"policy {name!r}: {SAMPLED_SUFFIX} needs a network policy (a shipped name or "
                f"a policy path), not {base or 'nothing'!r}: the baselines have no action "
                "distribution"
            )
        return _network(base, name, sample=True)
    if name == "desired":
        return _builtin(name, DesiredVelocityController(), "naive desired-velocity controller")
    if name == "orca":
        return _builtin(name, OrcaController(), "ORCA (RVO2 2.0.3 algorithm, holonomic)")
    if name == "nh-orca":
        return _builtin(name, NHOrcaController(), "NH-ORCA (ORCA with differential-drive bound)")
    return _network(name, name, sample=False)


def _network(path: str, name: str, sample: bool) -> EvalPolicy:
    """The network policy at ``path`` (a shipped name or a path), reported as ``name``."""
    policy = _load_network(path)
    config = policy.config
    actions = ", actions sampled from its Gaussian" if sample else ""
    return EvalPolicy(
        name=name,
        kind="network",
        env_params=policy.evaluation_params(),
        kappa=config.kappa,
        params=policy.params,
        make_controller=lambda p: PolicyController(policy.act_fn, p, name, sample),
        program_key=("network", config_key(config.network), sample),
        description=f"RL-RVO policy {path} (trained config {config.name!r}, "
        f"mu = {config.env.action_scale}{actions})",
        chunk_size=NETWORK_CHUNK,
    )


def _load_network(name: str) -> Any:
    """:func:`rvojax.policy.load_policy` with every failure as one
    :class:`EvaluationError` line."""
    try:
        return load_policy(name)
    except CheckpointError as error:
        text = str(error)
        if text.startswith("no policy found") and not _looks_like_path(name):
            shipped = ", ".join(shipped_policies()) or "none yet"
            text = (
                f"unknown policy {name!r}: not one of {', '.join(BUILTIN_POLICIES)}, not a "
                f"shipped policy (shipped: {shipped}) and no policy file or directory of "
                "that name"
            )
        raise EvaluationError(text) from error
    except Exception as error:  # anything else a malformed file can raise on loading
        raise EvaluationError(f"{name}: cannot load policy ({error})") from error


def _looks_like_path(name: str) -> bool:
    return os.sep in name or name.endswith(".npz") or os.path.exists(name)


def config_key(config: Any) -> str:
    """A hashable identity of a config dataclass (a network or environment config)."""
    return json.dumps(to_dict(config), sort_keys=True)


def policy_label(name: str) -> str:
    """A directory-safe short label of a policy name or path (``-sampled`` for a
    ``:sampled`` one)."""
    base, sampled = split_sampled(name)
    path = Path(base)
    directory = path.parent if path.name == "policy.npz" else path
    base = directory.name
    if base in ("best", "final") and directory.parent.name:
        base = f"{directory.parent.name}-{base}"
    label = re.sub(r"[^A-Za-z0-9._-]+", "_", base or "policy")
    return f"{label}-sampled" if sampled else label
