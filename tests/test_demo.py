"""The command-line demo: ``python -m rvojax.demo`` prints per-episode outcomes."""

from __future__ import annotations

import re

import pytest

from rvojax import demo

LINE = re.compile(
    r"episode (\d+): arrived (\d+)/(\d+), robots in collision (\d+), steps (\d+), "
    r"success (True|False)"
)


def test_demo_prints_and_returns_zero(capsys):
    assert demo.main(["--robots", "4", "--episodes", "3", "--max-steps", "60", "--seed", "2"]) == 0
    out = capsys.readouterr().out
    assert "circle scenario, 4 robots, desired-velocity controller, 3 episodes" in out
    episodes = [m.groups() for m in LINE.finditer(out)]
    assert [int(e[0]) for e in episodes] == [0, 1, 2]
    successes = 0
    for _, arrived, robots, collided, steps, success in episodes:
        arrived, robots, collided, steps = int(arrived), int(robots), int(collided), int(steps)
        assert robots == 4 and 0 <= arrived + collided <= 4
        assert 1 <= steps <= 60
        if success == "True":
            successes += 1
            assert arrived == 4 and collided == 0
    rate = float(re.search(r"success rate (\d\.\d\d)", out).group(1))
    assert rate == pytest.approx(successes / 3, abs=0.006)


def test_demo_rejects_unknown_scenario(capsys):
    with pytest.raises(SystemExit) as exc:
        demo.main(["--scenario", "maze"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
