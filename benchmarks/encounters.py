"""Two-robot encounters the circle never shows: does a policy pass them?

The training circle puts every pair of robots on a line through its centre, so each
encounter is exactly head-on and symmetric. This benchmark runs the small encounters a
random crowd is made of, each 6 m long, with random initial headings (as the protocol
draws them), under the evaluation's rules (true-contact collisions, 300 steps):

* ``head-on d``: two robots swap ends of two parallel lanes ``d`` m apart (``d = 0`` is
  the circle's case);
* ``crossing a``: two paths crossing at their midpoints at ``a`` degrees, both robots
  due there at the same time;
* ``parked d``: one robot drives past a robot standing on its own goal ``d`` m from the
  mover's straight path (what a random crowd's arrived robots are).

It prints, per encounter and policy, the success rate and the collision rate over the
episodes (an episode that neither succeeds nor collides timed out).

    python benchmarks/encounters.py                                 # default vs nh-orca
    python benchmarks/encounters.py --policy default,scenes,runs/default --episodes 64
    python benchmarks/encounters.py --conditions authors
"""

from __future__ import annotations

import argparse
import math

import numpy as np

HALF = 3.0  # half the length of every encounter (m)
OFFSETS = (0.0, 0.1, 0.2, 0.3, 0.5)
ANGLES = (45, 90, 135)


def encounters() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``name -> (start (2, 2), goal (2, 2))`` of every encounter (m)."""
    out = {}
    for d in OFFSETS:
        out[f"head-on {d}"] = (
            np.array([[-HALF, 0.0], [HALF, d]]),
            np.array([[HALF, 0.0], [-HALF, d]]),
        )
    for a in ANGLES:
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        out[f"crossing {a}"] = (
            np.array([[-HALF, 0.0], [-HALF * c, -HALF * s]]),
            np.array([[HALF, 0.0], [HALF * c, HALF * s]]),
        )
    for d in OFFSETS:
        out[f"parked {d}"] = (
            np.array([[-HALF, 0.0], [0.0, d]]),
            np.array([[HALF, 0.0], [0.0, d]]),
        )
    return out


def run(policy_name: str, conditions: str, episodes: int, seed: int) -> dict[str, tuple]:
    """``encounter -> (success rate, collision rate)`` of one policy."""
    from rvojax.evaluation import Evaluator, resolve_policy
    from rvojax.scenarios import LayoutScenario

    policy = resolve_policy(policy_name).under(conditions)
    evaluator = Evaluator(policy, episodes, seed)
    results = {}
    for name, (start, goal) in encounters().items():
        result = evaluator.run(name, LayoutScenario(start, goal), robots=2)
        results[name] = (result.success_rate, result.collisions / result.episodes)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy",
        default="default,nh-orca",
        help="comma-separated policies: shipped names, baselines, run directories",
    )
    parser.add_argument(
        "--conditions", default="physical", choices=("physical", "authors"), help="rules"
    )
    parser.add_argument("--episodes", type=int, default=32, help="episodes per encounter")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial headings")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    names = [p.strip() for p in args.policy.split(",") if p.strip()]
    table = {name: run(name, args.conditions, args.episodes, args.seed) for name in names}
    print(f"success / collision rate, {args.episodes} episodes each, {args.conditions} conditions")
    print("| encounter | " + " | ".join(f"`{n}`" for n in names) + " |")
    print("|---|" + "---:|" * len(names))
    for encounter in encounters():
        cells = [f"{table[n][encounter][0]:.2f} / {table[n][encounter][1]:.2f}" for n in names]
        print(f"| {encounter} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
