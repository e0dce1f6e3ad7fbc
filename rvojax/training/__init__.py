"""The training driver: curriculum, candidate selection, validation, checkpoints, resume,
logging and the ``train.py`` command line, as small parts.

``python train.py`` (or ``python -m rvojax.training``) runs the ``default`` preset into
``runs/default``. A run is the sequence of legs :attr:`rvojax.config.TrainConfig.legs`
(curriculum stages, each trained by one candidate learner); :func:`train` walks them.
A run directory holds::

    config.json          the full TrainConfig
    metrics.jsonl        one JSON object per iteration, plus validation records
    checkpoints/<it>/    orbax: the whole training state (resume is bit-exact)
    checkpoints-damaged/ checkpoints that did not read back on resume, kept aside
    candidates/<c>/      with candidate selection: each candidate's learner (and, chosen
                         inside a stage, its environments) at the selection, the chosen
                         one continued from here
    best/policy.npz      the policy with the best validation score so far (none when
                         validation.keep is "final": the run hands over final/)
    final/policy.npz     the policy at the end of the run (or where it stopped)

The parts, each usable and testable on its own:

- :mod:`~rvojax.training.progress`: :class:`RunProgress`, where a run stands (leg,
  iteration within it, scores, best), saved with each checkpoint and resumed as a unit;
- :mod:`~rvojax.training.legs`: one leg (its compiled iteration, its start, its
  iterations) and the :class:`Session` of collaborators the legs share;
- :mod:`~rvojax.training.validation`: :func:`make_validator`, :func:`validation_score`;
- :mod:`~rvojax.training.checkpoints`: orbax training checkpoints, with the fallback past
  damaged ones;
- :mod:`~rvojax.training.metrics_log`: ``metrics.jsonl`` (and TensorBoard);
- :mod:`~rvojax.training.selection`: candidate selection over single runs;
- :mod:`~rvojax.training.grid` and :mod:`~rvojax.training.sweep`: many learners (seeds x
  settings) in one compiled program per stage, :func:`train_sweep`;
- :mod:`~rvojax.training.run_dir`: the directory's files, its lock, and whether it is
  fresh, resumable or restartable;
- :mod:`~rvojax.training.console`: messages, the progress bar, the clock;
- :mod:`~rvojax.training.driver`: :func:`train`;
- :mod:`~rvojax.training.cli`: the command line (:func:`main`, :func:`build_parser`).
"""

from rvojax.training.cli import build_parser, main
from rvojax.training.driver import TrainResult, train
from rvojax.training.grid import SweepGrid, point_config
from rvojax.training.legs import TrainingDiverged
from rvojax.training.progress import RunProgress
from rvojax.training.run_dir import RunWriteError
from rvojax.training.sweep import SweepResult, train_sweep
from rvojax.training.validation import make_validator, validation_score

__all__ = [
    "RunProgress",
    "RunWriteError",
    "SweepGrid",
    "SweepResult",
    "TrainResult",
    "TrainingDiverged",
    "build_parser",
    "main",
    "make_validator",
    "point_config",
    "train",
    "train_sweep",
    "validation_score",
]
