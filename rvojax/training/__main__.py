"""``python -m rvojax.training``: the ``train.py`` command line."""

from rvojax.training.cli import main

raise SystemExit(main())
