"""Redraw the README's figures from a live episode of the shipped policy.

    python docs/figures/make_figures.py            # writes the PNGs next to this file
    python docs/figures/make_figures.py --gif      # also the whole episode as a GIF

The episode: the ``default`` policy in the 8-robot circle under the evaluation protocol,
episode key 0. ``cones.png`` is what robot 0 observes at step 30 (the neighbour block of
its observation and the cones behind it), ``episode_frame.png`` the team at that step.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
from PIL import Image

import rvojax
from rvojax import CircleScenario, NavigationEnv, figures, rendering

HERE = Path(__file__).resolve().parent
ROBOTS, EGO, STEP = 8, 0, 30


def _palette(path: Path) -> None:
    """Rewrite a PNG with a 256-colour palette: a third of the size, no visible change
    for these flat-coloured figures (keeps each under 200 KB)."""
    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="folder of the PNGs")
    parser.add_argument("--gif", action="store_true", help="also write episode.gif")
    args = parser.parse_args()
    policy = rvojax.load_policy("default")
    params = policy.evaluation_params()
    env = NavigationEnv(CircleScenario(num_robots=ROBOTS))
    trajectory, states = figures.record_episode(env, params, policy.controller, jax.random.key(0))
    state = figures.state_at(states, STEP)
    cones = figures.plot_cones(state, params, EGO, path=args.out / "cones.png", dpi=100)
    title = f"policy default, circle, {ROBOTS} robots"
    frame = rendering.plot_episode_frame(
        trajectory, STEP, args.out / "episode_frame.png", title=title, dpi=100
    )
    for path in (cones, frame):
        _palette(path)
    if args.gif:
        rendering.animate_episode(trajectory, args.out / "episode.gif", title=title)


if __name__ == "__main__":
    main()
