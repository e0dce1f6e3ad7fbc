"""Simulator throughput: robot-steps per second of ``NavigationEnv.step`` under ``vmap``.

Steps B environments of N robots with uniform random actions inside one ``lax.scan``
(observation, reward, collision checks and auto-reset included; the scan output depends
on every observation and reward, so nothing is dead-code eliminated). Compile time is
measured apart from the timed repetitions; the reported rate is the median.

    python benchmarks/env_throughput.py            # full grid
    python benchmarks/env_throughput.py --quick    # N=10/20 at B=1024 (< 60 s)

Prints one JSON object per line: N, B, scenario, robot_steps_per_s (median),
env_steps_per_s, compile_s, step_us (per environment step of the whole batch),
state_bytes (memory of the batched EnvState), repeats.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp

from rvojax.env import EnvParams, NavigationEnv
from rvojax.scenarios import make_scenario


def tree_bytes(tree) -> int:
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def measure(num_robots: int, batch: int, scenario: str, steps: int, repeats: int) -> dict:
    env = NavigationEnv(make_scenario(scenario, num_robots))
    params = EnvParams.train()
    keys = jax.random.split(jax.random.key(0), batch)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    @jax.jit
    def run(state, key):
        def body(state, k):
            k_act, k_env = jax.random.split(k)
            action = jax.random.uniform(k_act, (batch, num_robots, 2), minval=-1.0, maxval=1.0)
            obs, state, reward, terminated, truncated, _ = step(
                jax.random.split(k_env, batch), state, action, params
            )
            checksum = (
                jnp.sum(reward)
                + jnp.sum(obs.neighbours)
                + jnp.sum(obs.proprio)
                + jnp.sum(terminated)
                + jnp.sum(truncated)
            )
            return state, checksum

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    t0 = time.perf_counter()
    compiled = run.lower(state, jax.random.key(1)).compile()
    compile_s = time.perf_counter() - t0
    state, _ = jax.block_until_ready(compiled(state, jax.random.key(2)))  # warm-up
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        state, checksum = jax.block_until_ready(compiled(state, jax.random.key(3 + r)))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return {
        "N": num_robots,
        "B": batch,
        "scenario": scenario,
        "robot_steps_per_s": round(num_robots * batch * steps / median),
        "env_steps_per_s": round(batch * steps / median),
        "step_us": round(1e6 * median / steps, 1),
        "compile_s": round(compile_s, 2),
        "state_bytes": tree_bytes(state),
        "repeats": repeats,
        "steps_per_repeat": steps,
        "finite": bool(jnp.isfinite(checksum[-1])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="only N=10 and N=20 at B=1024 (under a minute)"
    )
    parser.add_argument("--robots", default="10,20", help="comma-separated N values")
    parser.add_argument("--batches", default="1,64,1024,4096", help="comma-separated B values")
    parser.add_argument(
        "--scenarios",
        default="circle,random",
        help="comma-separated scenarios (circle is the training scenario)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed repetitions (median)")
    args = parser.parse_args()
    print(
        json.dumps(
            {
                "machine": platform.machine(),
                "processor": platform.processor(),
                "devices": str(jax.devices()),
                "jax": jax.__version__,
            }
        )
    )
    if args.quick:
        grid = [(n, 1024, "circle") for n in (10, 20)]
    else:
        grid = [
            (int(n), int(b), s)
            for s in args.scenarios.split(",")
            for n in args.robots.split(",")
            for b in args.batches.split(",")
        ]
    for n, b, scenario in grid:
        # Keep each repetition near 0.2-1 s: more steps for small batches.
        steps = max(20, min(2000, 200_000 // (n * b)))
        print(json.dumps(measure(n, b, scenario, steps, args.repeats)), flush=True)


if __name__ == "__main__":
    main()
