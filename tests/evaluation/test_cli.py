"""The ``eval.py`` command line: outputs, the JSON schema, the RL policy path, results
printed before files are written, figures on the default install, and a sweep of bad
inputs that must each end in one ``error:`` line (exit status 2, no traceback) before
any evaluation work."""

from __future__ import annotations

import json
import runpy
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rvojax.evaluation import SUMMARY_KEYS, cli, main, resolve_policy
from rvojax.policy import POLICY_FORMAT
from rvojax.serialization import to_dict

# The settings below repeat (desired/orca, 3 robots, 2 episodes, 120 steps) so the
# tests share compiled programs; the persistent cache lets other modules' worker
# processes reuse them too.
pytestmark = pytest.mark.usefixtures("persistent_compilation_cache")

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY = ["--robots", "3", "--episodes", "2", "--max-steps", "120", "--no-cache", "--no-progress"]
TINY += ["--conditions", "physical"]


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    """``(exit status, stdout, stderr)`` of ``main(argv)`` in this process."""
    try:
        status = main(argv)
    except SystemExit as exit_:  # argparse's own errors and --help
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def assert_one_error_line(status: int, out: str, err: str) -> str:
    assert status == 2, (status, err)
    assert "Traceback" not in out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert out == ""
    return lines[0]


# ---------------------------------------------------------------------- outputs


def test_cli_writes_table_json_and_figures(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["--policy", "desired", "--scenarios", "circle,random", *TINY, "--out", str(out)]
    status, printed, err = run_cli(argv, capsys)
    assert status == 0, err
    assert "### circle scenario" in printed and "RL-RVO (paper)" in printed
    assert (out / "table.md").read_text() in printed
    data = json.loads((out / "results.json").read_text())
    assert len(data["results"]) == 2
    assert data["meta"]["episodes"] == 2 and data["meta"]["seed"] == 0
    assert data["meta"]["max_steps"] == 120 and data["meta"]["argv"] == argv
    assert set(SUMMARY_KEYS) <= set(data["results"][0])
    assert data["paper"]["RL-RVO"]["circle"]["6"][:2] == [1.0, 78.29]
    for name in ("metrics.png", "trajectories_desired.png"):
        blob = (out / name).read_bytes()
        assert blob.startswith(PNG_MAGIC) and len(blob) > 10_000
    assert f"wrote {out / 'table.md'}" in err


def test_cli_json_stdout_is_exactly_one_object(tmp_path, capfd):
    """At the file-descriptor level: nothing else (logs, warnings) reaches stdout."""
    argv = ["--policy", "orca,desired", "--scenarios", "circle,random", *TINY, "--json"]
    assert main([*argv, "--no-figures", "--out", str(tmp_path / "o")]) == 0
    captured = capfd.readouterr()
    payload = json.loads(captured.out)  # the whole of stdout
    assert list(payload) == ["results"]
    entries = payload["results"]
    assert [(e["policy"], e["scenario"]) for e in entries] == [
        ("orca", "circle"),
        ("orca", "random"),
        ("desired", "circle"),
        ("desired", "random"),
    ]
    for e in entries:
        assert list(e) == list(SUMMARY_KEYS)
        assert e["robots"] == 3 and e["episodes"] == 2
        assert 0.0 <= e["success_rate"] <= 1.0
        assert e["collisions"] + e["timeouts"] + round(2 * e["success_rate"]) == 2
        assert e["action_cost_ms"] > 0.0
        if e["success_rate"] > 0:
            assert 10 < e["travel_time_mean"] <= 120 and e["travel_time_std"] >= 0.0
        assert 0.0 < e["avg_speed_mean"] <= 1.5
    assert entries[0]["success_rate"] == 1.0  # three robots on a 4 m circle: easy for ORCA
    assert "evaluated 4 settings" in captured.err


def test_cli_rl_policy_path(smoke_policy, tmp_path, capsys):
    smoke_policy, _, _ = smoke_policy
    out = tmp_path / "rl"
    argv = ["--policy", str(smoke_policy), "--scenarios", "circle", "--robots", "3"]
    argv += ["--episodes", "2", "--max-steps", "30", "--json", "--no-figures", "--no-cache"]
    status, printed, err = run_cli([*argv, "--out", str(out), "--no-progress"], capsys)
    assert status == 0, err
    physical, authors = json.loads(printed)["results"]  # both conditions by default
    assert (physical["conditions"], authors["conditions"]) == ("physical", "authors")
    for entry in (physical, authors):
        assert entry["policy"] == str(smoke_policy) and entry["episodes"] == 2
        assert entry["collisions"] + entry["timeouts"] + round(2 * entry["success_rate"]) == 2
    data = json.loads((out / "results.json").read_text())
    # Physically with the policy's own action scale and the protocol's other settings;
    # in the authors' conditions with their rules and their test scripts' mu = 1.
    env = data["meta"]["env_params"][f"{smoke_policy} (physical)"]
    assert env["action_scale"] == 0.7 and env["collision_margin"] == 0.0
    assert env["sensing_range"] == 4.0 and env["max_steps"] == 30
    assert not env["round_controls"] and not env["turn_clip_upper_only"]
    env = data["meta"]["env_params"][f"{smoke_policy} (authors)"]
    assert env["action_scale"] == 1.0 and env["max_steps"] == 30
    assert env["round_controls"] and env["turn_clip_upper_only"] and env["round_observation"]
    table = (out / "table.md").read_text()
    header = next(line for line in table.splitlines() if line.startswith("| Robots"))
    cells = [c.strip() for c in header.strip("|").split("|")]
    # The paper's success column stands right after the authors-conditions one.
    at = cells.index(f"Success: `{smoke_policy}` authors")
    assert cells[at - 1] == f"Success: `{smoke_policy}` physical"
    assert cells[at + 1] == "Success: RL-RVO (paper)"
    assert f"Per-robot speed (m/s) / std: `{smoke_policy}` authors" in cells


@pytest.mark.parametrize("as_json", [True, False], ids=["json", "table"])
def test_results_are_printed_before_files_are_written(as_json, tmp_path, capsys, monkeypatch):
    """The output directory vanishes during the run (a file takes its place): the
    results still reach stdout, then one error line names the directory."""
    out = tmp_path / "out"
    evaluate = cli.evaluate

    def evaluate_then_lose_the_directory(*args, **kwargs):
        results = evaluate(*args, **kwargs)
        shutil.rmtree(out)
        out.write_text("not a directory any more")
        return results

    monkeypatch.setattr(cli, "evaluate", evaluate_then_lose_the_directory)
    argv = ["--policy", "desired", "--scenarios", "random", *TINY, "--no-figures"]
    argv += ["--out", str(out), *(["--json"] if as_json else [])]
    status, printed, err = run_cli(argv, capsys)
    assert status == 2 and "Traceback" not in err
    if as_json:
        (entry,) = json.loads(printed)["results"]
        assert entry["scenario"] == "random" and entry["episodes"] == 2
    else:
        assert "### random scenario" in printed
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"error: cannot write results to {out}")


