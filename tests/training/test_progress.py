"""RunProgress: the checkpoint record it writes (the layout resumed runs read) and reads
back, also from records written before candidate selection existed."""

from __future__ import annotations

import math

import pytest

from rvojax.config import smoke_config
from rvojax.serialization import to_dict
from rvojax.training.progress import RunProgress


def test_record_round_trip():
    progress = RunProgress(
        leg=1, leg_iteration=3, iteration=7, candidate_scores=[0.5], best_score=0.75, wall_s=2.5
    )
    record = progress.to_record(smoke_config())
    assert record == {
        "config": to_dict(smoke_config()),
        "leg": 1,
        "leg_iteration": 3,
        "candidate_scores": [0.5],
        "iteration": 7,
        "wall_s": 2.5,
        "best_score": 0.75,
    }
    assert list(record) == [
        "config", "leg", "leg_iteration", "candidate_scores", "iteration", "wall_s", "best_score"
    ]  # fmt: skip
    assert RunProgress.from_record(record) == progress


def test_before_the_first_validation_the_best_is_none():
    progress = RunProgress()
    assert progress.best_score == -math.inf and progress.best is None
    assert progress.to_record(smoke_config())["best_score"] is None
    assert RunProgress.from_record(progress.to_record(smoke_config())) == progress


def test_records_that_count_stages():
    """Before candidate selection, records counted ``stage``/``stage_iteration``."""
    old = {"stage": 1, "stage_iteration": 0, "iteration": 2, "wall_s": 1.0, "best_score": 0.5}
    assert RunProgress.from_record(old) == RunProgress(1, 0, 2, [], 0.5, 1.0)


def test_advance_through_a_leg():
    progress = RunProgress()
    progress.advance(0, 1, leg_done=False)
    assert (progress.leg, progress.leg_iteration, progress.iteration) == (0, 1, 1)
    assert not progress.at_leg_boundary
    progress.advance(0, 2, leg_done=True)
    assert (progress.leg, progress.leg_iteration, progress.iteration) == (1, 0, 2)
    assert progress.at_leg_boundary


def test_a_record_missing_a_field_is_refused():
    with pytest.raises(KeyError):
        RunProgress.from_record({"leg": 0, "leg_iteration": 1, "iteration": 1})
