"""The metrics log: records as flushed JSON lines, the iteration record's statistics,
TensorBoard scalar names, and trimming the log back to a checkpoint."""

from __future__ import annotations

import json

import pytest

from rvojax.training.metrics_log import (
    MetricsLog,
    drop_records_after,
    iteration_record,
    logged_iteration,
    scalars,
)


def test_records_are_flushed_lines(tmp_path):
    log = MetricsLog(tmp_path / "metrics.jsonl")
    log.write({"iteration": 1, "score": 0.5})
    # Readable before close: a killed run loses at most the line it was writing.
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == {"iteration": 1, "score": 0.5}
    log.close()
    log.close()  # closing twice is harmless


def test_iteration_record_rates():
    metrics = {
        "episodes": 4, "successes": 3, "collisions": 1, "length_sum": 40.0, "mean_reward": 0.25,
        "policy_loss": 0.1, "value_loss": 0.2, "entropy": 1.0, "approx_kl": 0.01,
        "clip_fraction": 0.1, "update_epochs": 2, "samples": 64,
    }  # fmt: skip
    record = iteration_record(metrics, stage=1, robots=3)
    # Ratios against hand counts: equal up to the division's rounding.
    assert record["success_rate"] == pytest.approx(0.75, rel=1e-12)
    assert record["collision_rate"] == pytest.approx(0.25, rel=1e-12)
    assert record["mean_episode_length"] == pytest.approx(10.0, rel=1e-12)
    assert record["samples"] == 64.0
    assert (record["stage"], record["robots"], record["episodes"]) == (1, 3, 4)
    none = iteration_record({**metrics, "episodes": 0}, stage=0, robots=2)
    assert none["success_rate"] is None and none["mean_episode_length"] is None


def test_scalars_are_nested_names():
    record = {"iteration": 3, "best": True, "validation": {"10": {"success_rate": 0.5}}, "x": None}
    assert dict(scalars(record)) == {"iteration": 3, "validation/10/success_rate": 0.5}


def test_drop_records_after(tmp_path):
    path = tmp_path / "metrics.jsonl"
    lines = [json.dumps({"iteration": i}) + "\n" for i in (1, 2, 3)]
    path.write_text("".join(lines) + '{"iteration": 4, "cut')
    drop_records_after(path, 2)
    assert path.read_text() == "".join(lines[:2])
    assert not (tmp_path / "metrics.jsonl.tmp").exists()
    drop_records_after(tmp_path / "missing.jsonl", 0)  # nothing to trim
    assert logged_iteration('{"selection": {}}') == 0
