"""The spread of a training recipe over seeds it was never tuned on.

Trains the preset once per seed (``python train.py --preset P --seed S`` into
``OUT/seed-S``; a run already there is resumed, a finished one is kept), evaluates each
run's kept policy (its best by validation, or its final one where the preset keeps that)
on the paper's protocol (circle and random, 6/10/14/16/20 robots, 100
episodes, physical and authors' conditions) and prints one table: success per seed, the
median over seeds, and the paper's RL-RVO row, with a mark on every figure below the
paper's. Also writes ``OUT/spread.json``; each run's evaluation is kept in
``OUT/seed-S/spread_eval.json`` (a rerun only evaluates what is new).

``--then P2[,P3...]`` adds fine-tunes per seed, each from the phase before: ``python
train.py --preset P2 --seed S --init-policy OUT/seed-S`` into ``OUT/seed-S-P2``, then P3
from that into ``OUT/seed-S-P2-P3``, each evaluated the same way, so a recipe of several
phases (e.g. ``default``, then ``scenes``, then ``refined``) gets the spread of every
phase over the same seeds.

With candidate selection (the default preset), seed S trains the candidates S, S+1, S+2,
so seeds 3 apart or more never share a learner. The default's own seed (0, with 1 and 2)
is what the recipe was tuned on: leave it out.

``--set FIELD=VALUE`` (as ``train.py``'s, repeatable) changes every phase's config, so a
variant of the recipe gets its spread from the same seeds, e.g. ``--set
env.observation_judges_velocity=true``. A run already in a seed's directory must have
been trained with the config asked for: a kept run of another config is an error, not a
row of the table.

    python benchmarks/recipe_spread.py --seeds 100,200,300 --out runs/spread
    python benchmarks/recipe_spread.py --seeds 100 --skip-training    # evaluate only
    python benchmarks/recipe_spread.py --seeds 100,200,300 --out runs/spread --then scenes,refined
    python benchmarks/recipe_spread.py --seeds 100,200,300 --out runs/spread-velocity \
        --set env.observation_judges_velocity=true
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROBOTS = (6, 10, 14, 16, 20)
SCENARIOS = ("circle", "random")
CONDITIONS = ("physical", "authors")


def phase_config(
    preset_name: str, seed: int, init_policy: str | None, overrides: list[tuple[str, str]]
):
    """The config of one phase: the preset at ``seed``, fine-tuning ``init_policy`` if
    given, with the ``--set`` overrides."""
    from rvojax.config import preset
    from rvojax.training.cli import apply_overrides

    init = {} if init_policy is None else {"init_policy": init_policy}
    return apply_overrides(preset(preset_name, seed=seed, **init), overrides)


def train_seed(
    preset_name: str,
    seed: int,
    run_dir: Path,
    init_policy: str | None = None,
    overrides: list[tuple[str, str]] = (),
) -> dict:
    """Train (or resume, or keep) the run of ``seed``, from ``init_policy`` if given (a
    fine-tune), with the ``--set`` overrides; its wall time and iterations."""
    from rvojax.training import train
    from rvojax.training.run_dir import RunDirectory, stored_config

    config = phase_config(preset_name, seed, init_policy, list(overrides))
    if (run_dir / "final" / "policy.npz").is_file() and not _stopped_early(run_dir):
        if stored_config(run_dir) != config:
            raise SystemExit(
                f"{run_dir} holds a run of another config than --preset {preset_name} "
                f"--seed {seed} with these --set values: give another --out"
            )
        return {"seed": seed, "trained": "kept"}
    start = time.perf_counter()
    resume = run_dir.is_dir() and bool(RunDirectory(run_dir).checkpoint_steps())
    result = train(config, run_dir, resume=resume, progress=False)
    return {
        "seed": seed,
        "trained": "resumed" if resume else "new",
        "iterations": result.iterations,
        "best_score": result.best_score,
        "session_s": time.perf_counter() - start,
    }


def _has_policy(run_dir: Path) -> bool:
    return (run_dir / "config.json").is_file() and (kept_policy(run_dir) / "policy.npz").is_file()


def _stopped_early(run_dir: Path) -> bool:
    from rvojax.policy import read_policy

    return bool(read_policy(run_dir / "final")[2].get("stopped_early", False))


def evaluate_run(run_dir: Path, episodes: int, workers: int) -> dict:
    """``{conditions: {scenario: {robots: success}}}`` of the run's kept policy, read
    from ``spread_eval.json`` when it was evaluated before at these episodes and this
    very policy file."""
    import hashlib

    policy_hash = hashlib.sha256((kept_policy(run_dir) / "policy.npz").read_bytes()).hexdigest()
    cache = run_dir / "spread_eval.json"
    if cache.is_file():
        stored = json.loads(cache.read_text())
        if stored["episodes"] == episodes and stored["policy_sha256"] == policy_hash:
            return {
                c: {s: {int(n): v for n, v in t.items()} for s, t in by_scenario.items()}
                for c, by_scenario in stored["success"].items()
            }
    table = _evaluate_kept(run_dir, episodes, workers)
    record = {"episodes": episodes, "policy_sha256": policy_hash, "success": table}
    cache.write_text(json.dumps(record, indent=2))
    return table


def kept_policy(run_dir: Path) -> Path:
    from rvojax.training.run_dir import RunDirectory

    return RunDirectory(run_dir).kept_policy()


def _evaluate_kept(run_dir: Path, episodes: int, workers: int) -> dict:
    from rvojax.evaluation import evaluate

    results = evaluate(
        [str(kept_policy(run_dir))],
        scenarios=SCENARIOS,
        robots=ROBOTS,
        episodes=episodes,
        workers=workers,
        conditions=CONDITIONS,
    )
    table: dict = {c: {s: {} for s in SCENARIOS} for c in CONDITIONS}
    for r in results:
        table[r.conditions][r.scenario][r.robots] = r.success_rate
    return table


def spread_table(per_seed: dict[str, dict]) -> str:
    """Markdown: a row per seed and conditions, the median, the paper's row; ``*`` marks
    a success below the paper's."""
    from rvojax.evaluation import PAPER_RESULTS

    paper = PAPER_RESULTS["RL-RVO"]
    header = " | ".join(f"{s} {n}" for s in SCENARIOS for n in ROBOTS)
    rows = [
        f"| seed | conditions | {header} |",
        "|---|---|" + "---|" * len(SCENARIOS) * len(ROBOTS),
    ]

    def cells(values: dict) -> str:
        out = []
        for s in SCENARIOS:
            for n in ROBOTS:
                v = values[s][n]
                out.append(f"{v:.2f}{'*' if v < paper[s][n][0] else ''}")
        return " | ".join(out)

    for conditions in CONDITIONS:
        for seed, table in per_seed.items():
            rows.append(f"| {seed} | {conditions} | {cells(table[conditions])} |")
        median = {
            s: {
                n: statistics.median(t[conditions][s][n] for t in per_seed.values()) for n in ROBOTS
            }
            for s in SCENARIOS
        }
        rows.append(f"| median | {conditions} | {cells(median)} |")
    paper_row = " | ".join(f"{paper[s][n][0]:.2f}" for s in SCENARIOS for n in ROBOTS)
    rows.append(f"| paper RL-RVO | authors' | {paper_row} |")
    return "\n".join(rows)


