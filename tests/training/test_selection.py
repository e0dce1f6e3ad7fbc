"""Candidate selection's rules: the choice, the keys (candidate c is seed + c's run),
which legs keep a candidate or hand over to the chosen one; refused selection configs."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from rvojax.config import Leg, SelectionConfig, smoke_config
from rvojax.policy import CheckpointError, read_policy
from rvojax.training import selection
from rvojax.validation import ConfigError


def test_choice_rule():
    assert selection.chosen_candidate([0.2, 0.7, 0.5]) == 1
    assert selection.chosen_candidate([0.5, 0.3, 0.5]) == 0  # the first of equals
    config = smoke_config(selection=SelectionConfig(candidates=3, stages=1))
    assert selection.chosen(config, [0.2, 0.7]) is None  # not every candidate scored
    assert selection.chosen(config, [0.2, 0.7, 0.5]) == 1
    assert selection.chosen(smoke_config(), []) == 0  # no selection: candidate 0


def test_candidate_c_is_the_run_of_seed_plus_c():
    config = smoke_config(seed=5)
    key_data = lambda k: np.asarray(jax.random.key_data(k))
    assert np.array_equal(key_data(selection.learner_key(config, 2)), key_data(jax.random.key(7)))
    state = selection.fresh_train_state(config, selection.learner_key(config, 2))
    single = selection.fresh_train_state(
        smoke_config(seed=7), selection.learner_key(smoke_config(seed=7), 0)
    )
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(single), strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()  # the same program twice


def test_init_policy_starts_every_learner_from_its_parameters():
    shipped, shipped_config, _ = read_policy("default")
    config = smoke_config(network=shipped_config.network, init_policy="default")
    for candidate in (0, 1):
        state = selection.fresh_train_state(config, selection.learner_key(config, candidate))
        assert int(state.iteration) == 0
        for a, b, c in zip(
            jax.tree.leaves(state.params),
            jax.tree.leaves(state.ema_params),
            jax.tree.leaves(shipped),
            strict=True,
        ):
            assert np.array_equal(a, c) and np.array_equal(b, c)
    # Fresh optimiser states: Adam's moments start at zero.
    moments = [leaf for leaf in jax.tree.leaves(state.opt_states) if np.ndim(leaf) > 0]
    assert moments and all(not np.any(np.asarray(m)) for m in moments)


def test_init_policy_of_another_architecture_is_refused():
    with pytest.raises(CheckpointError, match=r"init_policy 'default'.*do not match"):
        selection.initial_policy_params(smoke_config(init_policy="default"))


def test_legs_that_keep_and_hand_over():
    config = smoke_config(selection=SelectionConfig(candidates=3, stages=1))
    assert config.legs == (Leg(0, 0), Leg(1, 0), Leg(2, 0), Leg(None, 1))
    assert [selection.ends_candidate(config, i) for i in range(3)] == [True] * 3
    assert [selection.takes_over(config.legs, i) for i in range(4)] == [False] * 3 + [True]
    assert not selection.ends_candidate(smoke_config(), 0)
    assert selection.learner_of(Leg(None, 1), 2) == 2 and selection.learner_of(Leg(1, 0), 2) == 1


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        (dict(selection=SelectionConfig(2, 2)), r"selection.stages must be in \[1, 1\]"),
        (dict(selection=SelectionConfig(2, 1), seed=2**32 - 1), "seed \\+ selection.candidates"),
        (dict(selection=SelectionConfig(2, 1, 2)), r"extra_iterations must be in \[0, 1\]"),
    ],
)  # fmt: skip
def test_bad_selection_configs(changes, pattern):
    with pytest.raises(ConfigError, match=pattern):
        smoke_config(**changes)
