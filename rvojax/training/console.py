"""What a training session shows while it runs: messages, the progress bar, the clock."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


class Clock:
    """The run's wall time (s), carried over from earlier sessions of it."""

    def __init__(self, elapsed_before: float = 0.0) -> None:
        self.start = time.perf_counter() - elapsed_before

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def stamp(self) -> float:
        """The elapsed time as logged (ms resolution)."""
        return round(self.elapsed(), 3)

    def past(self, minutes: float | None) -> bool:
        """Whether the run has used more than ``minutes`` (never if None)."""
        return minutes is not None and self.elapsed() > 60.0 * minutes


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


class Console:
    """Messages to ``log`` and an optional tqdm bar over the run's ``total`` iterations.

    :meth:`log` is for lines that frame the work (stage starts, limits); :meth:`say` for
    lines between iterations, written above the bar when there is one."""

    def __init__(self, log: Callable[[str], None], total: int, done: int, bar: bool = True) -> None:
        self._log = log
        self.bar = None
        if bar:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=done, unit="it", dynamic_ncols=True)

    def log(self, message: str) -> None:
        self._log(message)

    def say(self, message: str) -> None:
        (self.bar.write if self.bar is not None else self._log)(message)

    def iteration(self, entry: dict[str, Any], candidate: int | None, best: float | None) -> None:
        """Advance the bar by one iteration with ``entry``'s numbers (``candidate``
        shown when the run selects)."""
        if self.bar is None:
            return
        self.bar.update(1)
        self.bar.set_postfix(
            stage=entry["stage"] + 1,
            **({"cand": candidate + 1} if candidate is not None else {}),
            succ=_fmt(entry["success_rate"]),
            coll=_fmt(entry["collision_rate"]),
            rew=f"{entry['mean_reward']:.3f}",
            sps=f"{entry['robot_steps_per_s']:.0f}",
            best=_fmt(best),
        )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
