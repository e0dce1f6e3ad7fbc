"""Worker processes: results in job order, and no worker outlives a killed parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

TASKS = """
import os, time

def echo(value, bar):
    bar.update()
    return [value, os.getpid()]

def stall(pid_file, bar):
    with open(pid_file, "w") as f:
        f.write(str(os.getpid()))
    time.sleep(300)
    return []
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped by its dead parent's reaper) counts as gone.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _run(tmp_path, body: str) -> subprocess.Popen:
    (tmp_path / "tasks.py").write_text(TASKS)
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(body))
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    return subprocess.Popen([sys.executable, str(script)], env=env, stdout=subprocess.PIPE)


def test_results_come_back_in_job_order(tmp_path):
    proc = _run(
        tmp_path,
        """
        if __name__ == "__main__":
            import os
            from rvojax.evaluation.workers import run_in_workers
            import tasks
            class Bar:
                n = 0
                def update(self):
                    Bar.n += 1
            out = run_in_workers(tasks.echo, [("a",), ("b",)], None, Bar())
            print(out[0], out[2], Bar.n, out[1] != os.getpid())
        """,
    )
    stdout, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0
    assert stdout.decode().split() == ["a", "b", "2", "True"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_exit_when_the_parent_is_killed(tmp_path):
    pid_file = tmp_path / "worker.pid"
    proc = _run(
        tmp_path,
        f"""
        if __name__ == "__main__":
            from rvojax.evaluation.workers import run_in_workers
            import tasks
            class Bar:
                def update(self):
                    pass
            run_in_workers(tasks.stall, [({str(pid_file)!r},)], None, Bar())
        """,
    )
    deadline = time.monotonic() + 240
    while not (pid_file.exists() and pid_file.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, "the worker never started"
        time.sleep(0.2)
    worker = int(pid_file.read_text())
    assert _alive(worker)
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=60)
    deadline = time.monotonic() + 30
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = _alive(worker)
    if alive:
        os.kill(worker, signal.SIGKILL)
    assert not alive, "the worker outlived its killed parent"
