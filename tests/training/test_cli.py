"""The ``train.py`` command line: a sweep of bad inputs, each ending with exit code 2 and
one ``error:`` line (no traceback), before any training; --help, --print-config, and the
``train.py`` and ``python -m rvojax.training`` fronts."""

from __future__ import annotations

import dataclasses
import json
import runpy
import sys
from pathlib import Path

import pytest

from rvojax.config import PRESETS, TrainConfig, smoke_config
from rvojax.serialization import from_dict, to_dict
from rvojax.training import build_parser, main

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ["--preset", "smoke", "--no-progress"]


@pytest.fixture(scope="module")
def h(helpers):
    return helpers


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """Run directories that need no training: a config-only run (stopped before its first
    checkpoint), one whose checkpoints are all damaged, one with a corrupt config.json,
    one with another rvojax's config, an empty one, one holding a stray metrics.jsonl,
    and a plain file."""
    root = tmp_path_factory.mktemp("cli")
    config_only = root / "config-only"
    config_only.mkdir()
    (config_only / "config.json").write_text(json.dumps(to_dict(smoke_config())))
    damaged = root / "damaged"
    (damaged / "checkpoints" / "3").mkdir(parents=True)
    (damaged / "checkpoints" / "3" / "junk").write_text("not a checkpoint")
    corrupt = root / "corrupt-config"
    corrupt.mkdir()
    (corrupt / "config.json").write_text('{"seed": 0, "ppo": {')
    foreign = root / "foreign-config"
    foreign.mkdir()
    (foreign / "config.json").write_text(json.dumps({**to_dict(smoke_config()), "warp": 9}))
    (root / "empty").mkdir()
    (root / "stray").mkdir()
    (root / "stray" / "metrics.jsonl").write_text("someone else's\n")
    (root / "file").write_text("x")
    return root


# (argv, a fragment the error line must hold); {d} is the fixture's directory.
BAD_INPUTS = [
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--preset", "nope"], "invalid choice: 'nope'"),
    (["--seed", "x"], "argument --seed: invalid int value"),
    (["--seed", "-1"], "TrainConfig.seed"),
    (["--seed", "1.5"], "argument --seed: invalid int value"),
    (["--seed", str(2**32)], "TrainConfig.seed"),
    (["--num-envs", "0"], "PPOConfig.num_envs"),
    (["--num-envs", "abc"], "argument --num-envs: invalid int value"),
    (["--rollout-steps", "0"], "PPOConfig.rollout_steps"),
    (["--max-minutes", "-1"], "TrainConfig.max_minutes"),
    (["--max-minutes", "nan"], "TrainConfig.max_minutes"),
    (["--max-iterations", "0"], "--max-iterations: must be a positive integer"),
    (["--max-iterations", "many"], "--max-iterations: must be a positive integer"),
    (["--out"], "argument --out: expected one argument"),
    (["--set", "seed"], "FIELD=VALUE"),
    (["--set", "bogus=1"], "TrainConfig has no field 'bogus'"),
    (["--set", "ppo.bogus=1"], "PPOConfig has no field 'bogus'"),
    (["--set", "seed.x=1"], "TrainConfig.seed is a value, not a config section"),
    (["--set", "ppo.num_envs=0"], "PPOConfig.num_envs"),
    (["--set", "ppo.actor_lr=fast"], "PPOConfig.actor_lr: cannot parse 'fast'"),
    (["--set", "kappa=0"], "TrainConfig.kappa"),
    (["--set", "stages=[]"], "stages must not be empty"),
    (["--set", "stages=not json"], "TrainConfig.stages: cannot parse"),
    (["--set", 'stages=[{"num_robots": 2, "bogus": 1}]'], "bogus"),
    (["--set", 'stages=[{"num_robots": "two"}]'], "num_robots"),
    (["--set", "network.actor_hidden=[8,"], "NetworkConfig.actor_hidden: cannot parse"),
    (["--set", "selection.candidates=3", "--set", "selection.stages=2"], "selection.stages"),
    (["--set", "no_progress=true"], "TrainConfig has no field 'no_progress'"),
    (["--out", "{d}/file"], "is a file, not a run directory"),
    (["--out", "{d}/corrupt-config"], "corrupt-config/config.json to start a new run"),
    (["--out", "{d}/foreign-config"], "incompatible stored config"),
    (["--out", "{d}/stray"], "holds metrics.jsonl but no config.json"),
    (["--out", "{d}/file/run"], "cannot create the run directory"),
    (["--resume", "{d}/missing"], "no run to resume"),
    (["--resume", "{d}/empty"], "no run to resume"),
    (["--resume", "{d}/file"], "no run to resume (no training checkpoint, not a directory)"),
    (["--resume", "{d}/damaged"], "every training checkpoint is damaged"),
    (["--resume", "{d}/corrupt-config"], "corrupt-config/config.json to start a new run"),
    (["--resume", "{d}/foreign-config"], "incompatible stored config"),
    (["--resume", "{d}/config-only", "--seed", "3"], "drop --seed"),
    (["--resume", "{d}/config-only", "--set", "ppo.actor_lr=1e-4"], "drop --set"),
    (["--resume", "{d}/config-only", "--out", "{d}/elsewhere"], "drop --out"),
    (["--resume", "{d}/config-only", "--preset", "smoke"], "drop --preset"),
    (["--resume", "{d}/config-only", "--num-envs", "8"], "drop --num-envs"),
    (["--resume", "{d}/config-only", "--rollout-steps", "8"], "drop --rollout-steps"),
    (["--resume", "{d}/config-only", "--max-minutes", "nan"], "TrainConfig.max_minutes"),
    (["--resume", "{d}/config-only", "--extend-iterations", "0"], "must be a positive integer"),
    (["--init-policy", "{d}/missing"], "no policy found at"),
    (["--init-policy", "default"], "parameters do not match the network config"),
    (["--resume", "{d}/config-only", "--init-policy", "default"], "drop --init-policy"),
    (["--extend-iterations", "5"], "use it with --resume DIR"),
    (["--resume"], "argument --resume: expected one argument"),
]


