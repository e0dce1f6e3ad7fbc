"""Where a run stands: the one record saved with every training checkpoint and read back,
as a unit, on resume.

The run is the sequence :attr:`rvojax.config.TrainConfig.legs`; a record says which leg
runs next and how far into it, so a resumed run starts exactly where the checkpoint was
taken. The JSON layout is the training checkpoints' ``record`` (with the config).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from rvojax.config import TrainConfig
from rvojax.serialization import to_dict


@dataclasses.dataclass
class RunProgress:
    """The progress of a run after ``iteration`` PPO iterations.

    Attributes:
      leg: index into ``config.legs`` of the leg that runs next (``len(legs)``: done).
      leg_iteration: iterations of that leg already run, counted from the leg's own start
        (:attr:`rvojax.config.Leg.start`); 0 at a leg boundary.
      iteration: PPO iterations of the whole run so far, every candidate counted.
      candidate_scores: validation scores of the candidates that finished the selection
        stages, in candidate order.
      best_score: the best validation score so far (-inf before the first validation).
      wall_s: wall time of the run so far (s), over every session of it.
    """

    leg: int = 0
    leg_iteration: int = 0
    iteration: int = 0
    candidate_scores: list[float] = dataclasses.field(default_factory=list)
    best_score: float = -math.inf
    wall_s: float = 0.0

    @property
    def at_leg_boundary(self) -> bool:
        """Whether the next iteration is the first of leg ``leg``."""
        return self.leg_iteration == 0

    @property
    def best(self) -> float | None:
        """``best_score``, None before the first validation."""
        return self.best_score if self.best_score > -math.inf else None

    def advance(self, leg_index: int, leg_iteration: int, leg_done: bool) -> None:
        """Count one iteration, the ``leg_iteration``-th of leg ``leg_index``."""
        self.iteration += 1
        if leg_done:
            self.leg, self.leg_iteration = leg_index + 1, 0
        else:
            self.leg, self.leg_iteration = leg_index, leg_iteration

    def to_record(self, config: TrainConfig) -> dict[str, Any]:
        """The checkpoint record: ``config`` and this progress, as plain JSON values."""
        return {
            "config": to_dict(config),
            "leg": self.leg,
            "leg_iteration": self.leg_iteration,
            "candidate_scores": self.candidate_scores,
            "iteration": self.iteration,
            "wall_s": self.wall_s,
            "best_score": self.best,
        }

    @classmethod
    def from_record(cls, record: dict[str, Any]) -> RunProgress:
        """The progress in a checkpoint record (KeyError/TypeError if it lacks a field).

        Records written before candidate selection existed count stages, which were then
        the legs (``stage``, ``stage_iteration``)."""
        best = record["best_score"]
        return cls(
            leg=int(record["leg"] if "leg" in record else record["stage"]),
            leg_iteration=int(
                record["leg_iteration"] if "leg_iteration" in record else record["stage_iteration"]
            ),
            iteration=int(record["iteration"]),
            candidate_scores=[float(s) for s in record.get("candidate_scores", [])],
            best_score=-math.inf if best is None else float(best),
            wall_s=float(record["wall_s"]),
        )