def phases(first: str, then: list[str]) -> list[tuple[str, str, str]]:
    """``(label, preset, run-directory suffix)`` per phase: ``first`` trained from
    scratch, each of ``then`` fine-tuned from the phase before, e.g. ("default ->
    scenes", "scenes", "-scenes"). Labels name the whole chain, so they are unique."""
    out = [(first, first, "")]
    for name in then:
        label, _, suffix = out[-1]
        out.append((f"{label} -> {name}", name, f"{suffix}-{name}"))
    return out


def _preset_list(text: str) -> list[str]:
    """``--then``'s value: comma-separated preset names, each a registered preset."""
    from rvojax.config import PRESETS

    names = [name for name in text.split(",") if name]
    for name in names:
        if name not in PRESETS:
            raise argparse.ArgumentTypeError(
                f"unknown preset {name!r}; choose from {sorted(PRESETS)}"
            )
    return names


def main() -> None:
    from rvojax.config import PRESETS
    from rvojax.training.cli import add_overrides_argument, parse_overrides

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    presets = sorted(PRESETS)
    parser.add_argument("--preset", default="default", choices=presets, help="training preset")
    parser.add_argument("--seeds", default="100,200,300", help="comma list of seeds")
    parser.add_argument("--out", default="runs/spread", help="parent of the seeds' run dirs")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per setting")
    parser.add_argument("--workers", type=int, default=2, help="evaluation processes")
    parser.add_argument("--skip-training", action="store_true", help="evaluate existing runs")
    add_overrides_argument(
        parser, "override a config field of every phase, as train.py's --set (repeatable)"
    )
    parser.add_argument(
        "--then",
        metavar="PRESET[,PRESET...]",
        type=_preset_list,
        default=[],
        help="also fine-tune each seed's kept policy with these presets in turn (same "
        "seed, each from the one before) and evaluate each: a multi-phase recipe's spread",
    )
    args = parser.parse_args()
    overrides = parse_overrides(args.overrides)
    seeds = [int(s) for s in args.seeds.split(",")]
    out = Path(args.out)
    recipe = phases(args.preset, args.then)
    tables: dict[str, dict[str, dict]] = {label: {} for label, _, _ in recipe}
    training = []
    for seed in seeds:
        previous: Path | None = None  # the run the phase fine-tunes
        for label, name, suffix in recipe:
            run_dir = out / f"seed-{seed}{suffix}"
            if not args.skip_training and (previous is None or _has_policy(previous)):
                init = None if previous is None else str(previous)
                trained = train_seed(name, seed, run_dir, init, overrides)
                training.append({"phase": label, **trained})
                print(json.dumps(training[-1]), flush=True)
            previous = run_dir
            if not _has_policy(run_dir):
                print(f"{run_dir}: no kept policy, skipped", file=sys.stderr)
                continue
            table = evaluate_run(run_dir, args.episodes, args.workers)
            tables[label][str(seed)] = table
            print(json.dumps({"phase": label, "seed": seed, "success": table}), flush=True)
    if not any(tables.values()):
        raise SystemExit("no run to evaluate")
    text = "\n\n".join(f"{label}:\n{spread_table(t)}" for label, t in tables.items() if t)
    print(text)
    record = {
        "preset": args.preset,
        "then": args.then,
        "set": args.overrides,
        "episodes": args.episodes,
        "training": training,
        "success": tables,
        "table": text,
    }
    (out / "spread.json").write_text(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
