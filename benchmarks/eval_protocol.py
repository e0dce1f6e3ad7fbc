"""Wall time of the paper's full evaluation protocol, one policy at a time.

Runs ``python eval.py --policy P`` (circle and random x 6/10/14/16/20 robots x 100
episodes, step limit 300, figures included) in a fresh process with the persistent
compilation cache off, so compilation is counted, and prints one JSON object per policy:
wall seconds, the per-robot action cost and the mean success the run reported.

The paper-sized network (676k parameters, docs/method.md section 5) is timed with freshly
initialised weights: an untrained policy rarely finishes an episode, so nearly every
episode runs the full 300 steps, an upper bound on the time of a trained one.

    python benchmarks/eval_protocol.py                   # default, paper-size, orca, nh-orca
    python benchmarks/eval_protocol.py --policies orca --episodes 20
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parent.parent


def paper_size_policy(directory: Path) -> Path:
    from rvojax.config import default_config
    from rvojax.networks import NetworkConfig, init_params
    from rvojax.policy import save_policy

    config = default_config(name="paper-size-untrained", network=NetworkConfig.paper())
    params = init_params(config.network, jax.random.key(0), config.kappa)
    return save_policy(directory / "paper-size", params, config).parent


def run(policy: str, label: str, episodes: int, out: Path) -> dict:
    command = [
        sys.executable,
        str(ROOT / "eval.py"),
        "--policy",
        policy,
        "--episodes",
        str(episodes),
        "--out",
        str(out / label),
        "--no-cache",
        "--no-progress",
        "--json",
    ]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{label}: eval.py failed ({done.returncode}): {done.stderr[-2000:]}")
    results = json.loads(done.stdout)["results"]
    return {
        "policy": label,
        "settings": len(results),
        "episodes": episodes,
        "wall_s": round(wall, 1),
        "action_cost_ms_median": round(statistics.median(r["action_cost_ms"] for r in results), 4),
        "action_cost_ms_max": round(max(r["action_cost_ms"] for r in results), 4),
        "success_mean": round(statistics.mean(r["success_rate"] for r in results), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policies",
        default="default,paper-size,orca,nh-orca",
        help="comma-separated: eval.py policy names, plus paper-size (untrained paper network)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes per setting")
    args = parser.parse_args()
    print(json.dumps({"devices": str(jax.devices()), "jax": jax.__version__}), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for label in args.policies.split(","):
            policy = str(paper_size_policy(tmp)) if label == "paper-size" else label
            print(json.dumps(run(policy, label, args.episodes, tmp)), flush=True)


if __name__ == "__main__":
    main()
