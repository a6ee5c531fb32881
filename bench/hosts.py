#!/usr/bin/env python3
"""Runs across hosts, for real, on one machine, in the lab of experiments/netns.py: each
host of a hosts file is a network namespace, joined to the others by veth pairs on a
bridge (link-local 169.254.77.x, no route out), and each host's roles start from the
script that `formation-mpc plan-hosts` wrote for it, as on real machines. Needs root and
iproute2 (ip, tc).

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
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from experiments.netns import EXACT, PYTHON, SMALL, THREE_HOSTS, HostRun, Lab, cut_and_rejoin, events, inprocess, \
    namespaces_unavailable, scenario_of

ROOT = Path(__file__).resolve().parent.parent  # the observer starts as -m bench.hosts from here


# ---------------------------------------------------------------- an observer of the run


def observe(run_id: str, scenario_args: list[str], credentials: Path, connect: list[str], out: Path,
            seconds: float) -> None:
    """In a host's namespace: a peer with the logger's credentials (the logger may read
    ticks and liveliness) writing each liveliness change and each tick record, with the
    wall time it was seen, as JSON lines, until the plant is gone or `seconds` pass."""
    from broker_free_sim.messages import TickRecord  # noqa: PLC0415
    from runtime.credentials import Credentials  # noqa: PLC0415
    from runtime import liveliness  # noqa: PLC0415
    from runtime.node import Liveliness, Message, Node  # noqa: PLC0415

    sc = scenario_of(*scenario_args)
    creds = Credentials.load(credentials, run_id, "logger")
    seen_plant = False
    with Node(sc, run_id, None, connect, creds) as node, open(out, "w") as f:
        node.bus.subscribe("record")
        node.bus.watch_alive(liveliness.EVERY)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            ev = node.receive(0.5)
            if isinstance(ev, Liveliness):
                f.write(json.dumps({"wall": time.time(), "alive": ev.name, "up": ev.alive}) + "\n")
                seen_plant |= ev.name == liveliness.PLANT and ev.alive
                if ev.name == liveliness.PLANT and not ev.alive and seen_plant:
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


def bench_cut(duration: float, after_s: float, cut_s: float, zenoh_runtime: str) -> None:
    """A real cut of agent 2's link against the modelled partition of the same ticks.
    zenoh_runtime: 'script' (what start.sh sets) or 'transport' (runtime/transport.py's)."""
    from runtime import hosts, transport  # noqa: PLC0415
    threads = {"script": hosts.ZENOH_RUNTIME_ACROSS_HOSTS, "transport": transport.ZENOH_RUNTIME,
               "zenoh": "()"}[zenoh_runtime]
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
