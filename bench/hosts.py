#!/usr/bin/env python3
"""Runs across hosts, for real, on one machine: each host of a hosts file is a network
namespace, joined to the others by veth pairs on a bridge (link-local 169.254.77.x, no
route out), and each host's roles start from the script that `launch.py --plan-hosts`
wrote for it, as on real machines. Needs root and iproute2 (ip, tc).

  python3 -m bench.hosts cut        a real cut of one agent's link, beside the modelled --partition
  python3 -m bench.hosts bandwidth  tbf rate caps on the agents' links, beside the --bandwidth model
  python3 -m bench.hosts            both (about 3 min on 2 cores)

Scale on one machine (start-up, memory, links against N) is bench/scale.py.

Hosts: a (plant), b (agents 0 and 1), c (agent 2); paper scenario, sync, small swarm (30
particles x 20 generations). Every namespace, link and process is removed when a run
ends, also when it fails.

What a real cut showed (Zenoh 1.10.2; a 2 s cut 2 s into the run): the lease declares the
cut agent lost 1.0 s after the cut; the agent waits for the plant (at most the ready
timeout) and rejoins by itself 0.9-1.3 s after the link is back (6 runs of 6), the plant
applying the fallback to its robot meanwhile. With start.sh's Zenoh threads the uncut
peers stepped on through the cut (3 runs of 3); with runtime/transport.py's
(--zenoh-runtime transport) the plant stepped no tick from the lease until the link was
back (3 runs of 3). (Before the agent waited for the plant it ended its run and hung in
its session's close until the link was back; the uncut peers then stalled in 3 runs of 7
with start.sh's threads.)
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable
SMALL = ["--particles", "30", "--generations", "20"]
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


def hosts_toml(lab: Lab, placement: dict) -> str:
    """A hosts file placing each host's roles at its namespace's address."""
    return "\n".join(f'[[host]]\nname = "{h}"\naddress = "{lab.addresses[h]}"\nroles = {json.dumps(roles)}\n'
                     for h, roles in placement.items())


class HostRun:
    """One run as a user makes it on several machines: a hosts file, `launch.py
    --plan-hosts`, then each host's start.sh, here inside the host's namespace (its own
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
        p = subprocess.run([PYTHON, str(ROOT / "launch.py"), *self.args, "--plan-hosts", str(hosts),
                            "--run-id", self.run_id, "--out", str(self.work / "plan")],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
        if p.returncode != 0:
            raise RuntimeError(f"launch.py --plan-hosts failed ({p.returncode}): {p.stderr}")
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
        p = subprocess.Popen(self.lab.argv(host, "sh", self.script(host)), cwd=ROOT, env=env,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self.procs[host] = p
        return p

    def start_all(self) -> None:
        for host in self.placement:
            self.start(host)

    def rows(self) -> int:
        try:
            return max(0, len((self.out / "metrics.csv").read_text().splitlines()) - 1)
        except OSError:
            return 0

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


def inprocess(out: Path, *args) -> dict:
    """The in-process run of the same scenario: its summary (metrics.csv beside it)."""
    p = subprocess.run([PYTHON, str(ROOT / "launch.py"), *args, "--inprocess", "--quiet", "--no-record",
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        raise RuntimeError(f"in-process run failed: {p.stderr}")
    return json.loads((out / "summary.json").read_text())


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


# ---------------------------------------------------------------- an observer of the run


def observe(run_id: str, scenario_args: list[str], credentials: Path, connect: list[str], out: Path,
            seconds: float) -> None:
    """In a host's namespace: a peer with the logger's credentials (the logger may read
    ticks and liveliness) writing each liveliness change and each tick record, with the
    wall time it was seen, as JSON lines, until the plant is gone or `seconds` pass."""
    import launch  # noqa: PLC0415
    from broker_free_sim import scenario as scenario_mod  # noqa: PLC0415
    from broker_free_sim.messages import TickRecord  # noqa: PLC0415
    from runtime import cli  # noqa: PLC0415
    from runtime.credentials import Credentials  # noqa: PLC0415
    from runtime.node import Liveliness, Message, Node  # noqa: PLC0415

    a = launch.build_parser().parse_args(scenario_args)
    sc = scenario_mod.load(a.scenario, cli.overrides(a))
    creds = Credentials.load(credentials, run_id, "logger")
    seen_plant = False
    with Node(sc, run_id, None, connect, creds) as node, open(out, "w") as f:
        node.bus.subscribe("record")
        node.bus.watch_alive("alive/**")
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ev = node.receive(0.5)
            if isinstance(ev, Liveliness):
                f.write(json.dumps({"wall": time.time(), "alive": ev.name, "up": ev.alive}) + "\n")
                seen_plant |= ev.name == "plant" and ev.alive
                if ev.name == "plant" and not ev.alive and seen_plant:
                    break
            elif isinstance(ev, Message) and isinstance(ev.msg, TickRecord):
                f.write(json.dumps({"wall": time.time(), "tick": ev.msg.tick}) + "\n")
            f.flush()


def observer_argv(run: HostRun, host: str, seconds: float, out: Path) -> list[str]:
    """Start `observe` in `host`'s namespace, with the logger's credentials from the plan of
    `host` (a paper-scenario run whose hosts file places the logger there, not started)."""
    from runtime.credentials import credentials_file  # noqa: PLC0415
    from runtime.hosts import load, place  # noqa: PLC0415
    complete = [[i for i in range(3) if i != j] for j in range(3)]  # the paper's three robots
    endpoints = [p.listen for p in place(load(run.work / "hosts.toml", 3), complete) if p.role != "logger"]
    spec = json.dumps({"run_id": run.run_id, "args": run.args, "connect": endpoints, "out": str(out),
                       "credentials": str(run.work / "plan" / host / credentials_file("logger")), "seconds": seconds})
    return run.lab.argv(host, PYTHON, "-m", "bench.hosts", "observe", spec)  # from ROOT


# ---------------------------------------------------------------- the benches


def table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def events(summary: dict) -> list[tuple]:
    return [(e["robot"], e["event"], e["tick"]) for e in summary.get("agent_events", [])]


def bench_cut(duration: float, after_s: float, cut_s: float, zenoh_runtime: str) -> None:
    """A real cut of agent 2's link against the modelled partition of the same ticks.
    zenoh_runtime: 'script' (what start.sh sets) or 'transport' (runtime/transport.py's)."""
    from runtime import hosts, transport  # noqa: PLC0415
    threads = {"script": hosts.ZENOH_RUNTIME, "transport": transport.ZENOH_RUNTIME, "zenoh": "()"}[zenoh_runtime]
    args = ["--duration", f"{duration:g}", *SMALL]  # the default exchange timeout (0.5 s), as a user runs it
    placement = {**THREE_HOSTS, "a": ["plant", "logger"]}  # the logger's credentials serve the observer
    placement_run = {h: [r for r in roles if r != "logger"] for h, roles in placement.items()}
    with tempfile.TemporaryDirectory() as tmp, Lab(placement) as lab:
        run = HostRun(lab, placement, Path(tmp) / "real", args, env={"ZENOH_RUNTIME": threads})
        run.plan()
        run.placement = placement_run  # start no logger: its credentials are the observer's
        seen = Path(tmp) / "observed.jsonl"
        watcher = subprocess.Popen(observer_argv(run, "a", duration * 20 + 60, seen), cwd=ROOT,
                                   env={**os.environ, "ZENOH_RUNTIME": threads},  # as the roles
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            run.start_all()
            t = cut_and_rejoin(run, "c", after_s, cut_s)
            status = run.wait(300)
            try:
                watcher.wait(30)
            except subprocess.TimeoutExpired:
                pass
        finally:
            run.stop()
            if watcher.poll() is None:
                os.killpg(watcher.pid, signal.SIGKILL)
                watcher.wait()
        s = run.summary()
        obs = [json.loads(line) for line in seen.read_text().splitlines()] if seen.exists() else []
        ev = events(s)
        lost = next((k for r, e, k in ev if r == 2 and e == "lost"), None)  # the first loss, the last join
        joined = next((k for r, e, k in reversed(ev) if r == 2 and e == "joined"), None)
        print(f"hosts exit statuses {status}; agent 2's process had ended by the end of the cut: "
              f"{t['ended_by_itself']} (it waits for the plant and rejoins when the link is back)")
        print(f"agent_events: {ev}")
        print(f"fallback_ticks {s['fallback_ticks']}, ticks {s['ticks']}, missed {s['messages']['missed']}, "
              f"dropped {s['messages']['dropped']}, step median {s['step_time_ms']['median']:.1f} ms")

        def tick_at(wall):
            return max((o["tick"] for o in obs if "tick" in o and o["wall"] <= wall), default=None)
        timeline = [(t["cut"], "link down"), (t["up"], "link up")] + (
            [(t["restarted"], "agent 2's script started again")] if "restarted" in t else [])
        timeline += [(o["wall"], f"alive/{o['alive']} {'appears' if o['up'] else 'goes'}") for o in obs
                     if "alive" in o and o["alive"].split("/")[0] == "2" and o["wall"] >= t["cut"]]
        print(table(["wall s after the cut", "what (seen by an observer on host a)", "newest tick record then"],
                    [(f"{w - t['cut']:.2f}", what, tick_at(w)) for w, what in sorted(timeline)]))
        print(f"TCP send queues during the cut: at most {t['max_send_queue_bytes']} bytes (all hosts)")
        if lost is None or joined is None:
            return
        span = f"2|0,1@{lost * 0.1:.1f}-{joined * 0.1:.1f}"
        model = inprocess(Path(tmp) / "model", *args, "--partition", span)
        same_outage = inprocess(Path(tmp) / "outage", *args, "--kill", f"2@{lost * 0.1:.1f}",
                                "--restart", f"2@{joined * 0.1:.1f}")
        mm = model["messages"]
        print(f"modelled --partition {span!r}: agent_events {events(model)}, fallback_ticks "
              f"{model['fallback_ticks']}, dropped {mm['dropped']} (2->0: {mm['links']['2->0']['dropped']}), "
              f"missed {mm['missed']}")
        print(f"in-process --kill/--restart of the same ticks: fallback_ticks {same_outage['fallback_ticks']}")
        from viz.plots import load_metrics  # noqa: PLC0415
        fmt = "{:.3g}".format
        print(table(["run", "e_F mean 2nd half", "e_F max", "e_F last 20 ticks", "fallback ticks"],
                    [(name, fmt(x["formation_error"]["mean_last_half"]), fmt(x["formation_error"]["max"]),
                      fmt(load_metrics(folder / "metrics.csv")["e_F"][-20:].mean()), x["fallback_ticks"])
                     for name, x, folder in (("real cut", s, run.out), ("modelled partition", model, Path(tmp) / "model"),
                                             ("in-process kill/restart", same_outage, Path(tmp) / "outage"))]))


def bench_bandwidth(rates: list[float], duration: float) -> None:
    """tbf caps on the agents' links (hosts b and c, both ways) at each rate, and none."""
    args = ["--duration", f"{duration:g}", *SMALL, *EXACT]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        lockstep = inprocess(Path(tmp) / "lockstep", *args)
        lockstep_csv = (Path(tmp) / "lockstep" / "metrics.csv").read_text()
        for rate in [None, *rates]:
            with Lab(THREE_HOSTS) as lab:
                run = HostRun(lab, THREE_HOSTS, Path(tmp) / f"r{rate}", args)
                run.plan()
                if rate is not None:
                    for h in ("b", "c"):
                        lab.cap(h, rate)
                backlog = {"max": 0}
                stop = threading.Event()

                def sample():
                    while not stop.is_set():
                        backlog["max"] = max(backlog["max"], *(q["backlog_bytes"] for h in ("b", "c")
                                                               for q in lab.qdisc(h).values()))
                        time.sleep(0.05)
                sampler = threading.Thread(target=sample, daemon=True)
                try:
                    run.start_all()
                    sampler.start()
                    status = run.wait(600)
                finally:
                    stop.set()
                    run.stop()
                q = lab.qdisc("c")
                if status != {h: 0 for h in THREE_HOSTS}:
                    raise RuntimeError(f"rate {rate}: exit statuses {status}\n{run.logs()}")
                s = run.summary()
            equal = (run.out / "metrics.csv").read_text() == lockstep_csv
            link = s["messages"]["links"]["2->0"]
            ticks = s["ticks"]
            model = lockstep if rate is None else inprocess(Path(tmp) / f"m{rate}", *args, "--bandwidth", f"{rate:g}")
            ml = model["messages"]
            best_bytes = link["bytes"] / link["sent"]
            out_b, in_b = q["out"]["bytes"] / ticks, q["in"]["bytes"] / ticks
            capped = rate is not None
            rows.append((
                "none" if rate is None else f"{rate:g}",
                f"{s['step_time_ms']['median']:.1f}", f"{s['step_time_ms']['p95']:.1f}",
                f"{s['real_time_factor']:.2f}",
                f"{out_b:.0f} / {in_b:.0f}" if capped else "-",
                f"{max(out_b, in_b) * 8 / rate:.0f}" if capped else "-",
                f"{q['out']['overlimits'] + q['in']['overlimits']}" if capped else "-",
                f"{backlog['max']}" if capped else "-", f"{q['out']['drops'] + q['in']['drops']}" if capped else "-",
                "yes" if equal else "NO",
                f"{link['bytes'] / ticks:.0f}", f"{link['kbit_s']:.0f}",
                f"{21 * best_bytes * 8 / rate:.0f}" if capped else "-",
                f"{ml['missed']}", f"{ml['links']['2->0']['max_age']}",
                f"{model['formation_error']['mean_last_half']:.3g}"))
    print(table(["cap kbit/s", "real step median ms", "p95 ms", "real-time factor",
                 "c's link B/tick out / in", "busier way x 8 / cap ms", "tbf overlimits", "max backlog B",
                 "tbf drops", "real metrics = lockstep", "payload 2->0 B/tick", "model load 2->0 kbit/s",
                 "model transmission per tick ms", "model missed", "model max_age ticks", "model e_F 2nd half"],
                rows))
    print(f"(lockstep e_F 2nd half, every real run: {lockstep['formation_error']['mean_last_half']:.3g})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", nargs="*", default=["cut", "bandwidth"], help="cut, bandwidth (default: both)")
    p.add_argument("--cut-duration", type=float, default=90.0, help="cut: simulated seconds of the run (default 90)")
    p.add_argument("--cut-after", type=float, default=2.0,
                   help="cut: wall seconds after the first tick before the link goes down (default 2)")
    p.add_argument("--cut-for", type=float, default=2.0, help="cut: wall seconds the link stays down (default 2)")
    p.add_argument("--zenoh-runtime", choices=["script", "transport", "zenoh"], default="script",
                   help="cut: Zenoh's threads as start.sh sets them (default), as runtime/transport.py does "
                        "(receive tasks handed over to one app thread), or Zenoh's own defaults")
    p.add_argument("--rates", type=float, nargs="+", default=[300.0, 1000.0, 3000.0], metavar="KBIT",
                   help="bandwidth: tbf rates, kbit/s (default 300 1000 3000)")
    p.add_argument("--bandwidth-duration", type=float, default=2.0,
                   help="bandwidth: simulated seconds per run (default 2)")
    a = p.parse_args(argv)
    if a.what and a.what[0] == "observe":  # internal: the observer inside a namespace
        spec = json.loads(a.what[1])
        observe(spec["run_id"], spec["args"], Path(spec["credentials"]), spec["connect"], Path(spec["out"]),
                spec["seconds"])
        return 0
    bad = sorted(set(a.what) - {"cut", "bandwidth"})
    if bad:
        p.error(f"unknown bench {bad[0]!r}: expected cut or bandwidth (scale: bench/scale.py)")
    if {"cut", "bandwidth"} & set(a.what) and (why := namespaces_unavailable()):
        p.error(f"cut and bandwidth need network namespaces: {why}")
    if "cut" in a.what:
        print("## A real link cut\n")
        bench_cut(a.cut_duration, a.cut_after, a.cut_for, a.zenoh_runtime)
    if "bandwidth" in a.what:
        print("\n## Bandwidth caps (tbf)\n")
        bench_bandwidth(a.rates, a.bandwidth_duration)
    return 0


if __name__ == "__main__":
    sys.exit(main())