def test_figures_are_skipped_with_one_line_without_matplotlib(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` fails
    out = tmp_path / "out"
    argv = ["--policy", "desired", "--scenarios", "circle", *TINY, "--out", str(out)]
    status, printed, err = run_cli(argv, capsys)
    assert status == 0, err
    notes = [line for line in err.splitlines() if "matplotlib" in line]
    assert len(notes) == 1 and "figures skipped" in notes[0] and "pip install" in notes[0]
    assert "### circle scenario" in printed
    assert sorted(p.name for p in out.iterdir()) == ["results.json", "table.md"]


def test_eval_py_is_the_same_command_line(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["eval.py", "--robots", "6,x", "--no-cache"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(REPO / "eval.py"), run_name="__main__")
    captured = capsys.readouterr()
    assert_one_error_line(exit_.value.code, captured.out, captured.err)


# ------------------------------------------------------------------- bad inputs


@pytest.fixture
def no_evaluation(monkeypatch, tmp_path):
    """Bad input must fail before any work: the evaluation itself is switched off."""
    monkeypatch.chdir(tmp_path)

    def refuse(*args, **kwargs):
        raise AssertionError("the evaluation started on bad input")

    monkeypatch.setattr(cli, "evaluate", refuse)
    (tmp_path / "file").write_text("a regular file")
    return tmp_path


BAD_ARGUMENTS = [
    (["--bogus"], "unrecognized arguments"),
    (["--episodes", "many"], "argument --episodes"),
    (["--seed", "1.5"], "argument --seed"),
    (["--max-steps", "x"], "argument --max-steps"),
    (["--workers", "two"], "argument --workers"),
    (["--plot-robots", "x"], "argument --plot-robots"),
    (["--policy"], "expected one argument"),
    (["--policy", ""], "--policy is empty"),
    (["--policy", " , "], "--policy is empty"),
    (["--policy", "no-such-policy"], "unknown policy 'no-such-policy'"),
    (["--policy", "orca,ghost"], "unknown policy 'ghost'"),
    (["--policy", "missing/dir"], "no policy found"),
    (["--scenarios", "maze"], "unknown scenario 'maze'"),
    (["--scenarios", ","], "no scenario given"),
    (["--conditions", "paper"], "unknown conditions 'paper'"),
    (["--conditions", ","], "no conditions given"),
    (["--robots", ""], "bad robot number ''"),
    (["--robots", "6,ten"], "bad robot number 'ten'"),
    (["--robots", "6,,10"], "bad robot number ''"),
    (["--robots", "2.5"], "bad robot number '2.5'"),
    (["--robots", "0"], "must be >= 1"),
    (["--robots", "-3"], "must be >= 1"),
    (["--scenarios", "random", "--robots", "70"], "infeasible"),
    (["--scenarios", "circle", "--robots", "80"], "overlap"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--episodes", "-5"], "--episodes must be >= 1"),
    (["--seed", "-1"], "--seed must be in"),
    (["--seed", str(2**31)], "--seed must be in"),
    (["--max-steps", "0"], "--max-steps must be >= 1"),
    (["--max-steps", "100000000"], "--max-steps 100000000"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--workers", "-2"], "--workers must be >= 1"),
    (["--robots", "6", "--plot-robots", "7"], "--plot-robots 7 is not one of"),
    (["--out", "{tmp}/file"], "exists and is not a directory"),
    (["--out", "{tmp}/file/sub"], "file is not a directory"),
    (["--cache-dir", "{tmp}/file/cache"], "cannot use --cache-dir"),
]


@pytest.mark.parametrize(
    ("argv", "expected"), BAD_ARGUMENTS, ids=[" ".join(a) for a, _ in BAD_ARGUMENTS]
)
def test_bad_arguments_end_in_one_error_line(argv, expected, no_evaluation, capsys):
    tmp = no_evaluation
    base = ["--policy", "orca", "--scenarios", "circle", "--robots", "3", "--no-progress"]
    base += ["--out", str(tmp / "out")]
    if "--cache-dir" not in argv:
        base.append("--no-cache")
    argv = [a.replace("{tmp}", str(tmp)) for a in argv]
    line = assert_one_error_line(*run_cli([*base, *argv], capsys))
    assert expected in line
    assert not (tmp / "out").exists()  # nothing created on the way to the error


def write_policy_file(directory: Path, params, header) -> Path:
    """A ``policy.npz`` written by hand (the format of :func:`rvojax.policy.save_policy`),
    so malformed contents can be stored."""
    directory.mkdir(parents=True)
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    flat = {
        "param:" + "/".join(str(getattr(k, "key", k)) for k in path): np.asarray(leaf)
        for path, leaf in leaves
    }
    blob = header if isinstance(header, bytes) else json.dumps(header).encode()
    np.savez(directory / "policy.npz", header=np.frombuffer(blob, np.uint8), **flat)
    return directory


@pytest.fixture(scope="module")
def bad_policies(smoke_policy, tmp_path_factory):
    """``{kind: policy directory}`` of files that must be rejected on loading."""
    good_dir, params, config = smoke_policy
    root = tmp_path_factory.mktemp("bad-policies")
    header = {"format": POLICY_FORMAT, "config": to_dict(config), "extra": {}}
    cast = lambda f: jax.tree.map(lambda x: f(np.asarray(x)), params)
    good = (Path(good_dir) / "policy.npz").read_bytes()
    files = {
        "json-list-header": (params, [1, 2, 3]),
        "header-not-json": (params, b"\x00\xffnot json"),
        "format-99": (params, {**header, "format": 99}),
        "config-is-a-list": (params, {**header, "config": [1, 2]}),
        "config-bad-field": (params, {**header, "config": {"network": "huge"}}),
        "complex-params": (cast(lambda x: x.astype(np.complex64)), header),
        "nan-params": (cast(lambda x: np.full_like(x, np.nan)), header),
        "inf-params": (cast(lambda x: np.full_like(x, np.inf)), header),
        "integer-params": (cast(lambda x: x.astype(np.int32)), header),
        "wrong-shapes": (cast(lambda x: x[..., :-1] if x.ndim else x), header),
    }
    out = {kind: write_policy_file(root / kind, p, h) for kind, (p, h) in files.items()}
    control = write_policy_file(root / "control", params, header)
    assert resolve_policy(str(control)).kind == "network"  # the hand-written format is right
    raw = {
        "random-bytes": np.random.default_rng(0).bytes(4096),
        "empty-file": b"",
        "truncated": good[: len(good) // 2],
    }
    for kind, blob in raw.items():
        (root / kind).mkdir()
        (root / kind / "policy.npz").write_bytes(blob)
        out[kind] = root / kind
    np.savez(root / "no-header.npz", weights=np.ones(3))
    out["no-header"] = root / "no-header.npz"
    (root / "empty-dir").mkdir()
    out["empty-dir"] = root / "empty-dir"
    return out


BAD_POLICY_FILES = [
    "random-bytes",
    "empty-file",
    "truncated",
    "no-header",
    "empty-dir",
    "json-list-header",
    "header-not-json",
    "format-99",
    "config-is-a-list",
    "config-bad-field",
    "complex-params",
    "nan-params",
    "inf-params",
    "integer-params",
    "wrong-shapes",
]


@pytest.mark.parametrize("kind", BAD_POLICY_FILES)
def test_bad_policy_files_end_in_one_error_line(kind, bad_policies, no_evaluation, capsys):
    path = bad_policies[kind]
    argv = ["--policy", str(path), "--scenarios", "circle", "--robots", "3", "--no-cache"]
    argv += ["--no-progress", "--out", str(no_evaluation / "out")]
    line = assert_one_error_line(*run_cli(argv, capsys))
    assert path.name in line  # the message names the file
    assert not (no_evaluation / "out").exists()
