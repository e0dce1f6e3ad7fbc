"""Evaluate navigation policies on the paper's protocol: ``python eval.py --help``
(thin front over rvojax.evaluate)."""

from rvojax.evaluate import main

if __name__ == "__main__":
    raise SystemExit(main())
