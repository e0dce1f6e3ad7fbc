"""Training throughput: full PPO iterations and the rollout with the network in the loop.

For each network (the paper's size and rvojax's default) it measures, after compilation:

- ``samples_per_s``: robot-samples per second of whole PPO iterations (rollout, GAE,
  update) with the given preset's PPO settings;
- ``rollout_robot_steps_per_s``: robot-steps per second of the stochastic policy stepping
  the circle environments (policy forward + environment), and the network's achieved
  GFLOP/s in that rollout (forward FLOPs counted from the architecture);
- ``matmul_gflops``: this machine's float32 matmul rate (2048^3, median), measured in the
  same run, and the rollout's fraction of it;
- per curriculum stage of the default preset (``"stage"`` rows), the seconds of one PPO
  iteration in the steady state of training (the shipped policy's parameters, after
  warm-up iterations, so robots arrive and slots fall idle as they do in a run), with
  the preset's update (idle minibatches skipped) and, interleaved in the same run, the
  previous one (4 minibatches, none skipped), and their ratio.

    python benchmarks/train_throughput.py [--quick] [--paper-ppo] [--no-stages]

Prints one JSON object per line.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import platform
import statistics
import time

import jax

from rvojax.config import StageConfig, default_config, paper_config
from rvojax.env import NavigationEnv
from rvojax.networks import ActorCritic, NetworkConfig, init_params, param_count
from rvojax.policy import load_policy
from rvojax.ppo import init_runner, init_train_state, make_iteration, rollout


def median_time(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_gflops(size: int = 2048, repeats: int = 5) -> float:
    a = jax.random.normal(jax.random.key(0), (size, size))
    b = jax.random.normal(jax.random.key(1), (size, size))
    f = jax.jit(lambda a, b: a @ b)
    return 2 * size**3 / median_time(f, a, b, repeats=repeats) / 1e9


def forward_flops(config: NetworkConfig, kappa: int) -> int:
    """Multiply-add FLOPs (x2) of one observation through encoder(s), actor and critic."""
    h = config.gru_hidden
    # Input projection for all K slots, recurrent matmul for K - 1 of them (h0 = 0).
    gru = 2 * (kappa * 8 * 3 * h + (kappa - 1) * h * 3 * h)
    encoder = 2 * gru
    encoders = encoder if config.shared_encoder else 2 * encoder

    def mlp(widths, out):
        dims = [h + 6, *widths, out]
        return sum(2 * a * b for a, b in itertools.pairwise(dims))

    return encoders + mlp(config.actor_hidden, 2) + mlp(config.critic_hidden, 1)


def measure(name: str, config, robots: int, repeats: int, matmul: float, rollout_envs: int) -> dict:
    env = NavigationEnv(StageConfig(num_robots=robots).scenario(), config.kappa)
    params = init_params(config.network, jax.random.key(0), config.kappa)
    train_state = init_train_state(config.ppo, params)
    runner = init_runner(env, config.env, config.ppo, train_state, jax.random.key(1))
    iteration = jax.jit(make_iteration(env, config.env, config.network, config.ppo))
    t0 = time.perf_counter()
    runner, _ = jax.block_until_ready(iteration(runner))
    compile_s = time.perf_counter() - t0
    iteration_s = median_time(lambda r: iteration(r)[1], runner, repeats=repeats)
    samples = config.ppo.num_envs * config.ppo.rollout_steps * robots

    # The rollout alone, at a batch large enough to keep the matmuls busy (the
    # inference-throughput figure; training uses the preset's own batch above).
    network = ActorCritic(config.network)
    steps = 32
    roll_ppo = dataclasses.replace(config.ppo, num_envs=rollout_envs)
    roll_runner = init_runner(env, config.env, roll_ppo, train_state, jax.random.key(2))
    roll = jax.jit(
        lambda p, s, o, k: rollout(env, config.env, network, p, s, o, k, steps)[2].reward
    )
    rollout_s = median_time(
        roll, params, roll_runner.env_state, roll_runner.obs, roll_runner.key, repeats=repeats
    )
    rollout_rate = rollout_envs * steps * robots / rollout_s
    gflops = rollout_rate * forward_flops(config.network, config.kappa) / 1e9
    return {
        "network": name,
        "params": param_count(params),
        "robots": robots,
        "num_envs": config.ppo.num_envs,
        "rollout_steps": config.ppo.rollout_steps,
        "rollout_batch": f"{rollout_envs} envs x {robots} robots",
        "update": f"{config.ppo.update_mode}, {config.ppo.epochs}x{config.ppo.minibatches}"
        + (", idle skipped" if config.ppo.skip_idle_minibatches else ""),
        "samples_per_iteration": samples,
        "iteration_s": round(iteration_s, 3),
        "samples_per_s": round(samples / iteration_s),
        "rollout_robot_steps_per_s": round(rollout_rate),
        "rollout_network_gflops": round(gflops, 1),
        "matmul_gflops": round(matmul, 1),
        "rollout_fraction_of_matmul": round(gflops / matmul, 3),
        "forward_mflop_per_sample": round(forward_flops(config.network, config.kappa) / 1e6, 3),
        "compile_s": round(compile_s, 1),
        "repeats": repeats,
    }


def measure_stages(config, repeats: int, warmup: int = 30) -> list[dict]:
    """Steady-state iteration time of each stage, the preset's update against the
    unskipped 4-minibatch one, timed alternately (medians) so machine noise hits both."""
    params = load_policy("default").params
    variants = {
        "preset": config.ppo,
        "no skipping, 4 minibatches": dataclasses.replace(
            config.ppo, minibatches=4, skip_idle_minibatches=False
        ),
    }
    rows = []
    for index, stage in enumerate(config.stages):
        env_params = stage.env_params(config.env)
        env = NavigationEnv(stage.scenario(), config.kappa)
        runners, iterations, times, samples = {}, {}, {}, {}
        for name, ppo in variants.items():
            ppo = stage.ppo(ppo)
            iterations[name] = jax.jit(make_iteration(env, env_params, config.network, ppo))
            runner = init_runner(
                env, env_params, ppo, init_train_state(ppo, params), jax.random.key(index)
            )
            for _ in range(warmup):
                runner, _ = iterations[name](runner)
            runners[name], times[name], samples[name] = jax.block_until_ready(runner), [], []
        for _ in range(max(repeats, 5) * 4):
            for name in variants:
                t0 = time.perf_counter()
                runners[name], metrics = jax.block_until_ready(iterations[name](runners[name]))
                times[name].append(time.perf_counter() - t0)
                samples[name].append(float(metrics["samples"]))
        median = {name: statistics.median(t) for name, t in times.items()}
        slots = stage.ppo(config.ppo).num_envs * config.ppo.rollout_steps * stage.num_robots
        rows.append(
            {
                "stage": index,
                "robots": f"{stage.min_robots or stage.num_robots}-{stage.num_robots}",
                "slots_per_iteration": slots,
                "acting_fraction": round(statistics.mean(samples["preset"]) / slots, 3),
                "iteration_s": {name: round(t, 3) for name, t in median.items()},
                "speedup": round(median["no skipping, 4 minibatches"] / median["preset"], 2),
                "timed_iterations": len(times["preset"]),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--robots", type=int, default=10, help="robots per environment")
    parser.add_argument(
        "--rollout-envs", type=int, default=256, help="environments in the rollout-only measurement"
    )
    parser.add_argument(
        "--paper-ppo",
        action="store_true",
        help="also time the paper-sized network under the authors' full-batch PPO (minutes)",
    )
    parser.add_argument(
        "--no-stages", action="store_true", help="skip the per-stage steady-state timing"
    )
    args = parser.parse_args()
    repeats = 2 if args.quick else 5
    print(
        json.dumps(
            {"machine": platform.machine(), "devices": str(jax.devices()), "jax": jax.__version__}
        )
    )
    matmul = matmul_gflops()
    default = default_config()
    # The paper-sized network under rvojax's default PPO settings (so both rows share
    # batch shapes), and under the authors' own full-batch settings.
    paper_net = dataclasses.replace(default, network=NetworkConfig.paper())
    runs = [("default", default), ("paper-size", paper_net)]
    if args.paper_ppo:
        runs.append(("paper-size, paper PPO", paper_config()))
    for name, config in runs:
        row = measure(name, config, args.robots, repeats, matmul, args.rollout_envs)
        print(json.dumps(row), flush=True)
    if not args.no_stages:
        for row in measure_stages(default, repeats):
            print(json.dumps(row), flush=True)
    print(json.dumps({"matmul_gflops_end": round(matmul_gflops(), 1)}))


if __name__ == "__main__":
    main()