@pytest.mark.parametrize(("argv", "fragment"), BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_is_one_error_line(argv, fragment, dirs, capsys, h):
    """Exit code 2, one ``error:`` line naming the problem on stderr, no traceback, and
    no run directory touched."""
    argv = [a.replace("{d}", str(dirs)) for a in argv]
    before = h.snapshot(dirs)
    resuming = "--resume" in argv
    code = main(argv if resuming else [*SMOKE, "--out", str(dirs / "new"), *argv])
    captured = capsys.readouterr()
    assert code == 2, captured
    line = h.single_error_line(captured.err)
    assert fragment.replace("{d}", str(dirs)) in line, line
    assert h.snapshot(dirs) == before
    for name in ("new", "elsewhere", "missing"):
        assert not (dirs / name).exists(), name


def test_a_refused_fresh_run_writes_nothing(reference, h):
    """A fresh run into a directory that holds a run fails before any work."""
    run = reference[0]
    before = h.snapshot(run)
    code, out, err = h.run_main([*SMOKE, "--out", run])
    assert code == 2 and "already holds a run" in h.single_error_line(err)
    assert h.snapshot(run) == before and "stage" not in out


EXPECTED_FLAGS = {
    "--preset",
    "--out",
    "--resume",
    "--seed",
    "--max-minutes",
    "--num-envs",
    "--rollout-steps",
    "--init-policy",
    "--set",
    "--extend-iterations",
    "--max-iterations",
    "--print-config",
    "--no-progress",
    "--tensorboard",
    "--devices",
    "--coordinator",
    "--num-processes",
    "--process-id",
    "--sweep",
}


def test_help_documents_every_flag(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    parser_flags = {
        option
        for action in build_parser()._actions
        for option in action.option_strings
        if option.startswith("--") and option != "--help"
    }
    assert parser_flags == EXPECTED_FLAGS
    for action in build_parser()._actions:
        assert action.help and len(action.help) > 10, action.option_strings
    for flag in EXPECTED_FLAGS:
        assert flag in text, flag
    (preset_action,) = [a for a in build_parser()._actions if "--preset" in a.option_strings]
    for name in PRESETS:
        assert f"{name} (" in preset_action.help, name
    for word in (
        "FIELD=VALUE",
        "ppo.actor_lr",
        "--resume",
    ):
        assert word in text


@pytest.mark.parametrize("front", ["train.py", "-m rvojax.training"])
def test_fronts(front, capsys, monkeypatch):
    """``python train.py`` and ``python -m rvojax.training`` run the CLI's main."""
    monkeypatch.setattr(sys, "argv", [front, "--preset", "smoke", "--print-config"])
    with pytest.raises(SystemExit) as info:
        if front == "train.py":
            runpy.run_path(str(ROOT / "train.py"), run_name="__main__")
        else:
            runpy.run_module("rvojax.training", run_name="__main__", alter_sys=True)
    assert info.value.code == 0
    assert from_dict(TrainConfig, json.loads(capsys.readouterr().out)) == smoke_config()


def test_print_config(dirs, h):
    code, out, _ = h.run_main(
        ["--preset", "smoke", "--print-config", "--seed", 5, "--num-envs", 3,
         "--set", "network.actor_hidden=[8, 8]", "--set", "max_minutes=2"]
    )  # fmt: skip
    assert code == 0
    base = smoke_config(seed=5, max_minutes=2.0)
    expected = dataclasses.replace(
        base,
        ppo=dataclasses.replace(base.ppo, num_envs=3),
        network=dataclasses.replace(base.network, actor_hidden=(8, 8)),
    )
    assert from_dict(TrainConfig, json.loads(out)) == expected
    # With --resume, the stored config of that run (here one stopped before its first
    # checkpoint, so config.json's).
    code, out, _ = h.run_main(["--resume", dirs / "config-only", "--print-config"])
    assert code == 0 and from_dict(TrainConfig, json.loads(out)) == smoke_config()
    code, out, _ = h.run_main(["--preset", "paper", "--print-config"])
    assert code == 0 and json.loads(out)["name"] == "paper"
    code, out, _ = h.run_main(["--print-config"])
    assert code == 0 and json.loads(out)["name"] == "default"


def test_a_policy_field_set_on_the_run_holds_in_every_stage(h):
    # The default's third stage has an environment of its own; the switch set on the
    # run's must reach it, since a policy is trained and evaluated with one value.
    code, out, _ = h.run_main(
        ["--print-config", "--set", "env.observation_judges_velocity=true",
         "--set", "env.action_scale=0.25", "--set", "env.dt=0.1"]
    )  # fmt: skip
    assert code == 0
    config = from_dict(TrainConfig, json.loads(out))
    default = PRESETS["default"]()
    assert any(stage.env is not None for stage in default.stages)
    for stage in config.stages:
        env = stage.env_params(config.env)
        assert env.observation_judges_velocity is True and env.action_scale == 0.25
    assert config == default.with_policy_fields(observation_judges_velocity=True, action_scale=0.25)


def test_print_config_of_a_resumed_run(reference, h):
    code, out, _ = h.run_main(["--resume", reference[0], "--print-config"])
    assert code == 0 and from_dict(TrainConfig, json.loads(out)) == smoke_config()
