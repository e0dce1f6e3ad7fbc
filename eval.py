"""Evaluate navigation policies on the paper's protocol: ``python eval.py --help``
(thin front over rvojax.evaluation; ``python -m rvojax.evaluation`` is the same)."""

from rvojax.evaluation import main

if __name__ == "__main__":
    raise SystemExit(main())
