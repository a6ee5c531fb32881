"""Helpers for tests that start processes: find them, wait for them, and clean up by PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from runtime.credentials import credentials_file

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


def make_credentials(tmp_path: Path, run_id: str, *args) -> Path:
    """Credentials for every role of a run, by launch.py --make-credentials; their folder."""
    folder = tmp_path / f"credentials-{run_id}"
    p = subprocess.run([PYTHON, str(ROOT / "launch.py"), *map(str, args), "--run-id", run_id,
                        "--make-credentials", str(folder)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return folder


def start_roles(roles, run_id: str, args, out: Path, credentials: Path | None) -> tuple[list, list[str]]:
    """Start roles by hand (launch.py --role), each listening on its own loopback port and
    connecting to those started before it; with `credentials` (a --make-credentials
    folder) authenticated, else --insecure. Returns (processes, endpoints)."""
    from runtime.launcher import free_ports
    scheme = "tcp" if credentials is None else "tls"
    eps = [f"{scheme}/127.0.0.1:{port}" for port in free_ports(len(roles))]
    procs = []
    for i, role in enumerate(roles):
        auth = ["--insecure"] if credentials is None else ["--credentials", credentials / credentials_file(role)]
        connect = ["--connect", *eps[:i]] if i else []
        procs.append(launch(*args, "--role", role, "--run-id", run_id, "--listen", eps[i], *connect, *auth,
                            "--quiet", "--no-record", "--out", out))
    return procs, eps


def finish(procs, timeout: float = 90.0) -> list[int]:
    """Wait for hand-started roles; kill whatever is left. Their exit statuses."""
    try:
        for p in procs:
            p.communicate(timeout=timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return [p.returncode for p in procs]


def peer_config(endpoints, credentials_file: Path | None = None, scenario=None, run_id: str | None = None):
    """A loopback Zenoh config for a test's own peer: plain TCP, or with a role's credentials
    (and, given the scenario, the run's access-control rules, as a real role has)."""
    from runtime.credentials import Credentials, access_control
    from runtime.transport import zenoh_config
    if credentials_file is None:
        return zenoh_config(None, endpoints)
    raw = json.loads(Path(credentials_file).read_text())
    creds = Credentials.load(credentials_file, raw["run_id"], raw["role"])
    access = access_control(run_id or raw["run_id"], scenario.neighbours) if scenario is not None else None
    return zenoh_config(None, endpoints, credentials=creds, access=access or {"enabled": False})
