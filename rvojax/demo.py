"""Environment demo: the circle scenario driven by the naive desired-velocity controller.

    python -m rvojax.demo --robots 10 --episodes 8

Prints each episode's arrivals and collisions, so a new user sees the simulator work in
seconds. The naive controller ignores the other robots, so collisions are expected: that
is what the RL-RVO policy learns to avoid.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from rvojax.baselines.desired import DesiredVelocityController
from rvojax.env import EnvParams, NavigationEnv
from rvojax.rollout import run_episodes
from rvojax.scenarios import make_scenario, scenario_names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rvojax.demo",
        description="Run the naive desired-velocity controller and print per-episode outcomes.",
    )
    parser.add_argument(
        "--scenario",
        default="circle",
        choices=scenario_names(),
        help="scenario generator (default: circle)",
    )
    parser.add_argument("--robots", type=int, default=10, help="robots per episode (default: 10)")
    parser.add_argument(
        "--episodes", type=int, default=8, help="episodes, all run in parallel (default: 8)"
    )
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default: 0)")
    parser.add_argument("--max-steps", type=int, default=300, help="step limit (default: 300)")
    args = parser.parse_args(argv)

    env = NavigationEnv(make_scenario(args.scenario, args.robots))
    params = EnvParams.evaluation(max_steps=args.max_steps, reset_on_collision=False)
    controller = DesiredVelocityController()
    run = jax.jit(lambda keys: run_episodes(env, params, controller, keys)[0])
    keys = jax.random.split(jax.random.key(args.seed), args.episodes)
    start = time.perf_counter()
    stats = jax.device_get(run(keys))
    elapsed = time.perf_counter() - start
    print(
        f"{args.scenario} scenario, {args.robots} robots, desired-velocity controller, "
        f"{args.episodes} episodes of up to {args.max_steps} steps ({elapsed:.1f} s incl. compile)"
    )
    for i in range(args.episodes):
        print(
            f"episode {i}: arrived {int(stats.arrived[i].sum())}/{args.robots}, "
            f"robots in collision {int(stats.collided[i].sum())}, "
            f"steps {int(stats.length[i])}, success {bool(stats.success[i])}"
        )
    print(f"success rate {np.mean(stats.success):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
