"""Deployment latency: one robot's complete control action with the NumPy runtime, and
the StableHLO artifact and the ONNX model on a batch of 20 robots.

For each network size (the shipped ``default`` policy, GRU 64 / MLP 128-128, and a
paper-sized network, GRU 256 / MLP 256-256, with random parameters) the policy is
exported (``rvojax.export``) to a temporary directory, then:

* ``median_ms`` / ``p99_ms``: one call of ``rvojax_runtime.Controller.step`` from raw
  world-frame states (argument checks, the observation of 19 neighbours, the network,
  the command and the omni-to-unicycle conversion), timed in a child process that
  imports only NumPy and the exported ``rvojax_runtime.py``, NumPy on one thread
  (``OMP/OPENBLAS/MKL_NUM_THREADS=1``). Targets: 0.2 ms shipped, 1 ms paper-sized.
  ``cpu_median_ms`` is the same calls' thread CPU time (wall time less the time the
  process was preempted: on a shared machine it tells the work from the waiting).
* ``stablehlo_batch20_median_ms`` / ``_p99_ms``: ``jax.export.deserialize(...).call`` on
  20 observations (the network only), results copied back to NumPy.
* ``onnx_batch1_median_ms`` / ``onnx_batch20_median_ms`` (and ``_p99_ms``): ONNX
  Runtime on ``act.onnx`` (``--onnx`` export), one thread, the network only, on 1 and
  20 observations.
* With ``--baseline FILE`` (another ``rvojax_runtime.py``, e.g. the copy in an older
  export directory): ``baseline_median_ms`` / ``baseline_p99_ms`` /
  ``baseline_cpu_median_ms`` of that runtime on the same export and the same calls,
  timed in the same child process, the two controllers called in turn, so that a
  shared machine's load weighs on both alike; ``speedup`` is the ratio of the medians.

    python benchmarks/runtime_latency.py            # 2,000 timed calls per measurement
    python benchmarks/runtime_latency.py --quick    # 300 (< 1 minute)
    python benchmarks/runtime_latency.py --baseline old_export/rvojax_runtime.py

Prints one JSON object per network size.
"""

from __future__ import annotations

import os

# Before NumPy is imported, here and in the child process (which inherits them).
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

NEIGHBOURS = 19
SCENES = 64
TARGET_MS = {"shipped": 0.2, "paper": 1.0}

# The child process: only NumPy and the exported runtime (jax is never imported).
WORKER = """
import importlib.util, json, sys, time
import numpy as np
export_dir, baseline = sys.argv[1:3]
repeats, warmup, neighbours, scenes = map(int, sys.argv[3:7])
sys.path.insert(0, export_dir)
import rvojax_runtime as rt
runtimes = [rt]
if baseline:  # another runtime file, timed in turn with this one on the same calls
    spec = importlib.util.spec_from_file_location("baseline_runtime", baseline)
    runtimes.append(importlib.util.module_from_spec(spec))
    sys.modules[spec.name] = runtimes[-1]  # dataclasses look their module up
    spec.loader.exec_module(runtimes[-1])
controllers = [r.Controller(r.load(export_dir)) for r in runtimes]
rng = np.random.default_rng(0)
# One robot at the origin heading for (4, 4) among neighbours spread over 8 m x 8 m (some
# beyond the 4 m sensing range), all moving: a crowded moment of a 20-robot episode.
cases = [dict(position=rng.uniform(-0.2, 0.2, 2), heading=rng.uniform(-3, 3),
              velocity=rng.uniform(-1, 1, 2), goal=np.array([4.0, 4.0]),
              neighbour_position=rng.uniform(-4, 4, (neighbours, 2)),
              neighbour_velocity=rng.uniform(-1, 1, (neighbours, 2)),
              neighbour_radius=0.2) for _ in range(scenes)]
times = [[] for _ in controllers]
cpu = [[] for _ in controllers]
commands = [[] for _ in controllers]
for i in range(warmup + repeats):
    case = cases[i % scenes]
    # Each runtime goes first every other call (the first of a pair may find colder caches).
    for j in range(len(controllers))[:: 1 if i % 2 else -1]:
        controller = controllers[j]
        start, start_cpu = time.perf_counter(), time.thread_time()
        command = controller.step(**case)
        times[j].append(time.perf_counter() - start)
        cpu[j].append(time.thread_time() - start_cpu)
        commands[j].append(command)
assert "jax" not in sys.modules
# The largest gap between the runtimes' (v, omega), 0 without a baseline.
gap = float(np.abs(np.subtract(commands[0], commands[-1])).max())
print(json.dumps([[t[warmup:], c[warmup:]] for t, c in zip(times, cpu)] + [gap]))
"""


def _stats(times: list[float]) -> tuple[float, float]:
    ms = 1e3 * np.asarray(times)
    return round(float(np.median(ms)), 4), round(float(np.percentile(ms, 99)), 4)


