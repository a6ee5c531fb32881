"""Hosts as network namespaces on one machine, the lab that tests/test_hosts.py and
bench/hosts.py share: each host of a hosts file is a namespace, joined to the others by
veth pairs on a bridge (link-local 169.254.77.x, no route out), and each host's roles
start from the script that `formation-mpc plan-hosts` wrote for it, as on real machines.
Needs root and iproute2 (ip, tc); `namespaces_unavailable()` says why not. Every
namespace, link and process is removed when a Lab closes, also when a run fails.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

PYTHON = sys.executable
RUN = [PYTHON, "-m", "formation_mpc", "run"]  # the installed command, from the folder the caller is in
# The flags the suite and the benchmarks run with (tests/support.py takes them from here):
SMALL = ["--particles", "30", "--generations", "20"]  # a small swarm: quick closed-loop runs
EXACT = ["--exchange-timeout", "30"]  # equal to the in-process run: a stall on a loaded machine must not become a miss
THREE_HOSTS = {"a": ["plant"], "b": ["agent:0", "agent:1"], "c": ["agent:2"]}


# ---------------------------------------------------------------- the namespaces


def namespaces_unavailable() -> str | None:
    """Why network namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "no ip or tc command (iproute2)"
    probe = f"fmprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


class Lab:
    """Hosts as network namespaces on one L2 segment: a bridge in a namespace of its own,
    one veth pair per host (eth0 in the host, its port p<n> on the bridge), link-local
    addresses 169.254.77.<n + 1>/24 and no route out. Names are unique per Lab; `close()`
    kills what still runs in the namespaces (by PID) and deletes them with their links."""

    def __init__(self, hosts):
        self.tag = f"fm{os.getpid() % 100000}{secrets.token_hex(2)}"
        self.hosts = list(hosts)
        self.addresses = {h: f"169.254.77.{n + 1}" for n, h in enumerate(self.hosts)}
        self.bridge = f"{self.tag}-br"
        self.made: list[str] = []

    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def port(self, host: str) -> str:
        return f"p{self.hosts.index(host)}"

    def __enter__(self) -> "Lab":
        try:
            self.open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        self._netns_add(self.bridge)
        ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
        ip("-n", self.bridge, "link", "set", "br0", "up")
        for h in self.hosts:
            ns, port = self.ns(h), self.port(h)
            self._netns_add(ns)
            ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", port, "netns", self.bridge)
            ip("-n", self.bridge, "link", "set", port, "master", "br0")
            ip("-n", self.bridge, "link", "set", port, "up")
            ip("-n", ns, "addr", "add", f"{self.addresses[h]}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "link", "set", "eth0", "up")

    def _netns_add(self, ns: str) -> None:
        ip("netns", "add", ns)
        self.made.append(ns)

    def close(self) -> None:
        for ns in self.made:
            for pid in self.pids(ns):  # whatever a failed run left inside: ours, ended by PID
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for ns in reversed(self.made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.made = []

    @staticmethod
    def pids(ns: str) -> list[int]:
        p = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
        return [int(x) for x in p.stdout.split()]

    def argv(self, host: str, *command) -> list[str]:
        """A command line that runs `command` inside the host's namespace."""
        return ["ip", "netns", "exec", self.ns(host), *map(str, command)]

    def link(self, host: str, up: bool) -> None:
        """Bring the host's link down at both ends (a cut) or up again."""
        state = "up" if up else "down"
        ip("-n", self.ns(host), "link", "set", "eth0", state)
        ip("-n", self.bridge, "link", "set", self.port(host), state)

    def cap(self, host: str, kbit: float, burst_bytes: int = 4096, latency_ms: float = 2000.0) -> None:
        """A tbf rate limit on the host's link, both ways (its eth0 out, its bridge port out)."""
        for ns, dev in ((self.ns(host), "eth0"), (self.bridge, self.port(host))):
            tc("-n", ns, "qdisc", "replace", "dev", dev, "root", "tbf", "rate", f"{kbit:g}kbit",
               "burst", str(burst_bytes), "latency", f"{latency_ms:g}ms")

    def qdisc(self, host: str) -> dict:
        """The root qdisc counters of the host's link, {'out': ..., 'in': ...}: bytes, packets,
        drops, overlimits (packets the rate held back), backlog_bytes (queued now)."""
        return {"out": qdisc_stats(self.ns(host), "eth0"), "in": qdisc_stats(self.bridge, self.port(host))}

    def send_queue_bytes(self, host: str) -> int:
        """Bytes written to the host's TCP sockets and not yet acknowledged (ss Send-Q)."""
        p = subprocess.run(["ip", "netns", "exec", self.ns(host), "ss", "-Htn", "state", "established"],
                           capture_output=True, text=True)
        return sum(int(line.split()[1]) for line in p.stdout.splitlines() if line.split()[1:2])


def ip(*args) -> None:
    run_checked(["ip", *args])


def tc(*args) -> None:
    run_checked(["tc", *args])


def run_checked(argv) -> None:
    p = subprocess.run(argv, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {p.stderr.strip()}")


def qdisc_stats(ns: str, dev: str) -> dict:
    p = subprocess.run(["tc", "-n", ns, "-s", "-j", "qdisc", "show", "dev", dev], capture_output=True, text=True)
    root = next((q for q in json.loads(p.stdout or "[]") if q.get("root")), {})
    return {"kind": root.get("kind"), "bytes": root.get("bytes", 0), "packets": root.get("packets", 0),
            "drops": root.get("drops", 0), "overlimits": root.get("overlimits", 0),
            "backlog_bytes": root.get("backlog", 0)}


# ---------------------------------------------------------------- a run over the namespaces


def scenario_of(*args):
    """The scenario a run's flags stand for (a shipped name or a file, then flags), loaded
    as the command loads it."""
    from broker_free_sim import scenario  # noqa: PLC0415
    from formation_mpc.run import build_parser  # noqa: PLC0415
    from runtime import cli  # noqa: PLC0415
    a = build_parser().parse_args([str(x) for x in args])
    return scenario.load(a.scenario, cli.overrides(a))


def inprocess(out: Path, *args) -> dict:
    """The deterministic in-process run of the same flags (runtime/inprocess.py, in this
    process: no interpreter to start, no figures) into `out`: its summary; metrics.csv is
    beside it. The command's own --inprocess checks (sync mode only) are not made here."""
    from runtime.inprocess import run_inprocess  # noqa: PLC0415
    return run_inprocess(scenario_of(*args), out, quiet=True, plots=False)


def ticks_written(out: Path) -> int:
    """The rows of a run's metrics.csv so far (0 before it exists)."""
    try:
        return max(0, len((Path(out) / "metrics.csv").read_text().splitlines()) - 1)
    except OSError:
        return 0


def hosts_toml(lab: Lab, placement: dict) -> str:
    """A hosts file placing each host's roles at its namespace's address."""
    return "\n".join(f'[[host]]\nname = "{h}"\naddress = "{lab.addresses[h]}"\nroles = {json.dumps(roles)}\n'
                     for h, roles in placement.items())


class HostRun:
    """One run as a user makes it on several machines: a hosts file, `formation-mpc
    plan-hosts`, then each host's start.sh, here inside the host's namespace (its own
    process group, cleaned up by `stop()`; the Lab's close() catches anything left)."""

    def __init__(self, lab: Lab, placement: dict, work: Path, args, run_id: str | None = None,
                 env: dict | None = None):
        self.lab, self.placement, self.work, self.args = lab, placement, Path(work), list(args)
        self.env = env or {}  # more variables for the scripts
        self.run_id = run_id or f"hosts{secrets.token_hex(3)}"
        self.out = self.work / "out"
        self.procs: dict[str, subprocess.Popen] = {}
        self.retired: list[subprocess.Popen] = []

    def plan(self) -> subprocess.CompletedProcess:
        self.work.mkdir(parents=True, exist_ok=True)
        hosts = self.work / "hosts.toml"
        hosts.write_text(hosts_toml(self.lab, self.placement))
        p = subprocess.run([*RUN, *self.args, "--plan-hosts", str(hosts), "--run-id", self.run_id,
                            "--out", str(self.work / "plan")], capture_output=True, text=True, timeout=120)
        if p.returncode != 0:
            raise RuntimeError(f"formation-mpc run --plan-hosts failed ({p.returncode}): {p.stderr}")
        return p

    def script(self, host: str) -> Path:
        return self.work / "plan" / host / "start.sh"

    def start(self, host: str) -> subprocess.Popen:
        if host in self.procs:
            self.retired.append(self.procs.pop(host))
        log = open(self.work / f"{host}-{len(self.retired)}.log", "w")
        env = dict(os.environ, PYTHON=PYTHON, OUT=str(self.out))
        env.pop("ZENOH_RUNTIME", None)  # set in this process by configure_zenoh_runtime, not by a user: the script's
        env.update(self.env)
        p = subprocess.Popen(self.lab.argv(host, "sh", self.script(host)), env=env,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.procs[host] = p
        return p

    def start_all(self) -> None:
        for host in self.placement:
            self.start(host)

    def rows(self) -> int:
        return ticks_written(self.out)

    def wait(self, timeout: float) -> dict[str, int | None]:
        """Each host's exit status (None: still running at the deadline)."""
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        return {h: p.poll() for h, p in self.procs.items()}

    def stop(self) -> None:
        """SIGTERM to each host's process group, SIGKILL to what is left after 5 s."""
        procs = list(self.procs.values()) + self.retired
        for sig, grace in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            live = [p for p in procs if p.poll() is None]
            for p in live:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + grace
            for p in live:
                try:
                    p.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass

    def logs(self) -> str:
        return "\n".join(f"--- {f.name}\n{f.read_text()[-3000:]}" for f in sorted(self.work.glob("*.log")))

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())


def cut_and_rejoin(run: HostRun, host: str, after_s: float, cut_s: float, restart: bool = False) -> dict:
    """Cut `host`'s link `after_s` wall seconds into the run (from its first tick) for
    `cut_s`, then bring it up again. An agent that lost the plant mid-run waits for it
    (runtime/agent_process.py) and rejoins by itself once the link is back; with
    `restart`, the host's roles are instead killed (by process group) before the link
    comes up and started again, as a supervisor would. Wall times (time.time()) of each
    step, the ticks written then, and whether the host's roles had ended by themselves."""
    t = {}
    deadline = time.monotonic() + 120
    while run.rows() < 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(after_s)
    t["cut"], t["rows_at_cut"] = time.time(), run.rows()
    run.lab.link(host, False)
    queued, t0 = [], time.monotonic()
    while time.monotonic() - t0 < cut_s:  # what the transport holds back meanwhile (TCP send queues)
        queued.append(sum(run.lab.send_queue_bytes(h) for h in run.placement))
        time.sleep(0.1)
    old = run.procs[host]
    t["ended_by_itself"] = old.poll() is not None
    if restart and not t["ended_by_itself"]:
        os.killpg(old.pid, signal.SIGKILL)
        old.wait(10)
    run.lab.link(host, True)
    t["up"], t["rows_at_up"], t["max_send_queue_bytes"] = time.time(), run.rows(), max(queued, default=0)
    if restart:
        run.start(host)
        t["restarted"] = time.time()
    return t


def events(summary: dict) -> list[tuple]:
    return [(e["robot"], e["event"], e["tick"]) for e in summary.get("agent_events", [])]
