"""Probe a variant of the stage after the selection from a run's kept candidate learner.

A run with candidate selection keeps each candidate's learner at the selection in
``RUN/candidates/<c>/``. This writes candidate ``c``'s parameters as a policy
(``OUT/start/policy.npz``) and trains the stage that followed the selection once more
from them into ``OUT/probe``, with ``--set`` overrides on that one-stage config (its stage
is ``stages.0``), so a stage-3 variant is measured from the same learner without
training stages 1-2 again.

The learner goes on at the learning rate it had: its schedule position ``k`` (its own
iterations at the selection) is folded into a schedule of its own (the rate factor
``f = 1 - 0.9 k / T`` of :func:`rvojax.ppo.learning_rate_factor` times the stage's
``lr_scale``, annealed over ``f T`` iterations: exact while ``t < T``). What differs
from the run's own stage: fresh Adam moments, a moving average started at the learner's
parameters, environments drawn from the probe's seed (``seed + c``), and no candidate
selection.

    python benchmarks/stage_probe.py --run runs/dv-s300 --candidate 2 --out runs/probe-mixed \
        --set stages.0.random_fraction=0.3 --set stages.0.corridor_fraction=0.15 \
        --set stages.0.obstacle_fraction=0.15 --set stages.0.layout_pool=4096 \
        --set stages.0.authors_envs=4 --set ppo.collision_bootstrap=true \
        --set validation.scenario=circle,random
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def start_policy(run: Path, candidate: int, out: Path) -> tuple[object, int]:
    """Write candidate ``candidate``'s learner of ``run`` to ``out/policy.npz``; returns
    the run's config and the learner's iteration at the selection."""
    from rvojax.policy import save_policy
    from rvojax.training import selection
    from rvojax.training.cli import stored_config

    config = stored_config(run)
    if not selection.selecting(config):
        raise SystemExit(f"error: {run} selects no candidates (selection.candidates = 1)")
    if not 0 <= candidate < config.selection.candidates:
        raise SystemExit(
            f"error: --candidate must be 0-{config.selection.candidates - 1}, got {candidate}"
        )
    if config.selection.extra_iterations:
        raise SystemExit(f"error: {run} chose inside a stage (selection.extra_iterations)")
    # The driver's template for a kept learner: only its structure matters.
    template = selection.fresh_train_state(config, selection.learner_key(config, candidate))
    state = selection.restore_chosen(run / "candidates", template, candidate)
    save_policy(out, state.params, config, extra={"run": str(run), "candidate": candidate})
    return config, int(state.iteration)


def probe_config(config, policy: Path, candidate: int, iteration: int):
    """The one-stage config that trains the stage after the selection from ``policy``
    at the learner's rate (module docstring)."""
    from rvojax.config import SelectionConfig
    from rvojax.ppo import learning_rate_factor

    stage = config.stages[config.selection.stages]
    total = config.ppo.total_iterations
    scale = 1.0  # a stage on a schedule of its own, or past the anneal: nothing to fold
    if not stage.restart_schedule and iteration < total:
        scale = float(learning_rate_factor(config.ppo, iteration))
    left = round(total * scale)
    return dataclasses.replace(
        config,
        name=f"{config.name}-probe",
        seed=config.seed + candidate,
        init_policy=str(policy),
        stages=(dataclasses.replace(stage, lr_scale=stage.lr_scale * scale),),
        ppo=dataclasses.replace(config.ppo, total_iterations=left),
        selection=SelectionConfig(),
    )


def main() -> None:
    from rvojax.training import train
    from rvojax.training.cli import add_overrides_argument, apply_overrides, parse_overrides

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a run with kept candidates")
    parser.add_argument("--candidate", type=int, required=True, help="the learner (from 0)")
    parser.add_argument("--out", type=Path, required=True, help="directory for start/, probe/")
    add_overrides_argument(parser, "override a field of the one-stage probe config")
    args = parser.parse_args()
    config, iteration = start_policy(args.run, args.candidate, args.out / "start")
    probe = probe_config(config, args.out / "start", args.candidate, iteration)
    probe = apply_overrides(probe, parse_overrides(args.overrides))
    print(f"{args.run} candidate {args.candidate} at its iteration {iteration}: "
          f"{probe.stages[0].describe()}")  # fmt: skip
    train(probe, args.out / "probe", resume=(args.out / "probe" / "config.json").exists())


if __name__ == "__main__":
    main()
