"""Simulator throughput: robot-steps per second of ``NavigationEnv.step`` under ``vmap``.

Steps B environments of N robots with uniform random actions inside one ``lax.scan``
(observation, reward, collision checks and auto-reset included; the scan output depends
on every observation and reward, so nothing is dead-code eliminated). Compile time is
measured apart from the timed repetitions; the reported rate is the median.

    python benchmarks/env_throughput.py            # full grid
    python benchmarks/env_throughput.py --quick    # N=10/20 at B=1024, every scenario

Scenarios: ``circle`` (the fixed ring of the evaluation: its reset positions are
compile-time constants, so XLA folds most of the reset observation away),
``circle-train`` (the training stages' ring, rotated at random at each reset: the
baseline of a reset that costs a full observation), ``random`` (the exact
:class:`~rvojax.scenarios.RandomScenario`, whose sequential rejection sampler runs at
every step because ``step`` computes a reset layout for every environment) and
``random-pool`` (the same wrapped in a :class:`~rvojax.scenarios.PooledScenario` of
``--pool`` pre-drawn layouts, the training option ``StageConfig.layout_pool``).

``--resets R1,R2,...`` times every setting with each number of shared reset draws per
step (:meth:`~rvojax.env.NavigationEnv.step_batch`'s optimistic resets, the training
option ``PPOConfig.resets_per_step``; 0, the default: one reset per environment).

    python benchmarks/env_throughput.py --quick --scenarios circle-train,random-pool --resets 0,64

``--episodes plain,respawn`` times each setting under each episode rule: ``plain``
(``EnvParams.train()``: the episode restarts at the first collision) and ``respawn``
(``EnvParams.respawn``, the authors' training episodes: a robot that collides or runs
out of its own steps goes back to its start, which costs a second observation per step).

Prints one JSON object per line: N, B, scenario, resets, episodes, robot_steps_per_s (median),
env_steps_per_s, compile_s, pool_s (drawing the pool, random-pool only), step_us (per
environment step of the whole batch), state_bytes (memory of the batched EnvState),
repeats. The repetitions of all settings are interleaved (round-robin), so ratios
between settings of one run hold even on a loaded machine.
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
from rvojax.scenarios import PooledScenario, Scenario, make_scenario

SCENARIOS = ("circle", "circle-train", "random", "random-pool")


def tree_bytes(tree) -> int:
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def build_scenario(name: str, num_robots: int, pool: int) -> tuple[Scenario, float]:
    """The named benchmark scenario and the seconds spent drawing its pool (0: none)."""
    if name == "circle-train":
        return make_scenario("circle", num_robots, random_rotation=True), 0.0
    if name != "random-pool":
        return make_scenario(name, num_robots), 0.0
    scenario = PooledScenario(make_scenario("random", num_robots), size=pool)
    t0 = time.perf_counter()
    scenario.layouts()  # drawn once and cached: keep it out of compile_s
    return scenario, time.perf_counter() - t0


EPISODE_RULES = {
    "plain": EnvParams.train(),
    "respawn": EnvParams.train(reset_on_collision=False, respawn=True),
}


def prepare(
    num_robots: int,
    batch: int,
    scenario: str,
    steps: int,
    pool: int = 4096,
    resets: int = 0,
    episodes: str = "plain",
) -> dict:
    """Compile one setting and run it once (warm-up). Returns the setting's row so far
    and, under ``"_run"``, a function ``repeat(r) -> seconds`` timing one repetition."""
    generator, pool_s = build_scenario(scenario, num_robots, pool)
    env = NavigationEnv(generator)
    params = EPISODE_RULES[episodes]
    keys = jax.random.split(jax.random.key(0), batch)
    _, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)

    @jax.jit
    def run(state, key):
        def body(state, k):
            k_act, k_env = jax.random.split(k)
            action = jax.random.uniform(k_act, (batch, num_robots, 2), minval=-1.0, maxval=1.0)
            obs, state, reward, terminated, truncated, _ = env.step_batch(
                k_env, state, action, params, resets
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
    carry = {"state": jax.block_until_ready(compiled(state, jax.random.key(2)))[0]}  # warm-up
    row = {
        "N": num_robots,
        "B": batch,
        "scenario": scenario,
        "resets": resets,
        "episodes": episodes,
        "compile_s": round(compile_s, 2),
        "pool_s": round(pool_s, 2),
        "pool": pool if scenario == "random-pool" else 0,
        "state_bytes": tree_bytes(carry["state"]),
        "steps_per_repeat": steps,
        "times": [],
    }

    def repeat(r: int) -> float:
        t0 = time.perf_counter()
        carry["state"], checksum = jax.block_until_ready(
            compiled(carry["state"], jax.random.key(3 + r))
        )
        seconds = time.perf_counter() - t0
        row["times"].append(seconds)
        row["finite"] = bool(jnp.isfinite(checksum[-1]))
        return seconds

    row["_run"] = repeat
    return row


def summarise(case: dict) -> dict:
    """The printed row of a prepared and timed setting (rates from the median time)."""
    row = {k: v for k, v in case.items() if k not in ("_run", "times")}
    median = statistics.median(case["times"])
    n, b, steps = case["N"], case["B"], case["steps_per_repeat"]
    return {
        **row,
        "robot_steps_per_s": round(n * b * steps / median),
        "env_steps_per_s": round(b * steps / median),
        "step_us": round(1e6 * median / steps, 1),
        "repeats": len(case["times"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="only N=10 and N=20 at B=1024, every scenario"
    )
    parser.add_argument("--robots", default="10,20", help="comma-separated N values")
    parser.add_argument("--batches", default="1,64,1024,4096", help="comma-separated B values")
    parser.add_argument(
        "--scenarios",
        default=",".join(SCENARIOS),
        help=f"comma-separated scenarios of {SCENARIOS} (circle is the training scenario)",
    )
    parser.add_argument("--pool", type=int, default=4096, help="layouts in random-pool")
    parser.add_argument(
        "--resets",
        default="0",
        help="comma-separated shared reset draws per step (0: one per environment)",
    )
    parser.add_argument(
        "--episodes",
        default="plain",
        help=f"comma-separated episode rules of {tuple(EPISODE_RULES)} (plain: restart at "
        "the first collision; respawn: the authors' per-robot respawn)",
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed repetitions (median)")
    args = parser.parse_args()
    for name in args.episodes.split(","):
        if name not in EPISODE_RULES:
            parser.error(f"--episodes: {name!r} is not one of {tuple(EPISODE_RULES)}")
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
        grid = [(n, 1024, s) for s in args.scenarios.split(",") for n in (10, 20)]
    else:
        grid = [
            (int(n), int(b), s)
            for s in args.scenarios.split(",")
            for n in args.robots.split(",")
            for b in args.batches.split(",")
        ]
    # Every setting is compiled first, then the timed repetitions go round the settings
    # in turn, so a change of load on a shared machine hits all of them alike and the
    # ratios between scenarios stay meaningful.
    cases = []
    for n, b, scenario in grid:
        # Keep each repetition near 0.2-1 s: more steps for small batches.
        steps = max(20, min(2000, 200_000 // (n * b)))
        for resets in (int(r) for r in args.resets.split(",")):
            for episodes in args.episodes.split(","):
                cases.append(prepare(n, b, scenario, steps, args.pool, resets, episodes))
    for r in range(args.repeats):
        for case in cases:
            case["_run"](r)
    for case in cases:
        print(json.dumps(summarise(case)), flush=True)


if __name__ == "__main__":
    main()
