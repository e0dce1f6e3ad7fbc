"""Fork a run at its candidate selection, with other stages after it, and train the fork.

``rvojax.training.fork.fork_at_selection``: the new run directory ``OUT`` stands exactly
where ``RUN`` stood when it chose, under ``RUN``'s config with the ``--set`` overrides
(only the stages after the selection may change); resumed, the chosen learner trains
the new stages exactly as a fresh run of the changed config would. So a stage-3 variant
of a recipe gets the seed spread of whole runs at the cost of its stage 3, and
``recipe_spread.py --skip-training --set ...`` evaluates the forks as that recipe's
runs. Unlike ``stage_probe.py`` (a restart from the learner's parameters with fresh
Adam moments and environments) nothing is approximated.

    python benchmarks/stage_fork.py --run runs/spread/seed-100 --out runs/s3-9m/seed-100 \
        --set stages.2.random_size=9.0 --train
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    from rvojax.policy import CheckpointError
    from rvojax.training import main as train_main
    from rvojax.training.cli import add_overrides_argument, apply_overrides, parse_overrides
    from rvojax.training.fork import fork_at_selection
    from rvojax.training.run_dir import stored_config
    from rvojax.validation import ConfigError

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a run past its selection")
    parser.add_argument("--out", type=Path, required=True, help="the fork's (new) directory")
    parser.add_argument("--train", action="store_true", help="resume the fork at once")
    add_overrides_argument(parser, "override a field of a stage after the selection")
    args = parser.parse_args()
    try:
        config = apply_overrides(stored_config(args.run), parse_overrides(args.overrides))
        progress = fork_at_selection(args.run, args.out, config)
    except (ConfigError, CheckpointError) as error:
        raise SystemExit(f"error: {error}") from None
    later = config.stages[config.selection.stages :]
    print(
        f"{args.out}: {args.run} at its selection (iteration {progress.iteration}, scores "
        + ", ".join(f"{s:.3f}" for s in progress.candidate_scores)
        + "); then "
        + "; ".join(stage.describe() for stage in later)
    )
    if args.train:
        raise SystemExit(train_main(["--resume", str(args.out), "--no-progress"]))


if __name__ == "__main__":
    main()
