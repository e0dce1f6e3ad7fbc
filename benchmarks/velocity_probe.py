"""A trained policy evaluated with its observation judging its velocity: no training.

Writes a copy of the policy whose config turns ``EnvParams.observation_judges_velocity``
on (in the run's and every stage's parameters; the network is the policy's own), then
runs ``eval.py`` on the original and the copy side by side with the arguments given
after ``--``. The copy was not trained so: a probe of how much of a policy's failure the
command-judged ``r_e`` causes (docs/method.md section 3), not a protocol result.

    python benchmarks/velocity_probe.py --policy refined --out runs/velocity-probe -- \\
        --scenarios circle,random --robots 14,16,20 --episodes 500 --seed 1000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rvojax.evaluation import main as evaluate_main
from rvojax.policy import load_policy, save_policy


def judging_copy(name: str, directory: Path) -> Path:
    """Save ``name``'s parameters under a config observing the velocity; returns the
    directory."""
    policy = load_policy(name)
    config = policy.config.with_policy_fields(observation_judges_velocity=True)
    extra = {"probe": f"{name} evaluated with observation_judges_velocity, not trained so"}
    save_policy(directory, policy.params, config, extra)
    return directory


def main() -> int:
    argv = sys.argv[1:]
    rest = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="refined", help="a shipped name or policy path")
    parser.add_argument("--out", default="runs/velocity-probe", help="output directory")
    args = parser.parse_args(own)
    out = Path(args.out)
    copy = judging_copy(args.policy, out / "judging-velocity")
    return evaluate_main(["--policy", f"{args.policy},{copy}", "--out", str(out / "eval"), *rest])


if __name__ == "__main__":
    raise SystemExit(main())
