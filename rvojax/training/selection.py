"""Candidate selection over single runs.

With ``TrainConfig.selection.candidates > 1`` a run first walks the leading curriculum
stages once per candidate learner and continues only the one that validates best at
their end (:attr:`rvojax.config.TrainConfig.legs` is the order). Candidate ``c`` is, by
definition, exactly the run of seed ``seed + c``: its root key is that seed's
(:func:`learner_key`), its learner is drawn from it as a single run draws its own
(:func:`fresh_train_state`), and its environments and update keys follow from it, so the
chosen candidate continues as its seed's own run would.

Each candidate's learner at the selection is kept in ``RUN/candidates/<c>/`` (orbax; the
whole runner when the choice falls inside a stage, so the chosen one goes on with its own
environments), before the checkpoint that records its score: a resumed run always finds
the learners it may choose.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rvojax.config import Leg, TrainConfig
from rvojax.networks import init_params
from rvojax.policy import check_params_match, read_policy
from rvojax.ppo import TrainState, init_train_state
from rvojax.training.checkpoints import (
    checkpoint_steps,
    restore_training_checkpoint,
    save_training_checkpoint,
)

Array = jax.Array


def selecting(config: TrainConfig) -> bool:
    """Whether the run selects among several candidates."""
    return config.selection.candidates > 1


def learner_key(config: TrainConfig, candidate: int) -> Array:
    """Candidate ``candidate``'s root key: that of a run of seed ``seed + candidate``."""
    return jax.random.key(config.seed + candidate)


def fresh_train_state(config: TrainConfig, key: Array) -> TrainState:
    """A learner's initial state, drawn from its root key as a single run draws its own
    (or, with ``config.init_policy``, that policy's parameters)."""
    if config.init_policy is not None:
        return init_train_state(config.ppo, initial_policy_params(config))
    init_key = jax.random.fold_in(key, 10**6)
    return init_train_state(config.ppo, init_params(config.network, init_key, config.kappa))


def initial_policy_params(config: TrainConfig) -> Any:
    """The parameters of ``config.init_policy``, checked against ``config.network``.

    Raises:
      CheckpointError: no policy there, an unreadable one, or another architecture.
    """
    params, _, _ = read_policy(config.init_policy)
    check_params_match(params, config, f"init_policy {config.init_policy!r}")
    return params


def chosen_candidate(scores: list[float]) -> int:
    """The candidate with the highest selection score (the first of equals)."""
    return int(np.argmax(scores))


def chosen(config: TrainConfig, scores: list[float]) -> int | None:
    """The learner of the legs after the selection: 0 without selection, None until
    every candidate has its score."""
    if not selecting(config):
        return 0
    return chosen_candidate(scores) if len(scores) == config.selection.candidates else None


def learner_of(leg: Leg, chosen_one: int | None) -> int:
    """The candidate that trains ``leg``."""
    if leg.candidate is not None:
        return leg.candidate
    if chosen_one is None:
        raise RuntimeError("a leg after the selection started before every candidate's score")
    return chosen_one


def ends_candidate(config: TrainConfig, leg_index: int) -> bool:
    """Whether leg ``leg_index`` is a candidate's last: its learner is kept and scored at
    its end."""
    legs = config.legs
    leg = legs[leg_index]
    return (
        selecting(config)
        and leg.candidate is not None
        and legs[leg_index + 1].candidate != leg.candidate
    )


def takes_over(legs: tuple[Leg, ...], leg_index: int) -> bool:
    """Whether leg ``leg_index`` is the chosen candidate's first (after the selection)."""
    return (
        leg_index > 0
        and legs[leg_index].candidate is None
        and legs[leg_index - 1].candidate is not None
    )


def keep_candidate(
    directory: Path, config: TrainConfig, candidate: int, runner: Any, score: float
) -> None:
    """Keep ``candidate``'s learner at the selection in ``directory/<candidate>/``: the
    learner's state, or the whole runner when chosen inside a stage."""
    kept = runner if config.selection.extra_iterations else runner.train_state
    save_training_checkpoint(
        directory, candidate, kept, {"seed": config.seed + candidate, "score": score}, keep=None
    )


def restore_chosen(directory: Path, template: Any, candidate: int) -> Any:
    """The kept learner (or runner) of ``candidate``, in the structure of ``template``."""
    return restore_training_checkpoint(directory, template, step=candidate)[0]


def drop_candidates_from(directory: Path, first: int) -> None:
    """Delete the kept learners of candidates ``first, first + 1, ...``: ones a session
    killed before the checkpoint that scored them left behind (the resumed run keeps
    them again, identically)."""
    for step in checkpoint_steps(directory):
        if step >= first:
            shutil.rmtree(directory / str(step))


def selection_record(config: TrainConfig, scores: list[float], chosen_one: int) -> dict[str, Any]:
    """The metrics log's ``selection`` entry."""
    return {
        "scores": scores,
        "seeds": [config.seed + c for c in range(len(scores))],
        "chosen": chosen_one,
    }
