"""The distributed runtime's supervisor: spawn the plant, one agent per robot and the
logger as Zenoh peers on 127.0.0.1, watch them, and end them all on every path.

Each child listens on its own free loopback port and connects to the roles it links to
that were started before it (runtime/topology.py: the links follow the graph; no router).
The launcher opens no Zenoh session itself.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import secrets
import signal
import socket
import sys
import time
from multiprocessing.connection import wait
from pathlib import Path

from runtime import credentials, topology, trace
from runtime.groups import groups_of, role_of_robot
from runtime.cli import summary_table
from runtime.memory import own_share_mb, peak_rss_mb
from runtime.roles import load_run_kernels, role_options, run_role
from runtime.signals import Shutdown, install_signal_handlers
from runtime.transport import configure_zenoh_runtime


LOGGER_CLOSE_S = 300.0  # the recording's compaction's own bound (viz/recorder.py)


def free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def fork_server() -> mp.context.BaseContext:
    """The roles' start method: a fork server that has loaded their modules and kernels
    (runtime/preload.py) and forks each role from there, so a role starts in milliseconds
    and shares those pages with the others. Never a plain fork of this process: a child
    forked after a Zenoh session was opened hangs, and the fork server opens none.

    A forked role's parent is the fork server, which ends when this process does (its pipe
    from here closes): the role's parent-death signal follows (runtime/signals.py)."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["runtime.preload"])
    return ctx


def fork_server_pid() -> int | None:
    """The pid of this process's fork server (a child whose command line names it), if running."""
    me = os.getpid()
    try:
        tasks = os.listdir(f"/proc/{me}/task")
    except OSError:
        return None
    for tid in tasks:
        try:
            with open(f"/proc/{me}/task/{tid}/children") as f:
                children = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for pid in children:
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    if b"forkserver" in f.read():
                        return pid
            except OSError:
                pass
    return None


def describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        return f"killed by {signal.Signals(-code).name}"
    return f"exit status {code}"


