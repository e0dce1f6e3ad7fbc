"""Train the RL-RVO policy: ``python train.py --help`` (thin front over rvojax.train)."""

from rvojax.train import main

if __name__ == "__main__":
    raise SystemExit(main())
