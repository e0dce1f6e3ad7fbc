"""Train the RL-RVO policy: ``python train.py --help`` (thin front over rvojax.training)."""

from rvojax.training.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
