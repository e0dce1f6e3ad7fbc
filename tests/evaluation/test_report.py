"""Reports: the Table III markdown layout, ``results.json``, and the output directory
checked before any work."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rvojax.evaluation import SUMMARY_KEYS, EvaluationError, SettingResult, markdown_table
from rvojax.evaluation.report import discard_out_dir, prepare_out_dir, write_outputs


def fake_result(scenario="circle", robots=6, **overrides) -> SettingResult:
    values = dict(
        policy="orca",
        scenario=scenario,
        robots=robots,
        episodes=100,
        success_rate=0.5,
        travel_time_mean=123.456,
        travel_time_std=7.0,
        avg_speed_mean=0.987,
        avg_speed_std=0.05,
        collisions=3,
        timeouts=2,
        action_cost_ms=0.0123,
        seed=0,
        max_steps=300,
        mean_length=100.0,
        max_length=300,
        rollout_s=1.0,
        compile_s=2.0,
        cost_compile_s=0.5,
        robot_steps_per_s=1e5,
        arrived_fraction=0.9,
        avg_speed_success_mean=1.0,
        team_speed_mean=0.5,
        team_speed_std=0.25,
    )
    values.update(overrides)
    return SettingResult(**values)


def test_table_shows_our_numbers_beside_the_papers():
    rows = [
        fake_result(scenario, n, travel_time_mean=None, travel_time_std=None)
        if n == 20
        else fake_result(scenario, n)
        for scenario in ("circle", "random")
        for n in (6, 20)
    ]
    table = markdown_table(rows)
    assert markdown_table([r.to_json() for r in rows]) == table  # results.json records too
    for text in (
        "### circle scenario",
        "### random scenario",
        "RL-RVO (paper)",
        "NH-ORCA (paper)",
        "| 6 | 0.50 | 1 | 1 |",  # ours, RL-RVO, NH-ORCA success at 6 robots (circle)
        "78.29/4.48",  # RL-RVO circle 6 travel time
        "128.62/9.52",
        "143.51/27.89",  # NH-ORCA circle 20
        "0.76/0.07",
        "115.25/21.22",  # RL-RVO random 20
        "0.52/0.21",  # NH-ORCA random 20 speed
        "123.46/7.00",
        "0.99/0.05",
        "| circle | 20 | 3 (0) | 2 | 0.0123 |",
    ):
        assert text in table, text
    assert "| 20 | 0.50 | 0.90 | 0.80 | - |" in table  # no success: travel time undefined
    no_paper = markdown_table(rows, paper=False)
    assert "(paper)" not in no_paper
    # Success, travel time, team speed (the paper's), per-robot speed (ours).
    assert "| 6 | 0.50 | 123.46/7.00 | 0.50/0.25 | 0.99/0.05 |" in no_paper


def test_table_leaves_settings_a_policy_did_not_run_empty():
    rows = [fake_result(robots=6), fake_result(robots=10, policy="desired")]
    table = markdown_table(rows, paper=False)
    assert "| 6 | 0.50 |  | 123.46/7.00 |  | 0.50/0.25 |  | 0.99/0.05 |  |" in table
    assert "| circle | 10 |  | 3 (0) |  | 2 |  | 0.0123 |" in table


def test_failures_split_collisions_by_what_they_hit():
    row = fake_result(collisions=5, collisions_stopped_robot=3, collisions_moving_robot=2)
    assert "| circle | 6 | 5 (3) | 2 | 0.0123 |" in markdown_table([row])
    # results.json written before the split was measured: the count alone.
    old = row.to_json()
    for key in ("collisions_stopped_robot", "collisions_moving_robot", "collisions_obstacle"):
        del old[key]
    assert "| circle | 6 | 5 | 2 | 0.0123 |" in markdown_table([old])


def test_table_puts_the_papers_columns_beside_the_authors_conditions():
    rows = [
        fake_result(conditions="physical", success_rate=0.7, team_speed_mean=0.8),
        fake_result(conditions="authors", success_rate=0.6, team_speed_mean=0.9),
    ]
    table = markdown_table(rows)
    assert "| 6 | 0.70 | 0.60 | 1 | 1 |" in table
    assert "0.80/0.25 | 0.90/0.25 | 1.09/0.06 |" in table  # team speeds, then RL-RVO's
    assert "Success: `orca` physical | Success: `orca` authors | Success: RL-RVO" in table
    assert (
        "Collisions (with a stopped robot): `orca` physical | "
        "Collisions (with a stopped robot): `orca` authors"
    ) in table


def test_write_outputs_without_figures(tmp_path):
    results = [fake_result(travel_time_std=float("nan"))]
    written = write_outputs(results, tmp_path / "a" / "b", {"seed": 0}, False, None)
    assert [p.name for p in written] == ["table.md", "results.json"]
    data = json.loads((tmp_path / "a" / "b" / "results.json").read_text())
    assert list(data) == ["meta", "results", "paper"]
    assert data["results"][0]["travel_time_std"] is None  # NaN: null, valid JSON
    assert set(SUMMARY_KEYS) <= set(data["results"][0])
    assert data["paper"]["RL-RVO"]["circle"]["8"][2] is None
    assert (tmp_path / "a" / "b" / "table.md").read_text() == markdown_table(results)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(EvaluationError, match="cannot write results"):
        write_outputs(results, blocker / "sub", {}, False, None)


def test_out_dir_is_checked_and_created_before_any_work(tmp_path):
    out = tmp_path / "x" / "y" / "z"
    created = prepare_out_dir(out)
    assert out.is_dir() and created == [out, out.parent, out.parent.parent]
    assert list(out.iterdir()) == []  # the probe file is gone
    assert prepare_out_dir(out) == []  # already there: nothing created
    discard_out_dir(created)  # a failed run leaves nothing behind
    assert not (tmp_path / "x").exists()
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "old.md").write_text("results of an earlier run")
    discard_out_dir(prepare_out_dir(keep))
    assert (keep / "old.md").exists()  # a directory in use is never removed
    blocker = tmp_path / "results.txt"
    blocker.write_text("a regular file")
    with pytest.raises(EvaluationError, match="exists and is not a directory"):
        prepare_out_dir(blocker)
    with pytest.raises(EvaluationError, match=r"results\.txt is not a directory"):
        prepare_out_dir(blocker / "sub" / "dir")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep", "results.txt"]


def test_out_dir_that_cannot_be_written_is_reported(tmp_path, monkeypatch):
    """A directory that exists but refuses files (read-only mount, permissions; the
    tests run as root, so the failure is simulated)."""
    import tempfile

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    with pytest.raises(EvaluationError, match=r"cannot write results to --out .*Permission"):
        prepare_out_dir(tmp_path / "new")
    assert not (tmp_path / "new").exists()  # created for the check, removed again
    np.testing.assert_equal(list(tmp_path.iterdir()), [])