class Launch:
    def __init__(self, scenario, out_dir: Path, quiet: bool = False, record: Path | None = None,
                 ready_timeout: float = 30.0, insecure: bool = False, bag: Path | None = None, trace: bool = True):
        """bag: the logger also writes a ROS 2 bag there (viz/bag.py); trace: the roles write
        the run's trace (runtime/trace.py), which --replay reruns."""
        self.scenario, self.out_dir, self.quiet, self.record = scenario, out_dir, quiet, record
        self.bag, self.trace = bag, trace
        self.groups = groups_of(scenario)  # the robots of each agent process
        self.threads = max(1, len(os.sched_getaffinity(0)) // len(self.groups))  # each agent process's share of the cores
        self.run_id = secrets.token_hex(4)
        self.ready_timeout = ready_timeout
        # fresh credentials for every role, kept in this process and handed over the spawn pipe
        if insecure:
            self.credentials = {}
        else:  # only the launcher loads cryptography (runtime/certificates.py): a role only reads its credentials
            from runtime.certificates import make  # noqa: PLC0415
            self.credentials = make(self.run_id, self.roles())
        self.scheme = "tcp" if insecure else "tls"
        self.procs: dict[str, mp.Process] = {}
        self.retired: list[mp.Process] = []  # killed on schedule: to reap, not failures
        self.endpoints: dict[str, str] = {}
        self.ctx = fork_server()
        self.plant_conn, self._plant_end = self.ctx.Pipe()
        self.logger_peak_mb: float | None = None  # the logger reports to no one: watched from here
        self.shares: dict[str, dict] = {}  # USS and PSS of the processes that report to no one, at the run's end

    def roles(self) -> list[str]:
        return credentials.roles(self.scenario.robots, logger=self.record is not None, groups=self.groups)

    def spawn(self, role: str, listen: str, connect: list[str]) -> None:
        opts = role_options(self.scenario, self.run_id, listen, connect, self.out_dir, self.quiet,
                            self.ready_timeout, self.record is not None, self.record, self.credentials.get(role),
                            os.getpid(), self.bag, self.trace, threads=self.threads)
        if role == "plant":
            opts["supervisor"] = self._plant_end
        p = self.ctx.Process(target=run_role, args=(role, opts), name=role)
        p.start()
        self.procs[role], self.endpoints[role] = p, listen

    def warm_up(self) -> None:
        """Compile what the run's kernels lack (once per version of their sources: numba
        keeps them on disk), in a child of the fork server rather than here, so that this
        process never loads numba; the roles then only load them from the cache."""
        p = self.ctx.Process(target=load_run_kernels, args=(self.scenario,), name="warm-up")
        p.start()
        p.join()
        if p.exitcode != 0:
            raise RuntimeError(f"loading the kernels failed ({describe_exit(p.exitcode)})")

    def start(self) -> None:
        roles = self.roles()
        endpoints = dict(zip(roles, (f"{self.scheme}/127.0.0.1:{p}" for p in free_ports(len(roles)))))
        trace.clear(self.out_dir)  # an earlier run's trace in a reused folder: gone before any role writes
        for role, earlier in self.connects().items():
            self.spawn(role, endpoints[role], [endpoints[r] for r in earlier])
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.write_pids()

    def connects(self) -> dict[str, list[str]]:
        """The roles in the order they start, each with the roles it connects to (runtime/topology.py)."""
        return topology.connects(self.scenario.neighbours, self.record is not None, groups=self.groups)

    def write_pids(self) -> None:
        pids = {"launcher": os.getpid(), "fork server": fork_server_pid(),
                **{role: p.pid for role, p in self.procs.items()}}
        (self.out_dir / "processes.json").write_text(json.dumps(
            {"run_id": self.run_id, "pids": pids, "endpoints": self.endpoints}, indent=2))

    def carry_out(self, request) -> None:
        """The plant's scheduled agent failures: ('kill', j) or ('restart', j), of an agent
        alone in its process (a process of several carries out its robots' own)."""
        what, robot = request
        role = role_of_robot(self.groups, robot)
        p = self.procs.get(role)
        if what == "kill":
            if p is not None and p.exitcode is None:
                os.kill(p.pid, signal.SIGKILL)
                p.join(5.0)
                self.retired.append(self.procs.pop(role))
                self.endpoints.pop(role, None)
            self.plant_conn.send("done")  # the plant waits for it: the kill falls between two ticks
        elif what == "restart" and (p is None or p.exitcode is not None):
            if p is not None:
                self.retired.append(self.procs.pop(role))
            linked = topology.peers(self.scenario.neighbours, self.record is not None, self.groups)[role]
            self.spawn(role, f"{self.scheme}/127.0.0.1:{free_ports(1)[0]}",
                       [self.endpoints[r] for r in linked if r in self.endpoints])
            self.write_pids()

    def supervise(self) -> int:
        """Wait for the plant to finish; 0 if it completed, 1 if any child failed."""
        plant = self.procs["plant"]
        while True:
            ready = wait([p.sentinel for p in self.procs.values() if p.exitcode is None] + [self.plant_conn],
                         timeout=0.5)
            self.watch_logger()
            if self.plant_conn in ready:
                try:
                    self.carry_out(self.plant_conn.recv())
                except EOFError:  # the plant is gone: its exit status tells the rest
                    pass
            if plant.exitcode is not None:
                if plant.exitcode == 0:
                    self.measure_shares()
                    return 0
                self.report("plant", plant)
                return 1
            for role, p in self.procs.items():  # status 0: it saw the plant end the run
                if role != "plant" and p.exitcode not in (None, 0):
                    self.report(role, p)
                    return 1

    def watch_logger(self) -> None:
        """Note the logger's peak memory while it runs (its high-water mark only grows, and
        is gone with the process)."""
        logger = self.procs.get("logger")
        peak = None if logger is None else peak_rss_mb(logger.pid)
        if peak is not None:
            self.logger_peak_mb = peak

    def measure_shares(self) -> None:
        """USS and PSS of the logger (still writing its last messages), the fork server and
        this process, once the plant has ended the run (the agents report their own)."""
        pids = {"logger": self.procs["logger"].pid if "logger" in self.procs else None,
                "fork server": fork_server_pid(), "launcher": os.getpid()}
        for name, pid in pids.items():
            share = None if pid is None else own_share_mb(pid)
            if share is not None:
                self.shares[name] = share

    def report(self, role: str, p: mp.Process) -> None:
        print(f"launch.py: {role} (pid {p.pid}) ended unexpectedly: {describe_exit(p.exitcode)}; "
              "stopping the others", file=sys.stderr)

    def let_the_logger_finish(self) -> None:
        """A logger still busy after the grace is compacting the recording (seconds a
        minute of run: Rerun's optimizer, which also writes the file's footer): let it end
        by itself, up to the optimizer's own bound; a Ctrl-C stops the wait."""
        logger = self.procs.get("logger")
        if logger is None or logger.exitcode is not None:
            return
        if not self.quiet:
            print("launch.py: the logger is still writing the recording (compacting it); waiting for it",
                  file=sys.stderr)
        try:
            logger.join(LOGGER_CLOSE_S)
        except Shutdown:
            pass

    def stop(self, wait_first: bool, grace_s: float = 5.0) -> None:
        """End every child and reap it (stop_processes), the logger given its time to close
        the recording."""
        self.watch_logger()
        stop_processes(list(self.procs.values()) + self.retired, wait_first, grace_s, self.let_the_logger_finish)


def stop_processes(procs, wait_first: bool, grace_s: float = 5.0, then=None) -> None:
    """End every process and reap it. After a completed run, or a Ctrl-C that reached them
    all, they end by themselves first (then: what else may finish meanwhile); otherwise
    SIGTERM at once (the plant still writes the ticks done). Whatever is left after the
    grace time gets SIGKILL."""
    if wait_first:
        deadline = time.monotonic() + grace_s
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
        if then is not None:
            then()
    for p in procs:
        if p.exitcode is None:
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.exitcode is None:
            p.kill()
            p.join()


def trace_summary(out_dir: Path, scenario) -> dict | None:
    """summary.json's `trace`: its size and what it shows of the links (runtime/trace_stats.py)."""
    from runtime.trace_stats import summarise  # noqa: PLC0415
    try:
        return summarise(trace.read(out_dir), scenario.rounds)
    except trace.TraceError as e:
        print(f"launch.py: warning: the run's trace: {e}", file=sys.stderr)
        return None


def run_distributed(scenario, out_dir: Path, quiet: bool = False, record: Path | None = None,
                    ready_timeout: float = 30.0, insecure: bool = False, bag: Path | None = None,
                    trace: bool = True) -> int:
    """Spawn, supervise and stop a run; its exit status. Ctrl-C and SIGTERM stop every child.
    insecure: no authentication and no access control (debugging only)."""
    install_signal_handlers()
    configure_zenoh_runtime()
    launch = Launch(scenario, out_dir, quiet, record, ready_timeout, insecure, bag, trace)
    status, wait_first = 1, False
    try:
        launch.warm_up()
        launch.start()
        status = launch.supervise()
        wait_first = status == 0
    except Shutdown as e:
        status = 128 + e.signum
        wait_first = e.signum == signal.SIGINT  # a terminal's Ctrl-C reached every child too
        print(f"\nlaunch.py: {e}: stopping every process", file=sys.stderr)
    finally:
        launch.stop(wait_first)
    summary_path = out_dir / "summary.json"
    if summary_path.exists():  # the plant wrote it: add the memory of the processes that report to no one
        summary = json.loads(summary_path.read_text())
        peaks = summary.setdefault("peak_rss_mb", {})
        if launch.logger_peak_mb is not None:
            peaks["logger"] = round(launch.logger_peak_mb, 1)
        peaks["launcher"] = round(peak_rss_mb(), 1)
        shares = summary.setdefault("own_share_mb", {})
        shares.update(launch.shares)
        summary["own_share_mb_total"] = {k: round(sum(s[k] for s in shares.values() if s), 1) for k in ("uss", "pss")}
        groups = groups_of(scenario)
        linked = topology.peers(scenario.neighbours, record is not None, groups)
        summary["links"] = {"total": topology.link_count(scenario.neighbours, record is not None, groups),
                            "per_role": {role: len(others) for role, others in linked.items()}}
        summary["trace"] = trace_summary(out_dir, scenario) if trace else None
        summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        from viz.plots import make_plots_or_warn
        make_plots_or_warn(out_dir)
        if not quiet:
            print(summary_table(summary))
            print(f"  outputs in {out_dir}")
    return status


def run_host(scenario, plan: dict, folder: Path, run_id: str, out_dir: Path, quiet: bool = False,
             record: Path | None = None, ready_timeout: float = 30.0, trace: bool = True) -> int:
    """One host's roles of a run over several machines (runtime/hosts.py: its start.sh),
    forked from one preloaded fork server as the local launcher forks them, each with its
    endpoints and its credentials (files in `folder`, beside the plan). The status: 0 when
    every role ended well, else the first failure's; Ctrl-C and SIGTERM stop them all."""
    from runtime.credentials import Credentials  # noqa: PLC0415
    install_signal_handlers()
    configure_zenoh_runtime()
    roles = plan["roles"]
    agents = [r for r in roles if r["role"] not in ("plant", "logger")]
    threads = max(1, len(os.sched_getaffinity(0)) // max(1, len(agents)))  # this host's cores, shared by its agents
    ctx = fork_server()
    procs: list[tuple[str, mp.Process]] = []
    status, wait_first = 0, False
    try:
        warm = ctx.Process(target=load_run_kernels, args=(scenario,), name="warm-up")  # what the cache lacks, once
        warm.start()
        warm.join()
        for r in roles:
            creds = None if r.get("credentials") is None else Credentials.load(folder / r["credentials"], run_id,
                                                                               r["role"])
            opts = role_options(scenario, run_id, r["listen"], r["connect"], out_dir, quiet or r["role"] != "plant",
                                ready_timeout, r.get("expect_logger", False), record if r["role"] == "logger" else None,
                                creds, os.getpid(), None, trace, threads=threads)
            p = ctx.Process(target=run_role, args=(r["role"], opts), name=r["role"])
            p.start()
            procs.append((r["role"], p))
        pending = dict(procs)
        while pending:
            wait([p.sentinel for p in pending.values()])
            for role, p in list(pending.items()):
                if p.exitcode is not None:
                    del pending[role]
                    if p.exitcode != 0 and status == 0:
                        status = p.exitcode if p.exitcode > 0 else 128 - p.exitcode
                        print(f"{role} (pid {p.pid}) ended: {describe_exit(p.exitcode)}", file=sys.stderr)
        wait_first = True
    except Shutdown as e:
        status = 128 + e.signum
        wait_first = e.signum == signal.SIGINT
    finally:
        stop_processes([p for _, p in procs], wait_first)
    if any(role == "plant" for role, _ in procs) and (out_dir / "summary.json").exists():
        from viz.plots import make_plots_or_warn  # noqa: PLC0415
        make_plots_or_warn(out_dir)
    return status
