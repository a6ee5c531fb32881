"""What the tests share, in one place: the flags of a small or an exact run, a run to its
end in either runtime, a run's outputs read back, the processes a test starts (found,
waited for, and cleaned up by PID), hand-made messages and the numerical references.
Test modules import their helpers from here, never from one another.

Heavy imports (the runtimes, Rerun, pyarrow, Zenoh) are made where a helper needs them,
so that a module or a child process importing this one starts quickly."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from experiments import netns

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable

# ---------------------------------------------------------------- the flags of a run

# SMALL: a small swarm, quick closed-loop runs; EXACT: bit-for-bit runs. Defined once, in
# the lab the benchmarks share, and handed on from here.
SMALL, EXACT = netns.SMALL, netns.EXACT


scenario_of = netns.scenario_of  # the scenario of launch.py's flags, loaded as launch.py loads it


def overrides(*flags) -> dict:
    """{dotted field: value} of launch.py's scenario flags, e.g. overrides("--duration", "2",
    *SMALL) for scenario.load."""
    from formation_mpc.run import build_parser
    from runtime import cli
    return cli.overrides(build_parser().parse_args([str(x) for x in flags]))


# ---------------------------------------------------------------- runs to their end


def launch(*args, **kw) -> subprocess.Popen:
    """launch.py with these arguments, from ROOT, its output piped."""
    return subprocess.Popen([PYTHON, str(ROOT / "launch.py"), *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def run_to_end(*args, timeout=120) -> tuple[int, str, str]:
    """launch.py to its end (killed after `timeout` s): (status, stdout, stderr)."""
    p = launch(*args)
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    return p.returncode, out, err


def launch_main(*args) -> tuple[int, str]:
    """launch.py's main in this process, no interpreter to start, for what runs in simulated
    time or never starts (--inprocess, --replay, a refusal): (exit status, stderr)."""
    import io

    import launch as launch_py
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = launch_py.main([str(a) for a in args])
        except SystemExit as e:  # the parser's refusals
            code = e.code or 0
    return code, err.getvalue()


def distributed(tmp_path: Path, name: str, *args, timeout=120) -> str:
    """A distributed run of launch.py into tmp_path/name (no recording), which must end with
    status 0: its metrics.csv."""
    code, _, err = run_to_end(*args, "--quiet", "--no-record", "--out", tmp_path / name, timeout=timeout)
    assert code == 0, err
    return (tmp_path / name / "metrics.csv").read_text()


def inprocess(tmp_path: Path, name: str, *args) -> str:
    """The deterministic in-process run of launch.py's flags (netns.inprocess: in this
    process, no figures) into tmp_path/name: its metrics.csv; summary.json is beside it."""
    netns.inprocess(tmp_path / name, *args)
    return (tmp_path / name / "metrics.csv").read_text()


# ---------------------------------------------------------------- a run's outputs


def summary(run_dir: Path) -> dict:
    """A run folder's summary.json."""
    return json.loads((Path(run_dir) / "summary.json").read_text())


def metrics(run_dir: Path) -> dict:
    """A run folder's metrics.csv as one float array per column name."""
    from viz.plots import load_metrics
    return load_metrics(Path(run_dir) / "metrics.csv")


ticks_written = netns.ticks_written  # the rows of metrics.csv so far (0 before it exists)


def temporal(path: Path) -> dict[str, list]:
    """A Rerun recording's entity path -> the non-static chunks logged to it."""
    from rerun.chunk import RrdReader
    out = defaultdict(list)
    for ch in RrdReader(path).stream().to_chunks():
        if not ch.is_static:
            out[ch.entity_path].append(ch)
    return out


def index_values(chunks, timeline: str) -> list[int]:
    """The sorted values of one timeline over chunks (durations in integer nanoseconds)."""
    import pyarrow as pa
    return sorted(v for ch in chunks for v in ch.to_record_batch().column(timeline).cast(pa.int64()).to_pylist())


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG file, which must be one."""
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


# ---------------------------------------------------------------- processes, cleaned up by PID


def pid_alive(pid: int) -> bool:
    """True for a running process (a zombie counts as gone: it has exited)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def wait_for(predicate, timeout: float, step: float = 0.05) -> bool:
    """Whether `predicate()` came true within `timeout` s (polled every `step` s)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def read_pids(out_dir: Path, timeout: float = 60.0) -> dict:
    """The launcher's processes.json pids, once it has written them."""
    path = Path(out_dir) / "processes.json"
    assert wait_for(path.exists, timeout), "the launcher wrote no processes.json"
    return json.loads(path.read_text())["pids"]


def kill_all(pids) -> None:
    """Last-resort cleanup so that no test leaves a process behind."""
    for pid in pids:
        if pid_alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def all_gone(pids: dict, timeout: float = 5.0) -> bool:
    """Whether every process of {role: pid} has ended within `timeout` s."""
    return wait_for(lambda: not any(pid_alive(pid) for pid in pids.values()), timeout)


@contextlib.contextmanager
def running(out, *args, min_ticks=5, **popen):
    """A launched run that has completed `min_ticks`; yields (process, pids); every process
    it started is gone afterwards, whatever the test did."""
    p = launch(*args, "--quiet", "--out", out, **popen)
    pids = {}
    try:
        pids = read_pids(out)
        if min_ticks:
            assert wait_for(lambda: ticks_written(out) >= min_ticks, 60), "no tick was completed"
        yield p, pids
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
        kill_all(pids.values())


def make_credentials(tmp_path: Path, run_id: str, *args) -> Path:
    """Credentials for every role of a run, by launch.py --make-credentials (in this
    process); their folder."""
    folder = tmp_path / f"credentials-{run_id}"
    code, err = launch_main(*args, "--run-id", run_id, "--make-credentials", folder)
    assert code == 0, err
    return folder


def start_roles(roles, run_id: str, args, out: Path, credentials: Path | None) -> tuple[list, list[str]]:
    """Start roles by hand (launch.py --role), each listening on its own loopback port and
    connecting to those started before it; with `credentials` (a --make-credentials
    folder) authenticated, else --insecure. Returns (processes, endpoints)."""
    from runtime.credentials import credentials_file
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


# ---------------------------------------------------------------- hand-made messages, numerical references


def best(robot, tick, generation, seq, final=False):
    """A Best of the paper's horizon (18 inputs, 0.01 x generation each: bests differ by round)."""
    from broker_free_sim.messages import Best
    return Best(robot, tick, generation, np.zeros(3), np.full(18, 0.01 * generation), 0.0, final, seq)


def hand_rollout(pose, plan, dt):
    """eq. 4 step by step, the way the paper writes it."""
    h = len(plan) // 2
    x, y, th = pose
    states = [(x, y, th)]
    for k in range(h):
        v, w = plan[k], plan[h + k]
        x, y, th = x + dt * math.cos(th) * v, y + dt * math.sin(th) * v, th + dt * w
        states.append((x, y, th))
    return np.array(states)


def central_difference(f, x: np.ndarray, h: float) -> np.ndarray:
    """The gradient of the scalar f at x by central differences of step h, one coordinate
    at a time (the reference an analytic gradient is checked against)."""
    grad = np.empty_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        grad[i] = (f(x + e) - f(x - e)) / (2 * h)
    return grad