def _paper_sized_policy():
    """A policy of the paper's sizes with random parameters (latency does not depend on
    their values)."""
    import jax

    from rvojax.config import default_config
    from rvojax.networks import NetworkConfig, init_params
    from rvojax.policy import policy_from_params

    config = default_config(network=NetworkConfig.paper())
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(lambda: init_params(config.network, jax.random.key(0), config.kappa))
    params = jax.tree.map(lambda x: rng.normal(0.0, 0.05, x.shape).astype(np.float32), shapes)
    return policy_from_params(config, params, name="paper-sized (random parameters)")


def _stablehlo_latency(out: Path, repeats: int, warmup: int) -> tuple[float, float]:
    import jax

    from rvojax.export import load_stablehlo
    from rvojax.export.artifacts import sample_observations

    exported = load_stablehlo(out)
    proprio, neighbours, mask = sample_observations(5, count=20)
    times = []
    for _ in range(warmup + repeats):
        start = time.perf_counter()
        np.asarray(jax.block_until_ready(exported.call(proprio, neighbours, mask)))
        times.append(time.perf_counter() - start)
    return _stats(times[warmup:])


def _onnx_latency(out: Path, repeats: int, warmup: int, batch: int) -> tuple[float, float]:
    from rvojax.export import ONNX_FILE, onnx_session, run_onnx
    from rvojax.export.artifacts import sample_observations

    session = onnx_session(out / ONNX_FILE, threads=1)
    observations = sample_observations(5, count=batch)
    times = []
    for _ in range(warmup + repeats):
        start = time.perf_counter()
        run_onnx(session, *observations)
        times.append(time.perf_counter() - start)
    return _stats(times[warmup:])


def measure(
    name: str, policy, root: Path, repeats: int, warmup: int, baseline: Path | None = None
) -> dict:
    from rvojax.export import export_policy
    from rvojax.networks import param_count

    out = export_policy(policy, root / name, check=False, onnx=True)
    child = subprocess.run(
        [
            sys.executable,
            "-c",
            WORKER,
            str(out),
            str(baseline or ""),
            str(repeats),
            str(warmup),
            str(NEIGHBOURS),
            str(SCENES),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    (wall, cpu), *baseline_times, gap = json.loads(child.stdout)
    median, p99 = _stats(wall)
    hlo_median, hlo_p99 = _stablehlo_latency(out, repeats, warmup)
    onnx = {}
    for batch in (1, 20):
        median_b, p99_b = _onnx_latency(out, repeats, warmup, batch)
        onnx[f"onnx_batch{batch}_median_ms"] = median_b
        onnx[f"onnx_batch{batch}_p99_ms"] = p99_b
    network = policy.config.network
    compared = {}
    if baseline_times:
        ((base_wall, base_cpu),) = baseline_times
        base_median, base_p99 = _stats(base_wall)
        compared = {
            "baseline": str(baseline),
            "baseline_median_ms": base_median,
            "baseline_p99_ms": base_p99,
            "baseline_cpu_median_ms": _stats(base_cpu)[0],
            "speedup": round(base_median / median, 2),
            # The largest difference of (v, omega) between the two, m/s or rad/s.
            "baseline_max_command_gap": gap,
        }
    return {
        "network": name,
        "gru_hidden": network.gru_hidden,
        "actor_hidden": list(network.actor_hidden),
        "actor_params": int(json.loads((out / "policy.json").read_text())["params"]["count"]),
        "all_params": param_count(policy.params),
        "neighbours_sensed_of": NEIGHBOURS,
        "median_ms": median,
        "p99_ms": p99,
        "target_ms": TARGET_MS[name],
        # CPU time of the calling thread: the wall time less preemption by other work.
        "cpu_median_ms": _stats(cpu)[0],
        "stablehlo_batch20_median_ms": hlo_median,
        "stablehlo_batch20_p99_ms": hlo_p99,
        **onnx,
        **compared,
        "repeats": repeats,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="300 timed calls, not 2,000")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per measurement")
    parser.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="another rvojax_runtime.py to time in turn with this one, on the same calls",
    )
    args = parser.parse_args()
    if args.baseline is not None and not args.baseline.is_file():
        parser.error(f"--baseline {args.baseline}: not a file")
    repeats = args.repeats or (300 if args.quick else 2000)
    warmup = max(50, repeats // 10)

    from rvojax.policy import load_policy

    sizes = {"shipped": load_policy("default"), "paper": _paper_sized_policy()}
    with tempfile.TemporaryDirectory() as tmp:
        for name, policy in sizes.items():
            baseline = args.baseline and args.baseline.resolve()
            result = measure(name, policy, Path(tmp), repeats, warmup, baseline)
            print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
