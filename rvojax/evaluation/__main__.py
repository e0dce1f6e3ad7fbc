"""``python -m rvojax.evaluation``: the same command line as ``python eval.py``."""

from rvojax.evaluation.cli import main

# The guard matters: spawned worker processes import this module as ``__mp_main__``.
if __name__ == "__main__":
    raise SystemExit(main())
