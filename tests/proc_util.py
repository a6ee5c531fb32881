"""Helpers for tests that start processes: find them, wait for them, and clean up by PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def launch(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([PYTHON, str(ROOT / "launch.py"), *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def pid_alive(pid: int) -> bool:
    """True for a running process (a zombie counts as gone: it has exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def wait_for(predicate, timeout: float, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def read_pids(out_dir: Path, timeout: float = 60.0) -> dict:
    path = out_dir / "processes.json"
    assert wait_for(path.exists, timeout), "the launcher wrote no processes.json"
    return json.loads(path.read_text())["pids"]


def kill_all(pids) -> None:
    """Last-resort cleanup so that no test leaves a process behind."""
    for pid in pids:
        if pid_alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def metrics(out_dir: Path) -> dict:
    """A run's metrics.csv as one float array per column name."""
    from viz.plots import load_metrics
    return load_metrics(Path(out_dir) / "metrics.csv")
