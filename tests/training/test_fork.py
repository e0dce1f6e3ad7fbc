"""A fork at the candidate selection: under the run's own config it repeats the run
exactly; with a longer last stage it repeats the run's iterations and goes on; a change
the candidates would have trained with, a run without a selection and a used directory
are refused before anything is written."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import pytest

from rvojax.config import SelectionConfig, smoke_config
from rvojax.policy import CheckpointError
from rvojax.training import selection, train
from rvojax.training.fork import fork_at_selection
from rvojax.validation import ConfigError

# Three candidates through stage 1 of the smoke curriculum, the chosen one through stage 2.
CONFIG = smoke_config(selection=SelectionConfig(candidates=3, stages=1))


def quiet(_):
    pass


@pytest.fixture
def choose_second(monkeypatch):
    """The choice falls on candidate 1 (the smoke validation's 2 episodes often tie)."""
    monkeypatch.setattr(selection, "chosen_candidate", lambda scores: 1)


@pytest.fixture(scope="module")
def selected(runs, xla_cache):
    """The selection run, its choice forced to candidate 1."""
    patch = pytest.MonkeyPatch()
    patch.setattr(selection, "chosen_candidate", lambda scores: 1)
    try:
        run = runs / "fork-source"
        train(CONFIG, run, progress=False, log=quiet)
    finally:
        patch.undo()
    return run


def test_fork_under_the_runs_config_repeats_the_run(selected, tmp_path, choose_second, helpers):
    progress = fork_at_selection(selected, tmp_path / "fork", CONFIG)
    assert (progress.iteration, progress.leg, progress.leg_iteration) == (6, 3, 0)
    assert progress.candidate_scores == helpers.selection_record(selected)["scores"]
    # The fork stands at the selection: its log ends with the selection record.
    assert "selection" in helpers.read_records(tmp_path / "fork")[-1]
    result = train(CONFIG, tmp_path / "fork", resume=True, progress=False, log=quiet)
    assert result.completed and result.iterations == 8
    helpers.assert_same_run(tmp_path / "fork", selected)


def test_a_longer_last_stage_repeats_the_runs_iterations_and_goes_on(
    selected, tmp_path, choose_second, helpers
):
    last = CONFIG.stages[1]
    longer = dataclasses.replace(
        CONFIG, stages=(CONFIG.stages[0], dataclasses.replace(last, iterations=last.iterations + 2))
    )
    fork_at_selection(selected, tmp_path / "longer", longer)
    train(longer, tmp_path / "longer", resume=True, progress=False, log=quiet)
    forked, _ = helpers.read_metrics(tmp_path / "longer")
    original, _ = helpers.read_metrics(selected)
    assert [r["iteration"] for r in forked] == list(range(1, 11))
    assert helpers.strip_timing(forked[:8]) == helpers.strip_timing(original)
    assert {r["candidate"] for r in forked[6:]} == {1}


@pytest.mark.parametrize(
    "changes",
    [
        lambda c: dataclasses.replace(
            c, stages=(dataclasses.replace(c.stages[0], iterations=3), c.stages[1])
        ),
        lambda c: dataclasses.replace(c, ppo=dataclasses.replace(c.ppo, epochs=c.ppo.epochs + 1)),
    ],
    ids=["candidates-stage", "ppo"],
)
def test_changes_the_candidates_trained_with_are_refused(selected, tmp_path, changes):
    with pytest.raises(ConfigError, match=r"only stages 1 and later .* may change"):
        fork_at_selection(selected, tmp_path / "fork", changes(CONFIG))
    assert not (tmp_path / "fork").exists()


def test_a_run_without_selection_and_a_used_directory_are_refused(selected, reference, tmp_path):
    with pytest.raises(ConfigError, match="must select among candidates"):
        fork_at_selection(reference[0], tmp_path / "fork", smoke_config())
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "notes.txt").write_text("mine")
    with pytest.raises(CheckpointError, match="not empty"):
        fork_at_selection(selected, tmp_path / "used", CONFIG)
    assert (tmp_path / "used" / "notes.txt").read_text() == "mine"


def test_the_summary_names_a_policy_the_fork_holds(selected, tmp_path, choose_second, helpers):
    """A fork whose run kept no best/ from before its selection (its best came later)
    and that stops before it validates holds no best/: the last line points at its final
    policy."""
    source, fork = tmp_path / "source", tmp_path / "fork"
    shutil.copytree(selected, source)
    shutil.rmtree(source / "best")
    fork_at_selection(source, fork, CONFIG)
    code, out, _ = helpers.run_main(["--resume", fork, "--max-iterations", 7, "--no-progress"])
    assert code == 0 and not (fork / "best").exists()
    (policy,) = re.findall(r"policy: (\S+?);", out)
    assert Path(policy) == fork / "final" / "policy.npz" and Path(policy).is_file()
