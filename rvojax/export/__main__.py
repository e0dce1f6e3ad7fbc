"""``python -m rvojax.export POLICY OUT_DIR``: see :mod:`rvojax.export.cli`."""

from rvojax.export.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
