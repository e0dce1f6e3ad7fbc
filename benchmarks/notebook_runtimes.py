"""Wall time of every notebook run top to bottom, at its default size and at the small
size the tests use (``RVOJAX_NOTEBOOK_SMALL=1``).

Each notebook runs in a fresh Python process (no compiled program carried over from
another notebook, as a user opening it would find), its code cells executed in order
with matplotlib's off-screen backend, and reports the seconds from the first cell to
the end of the last. A notebook that fails prints its error and the run goes on.

    python benchmarks/notebook_runtimes.py                   # every notebook, both sizes
    python benchmarks/notebook_runtimes.py --sizes default   # only the default size
    python benchmarks/notebook_runtimes.py --only sweeps.ipynb

Prints one JSON object per notebook and size: ``{"notebook", "size", "seconds", "ok"}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
SMALL_SWITCH = "RVOJAX_NOTEBOOK_SMALL"

# The child process: the notebook's code cells in one namespace, as a kernel runs them.
WORKER = """
import json, sys, time
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
plt.show = lambda *a, **k: None
path = sys.argv[1]
cells = [c for c in json.load(open(path))["cells"] if c["cell_type"] == "code"]
namespace = {"__name__": "__notebook__"}
start = time.perf_counter()
for index, cell in enumerate(cells):
    source = "".join(cell["source"])
    exec(compile(source, f"{path}[cell {index}]", "exec"), namespace)
    plt.close("all")
print("SECONDS", time.perf_counter() - start)
"""


def run(path: Path, small: bool) -> dict:
    """One notebook in a fresh process: its wall time and whether every cell ran."""
    env = dict(os.environ)
    env.pop(SMALL_SWITCH, None)
    if small:
        env[SMALL_SWITCH] = "1"
    done = subprocess.run(
        [sys.executable, "-c", WORKER, str(path)],
        cwd=path.parent,
        env=env,
        capture_output=True,
        text=True,
    )
    seconds = [line.split()[1] for line in done.stdout.splitlines() if line.startswith("SECONDS")]
    record = {
        "notebook": path.name,
        "size": "small" if small else "default",
        "seconds": round(float(seconds[0]), 1) if seconds else None,
        "ok": done.returncode == 0,
    }
    if done.returncode:
        print(done.stderr[-3000:], file=sys.stderr)
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--sizes",
        default="default,small",
        help="comma-separated sizes to run: default (a user's run), small (the tests')",
    )
    parser.add_argument(
        "--only", default="", help="comma-separated notebook file names (default: all)"
    )
    args = parser.parse_args(argv)
    sizes = [s for s in args.sizes.split(",") if s]
    if not sizes or set(sizes) - {"default", "small"}:
        parser.error(f"--sizes must list default and/or small, got {args.sizes!r}")
    paths = sorted(NOTEBOOKS.glob("*.ipynb"))
    if args.only:
        wanted = set(args.only.split(","))
        unknown = wanted - {p.name for p in paths}
        if unknown:
            parser.error(f"--only names no notebook in notebooks/: {sorted(unknown)}")
        paths = [p for p in paths if p.name in wanted]
    machine = platform.processor() or platform.machine()
    print(json.dumps({"machine": machine, "cpus": os.cpu_count(), "date": time.strftime("%F")}))
    for path in paths:
        for size in sizes:
            print(json.dumps(run(path, small=size == "small")), flush=True)


if __name__ == "__main__":
    main()
