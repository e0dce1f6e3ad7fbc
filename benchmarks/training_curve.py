"""Success-versus-wall-time curve of a training run, from its ``metrics.jsonl``.

Prints a markdown table of every validation point (iteration, wall minutes, success per
robot number), the first wall time at which each target is met, and writes the figure.

    python benchmarks/training_curve.py runs/default --png docs/training_curve.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rvojax import rendering

# The paper's RL-RVO circle success (Table III) the default preset is measured against.
TARGETS = {10: 0.99, 20: 0.90}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="training run directory (holds metrics.jsonl)")
    parser.add_argument("--png", type=Path, default=None, help="write the figure here")
    args = parser.parse_args()
    log = args.run / "metrics.jsonl"
    if not log.is_file():
        parser.error(f"{log} does not exist")
    records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    curve = rendering.validation_curve(records)
    if not curve:
        parser.error(f"{log} holds no validation record")
    robots = rendering.validation_settings(curve)
    # With candidate selection, the seed of the learner each validation scored.
    selections = [r["selection"] for r in records if "selection" in r]
    seeds = selections[-1]["seeds"] if selections else None
    columns = ["iteration", "wall (min)"] + (["seed"] if seeds else [])
    columns += [f"success {n}" for n in robots]
    print("| " + " | ".join(columns) + " |")
    print("| " + " | ".join("---:" for _ in columns) + " |")
    for point in curve:
        cells = [f"{point['robots'].get(n, float('nan')):.2f}" for n in robots]
        if seeds:
            cells.insert(0, str(seeds[point["candidate"]]))
        print(f"| {point['iteration']} | {point['wall_s'] / 60:.1f} | " + " | ".join(cells) + " |")
    for selection in selections:
        scores = ", ".join(
            f"seed {seed} {score:.3f}"
            for seed, score in zip(selection["seeds"], selection["scores"], strict=True)
        )
        print(f"\nselection: {scores}; continued seed {selection['seeds'][selection['chosen']]}")
    for n, target in TARGETS.items():
        hit = next((p for p in curve if p["robots"].get(n, 0.0) >= target), None)
        when = f"{hit['wall_s'] / 60:.1f} min (iteration {hit['iteration']})" if hit else "never"
        print(f"\nfirst validation with success >= {target} at {n} robots: {when}")
    if args.png:
        print(f"\nfigure: {rendering.plot_training_curve(records, args.png, TARGETS)}")


if __name__ == "__main__":
    main()
