"""Scale: teams of 3 to 96 robots on this machine, in both runtimes, on a ring and on a
nearest-slots graph (polygon formation).

  python -m bench.scale                                   every size, both graphs, both runtimes
  python -m bench.scale --robots 24 48 --graphs ring --runtimes distributed
  python -m bench.scale --robots 24 --topology graph mesh     graph links against today's full mesh
  python -m bench.scale --starts 10 --robots 48               ten starts of one size: how many succeed
  python -m bench.scale --robots 96 --graphs ring --agents-per-process 1 half   a process per robot, then two

Each distributed run is a process of its own (so its start-up counts the fork server's
start and preload, as a user's `launch.py` does) and goes through the launcher's own
supervisor (runtime/launcher.py), authenticated, with the default ready timeout. Per run it prints the
start-up (launch to tick 0: the first row of metrics.csv, less one median step), the step
time p50 and p95, the real-time factor, peak RSS per role and in all, each role's own
share (USS, PSS: summary.json's own_share_mb), messages and bytes per tick, and the links
per role: the topology's (runtime/topology.py) and the TCP connections seen between the
run's processes. `--out DIR` also writes scale.csv and scale.png (step time and memory
against N, both runtimes). Each row also gives L, the machine's limit for the team's
rollout (bench/limit.py on every core, the mean of a measure just before and one just after
the row's run), and RTF / L.

The sync exchange's timeouts are raised (a stall on two loaded cores must not turn into a
missed particle or a fallback: results stay those of the in-process run); they bound waits,
they do not pace the run.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SIZES = (3, 6, 12, 24, 48, 96)
PATIENT = {"network.exchange_timeout": 30.0, "network.control_timeout": 60.0}


def scenario(n: int, graph: str, duration: float, particles: int, generations: int, per_process: int = 1):
    from broker_free_sim import scenario as scenario_mod  # noqa: PLC0415
    return scenario_mod.load(None, {"duration": duration, "robots.count": n, "graph.kind": graph,
                                    "formation.pattern": "polygon", "swarm.particles": particles,
                                    "swarm.generations": generations, "network.agents_per_process": per_process,
                                    **PATIENT})


def table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


# ---------------------------------------------------------------- one run of each runtime


def inprocess(sc) -> dict:
    """An in-process run; its first tick (the kernels' load) not timed, as bench/inprocess.py."""
    from runtime.inprocess import InProcessRun  # noqa: PLC0415
    from runtime.memory import peak_rss_mb  # noqa: PLC0415
    run = InProcessRun(sc)
    run.tick()
    t0 = time.perf_counter()
    run.run()
    wall = time.perf_counter() - t0
    steps = sorted(run.step_times[1:])
    messages = run.telemetry.messages(run.plant.t)
    return {"startup_s": None, "step_p50_ms": 1e3 * statistics.median(steps),
            "step_p95_ms": 1e3 * steps[min(len(steps) - 1, int(0.95 * len(steps)))],
            "rtf": len(steps) * sc.dt / wall, "rss_total_mb": peak_rss_mb(), "pss_total_mb": None,
            "messages_per_tick": messages["sent"] / len(run.step_times),
            "kb_per_tick": messages["bytes"] / len(run.step_times) / 1e3}


def per_tick(s: dict) -> dict:
    return {"messages_per_tick": s["messages"]["sent"] / s["ticks"],
            "kb_per_tick": s["messages"]["bytes"] / s["ticks"] / 1e3}


def distributed(sc, topology: str = "graph", record: bool = True) -> dict:
    """One launched run, its peers linked per `topology` (graph: runtime/topology.py's connects, as the
    launcher; mesh: its full_mesh, every role connects to every role before it, as the launcher did before)."""
    from runtime import topology as topology_mod  # noqa: PLC0415
    from runtime.groups import groups_of  # noqa: PLC0415
    from runtime.launcher import Launch  # noqa: PLC0415
    from runtime.transport import configure_zenoh_runtime  # noqa: PLC0415

    class Linked(Launch):
        def connects(self):
            return super().connects() if topology == "graph" else topology_mod.full_mesh(self.roles())

    configure_zenoh_runtime()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        launch = Linked(sc, out, quiet=True, record=out / "run.rrd" if record else None)
        first_row, links = {}, {}
        done = threading.Event()

        def watch():  # the first tick's time; the links, counted while the run goes on
            while not done.is_set():
                if "t" not in first_row:
                    metrics = out / "metrics.csv"
                    if metrics.exists() and len(metrics.read_text().splitlines()) > 1:
                        first_row["t"] = time.monotonic()
                    time.sleep(0.01)
                else:
                    pids = {role: p.pid for role, p in launch.procs.items()}
                    links["n"] = max(links.get("n", 0), topology_mod.established_links(launch.endpoints, pids) or 0)
                    time.sleep(0.5)
        status = 1
        t0 = time.monotonic()
        watcher = threading.Thread(target=watch, daemon=True)
        try:
            launch.warm_up()
            launch.start()
            watcher.start()
            status = launch.supervise()
        finally:
            done.set()
            launch.stop(status == 0)
        if status != 0 or "t" not in first_row:
            return {"failed": f"status {status}"}
        s = json.loads((out / "summary.json").read_text())
        rss = {**s["peak_rss_mb"]}
        if launch.logger_peak_mb is not None:
            rss["logger"] = launch.logger_peak_mb
        shares = {**s["own_share_mb"], **launch.shares}
        agents = [v for k, v in rss.items() if k.startswith("agent")]  # agent:<j> and agents:<a>-<b>
        agent_uss = [v["uss"] for k, v in shares.items() if k.startswith("agent") and v]
        groups = groups_of(sc)
        linked = topology_mod.peers(sc.neighbours, record, groups)
        step = s["step_time_ms"]
        return {"startup_s": first_row["t"] - t0 - step["median"] / 1e3,
                "tick0_wall": time.time() - (time.monotonic() - first_row["t"]) - step["median"] / 1e3,
                "step_p50_ms": step["median"],
                "step_p95_ms": step["p95"], "rtf": s["real_time_factor"],
                "rss_total_mb": sum(agents) + rss["plant"] + rss.get("logger", 0),
                "pss_total_mb": sum(v["pss"] for v in shares.values() if v),
                "agent_rss_mb": statistics.mean(agents), "agent_uss_mb": statistics.mean(agent_uss) if agent_uss else None,
                "agent_uss_max_mb": max(agent_uss) if agent_uss else None,
                "plant_rss_mb": rss["plant"], "plant_uss_mb": (shares.get("plant") or {}).get("uss"),
                "logger_rss_mb": rss.get("logger"), "logger_uss_mb": (shares.get("logger") or {}).get("uss"),
                "fork_server_pss_mb": (shares.get("fork server") or {}).get("pss"),
                "launcher_rss_mb": (shares.get("launcher") or {}).get("pss"),
                "links_predicted": topology_mod.link_count(sc.neighbours, record, groups) if topology == "graph"
                else len(linked) * (len(linked) - 1) // 2,
                "links_seen": links.get("n"),
                "links_plant": len(linked["plant"]) if topology == "graph" else len(linked) - 1,
                "links_agent_max": max(len(v) for k, v in linked.items() if k.startswith("agent"))
                if topology == "graph" else len(linked) - 1,
                "fallbacks": s.get("fallback_ticks", 0), "missed": s["messages"]["missed"], **per_tick(s)}


def apart(spec: dict) -> dict:
    """A run of `spec` in a process of its own (its memory its own; a distributed run's
    start-up from that process's launch)."""
    t0 = time.time()
    p = subprocess.run([sys.executable, "-m", "bench.scale", "--one", json.dumps(spec)], capture_output=True,
                       text=True, cwd=Path(__file__).resolve().parent.parent)
    lines = p.stdout.strip().splitlines()
    if p.returncode != 0 or not lines:
        return {"failed": f"status {p.returncode}: {p.stderr.strip().splitlines()[-1:] or ''}"}
    r = json.loads(lines[-1])
    if "tick0_wall" in r:
        r["startup_s"] = r.pop("tick0_wall") - t0
    return r


def one(spec: dict) -> None:
    """--one: the run of `spec`, its figures as one JSON line."""
    sc = scenario(spec["n"], spec["graph"], spec["duration"], spec["particles"], spec["generations"],
                  spec.get("per_process", 1))
    r = inprocess(sc) if spec["runtime"] == "inprocess" else distributed(sc, spec["topology"], spec["record"])
    print(json.dumps(r))


# ---------------------------------------------------------------- the benches


COLUMNS = [("runtime", "runtime"), ("graph", "graph"), ("robots", "N"), ("topology", "links by"),
           ("startup_s", "start-up s"), ("step_p50_ms", "step p50 ms"), ("step_p95_ms", "step p95 ms"),
           ("rtf", "RTF"), ("L", "L"), ("rtf_over_L", "RTF / L"), ("rss_total_mb", "RSS all MB"), ("pss_total_mb", "PSS all MB"),
           ("agent_rss_mb", "agent RSS MB"), ("agent_uss_mb", "agent USS MB"), ("plant_uss_mb", "plant USS MB"),
           ("logger_uss_mb", "logger USS MB"), ("messages_per_tick", "msgs/tick"), ("kb_per_tick", "kB/tick"),
           ("links_predicted", "links"), ("links_seen", "TCP links seen"), ("links_plant", "plant links"),
           ("links_agent_max", "agent links max"), ("fallbacks", "fallbacks"), ("missed", "missed")]


def cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def spec(a, n: int, graph: str, runtime: str = "distributed", topology: str = "graph", per_process: int = 1) -> dict:
    return {"runtime": runtime, "n": n, "graph": graph, "duration": a.duration, "particles": a.particles, "generations": a.generations,
            "topology": topology, "record": not a.no_record, "per_process": per_process}


def per_process_values(a, n: int) -> list[int]:
    """The --agents-per-process values for a team of n: 'half' is two processes of n / 2."""
    return sorted({max(1, (n + 1) // 2) if k == "half" else min(int(k), n) for k in a.agents_per_process})


def limit(n: int, a) -> float:
    """L for a team of n (bench/limit.py on every core: the same rollout at the machine's limit)."""
    import numba  # noqa: PLC0415

    from bench import limit as limit_mod  # noqa: PLC0415
    ns = limit_mod.measure(max(n, 2), a.generations, a.particles, 10, False, numba.config.NUMBA_NUM_THREADS)
    return limit_mod.limit_rtf(ns, n, a.generations, a.particles, 10)


def sweep(a) -> list[dict]:
    rows = []
    for graph in a.graphs:
        for n in a.robots:
            for runtime in a.runtimes:
                for topology in (a.topology if runtime == "distributed" else ["-"]):
                    for k in (per_process_values(a, n) if runtime == "distributed" else [n]):
                        t0 = time.monotonic()
                        before = limit(n, a)  # L just before and just after the run: the machine's
                        r = apart(spec(a, n, graph, runtime, topology, k))  # speed drifts by 10-20 % in
                        lim = (before + limit(n, a)) / 2  # minutes, and the ratio is what is compared
                        label = runtime if runtime == "inprocess" else f"distributed K={k}"
                        row = {"runtime": label, "graph": graph, "robots": n, "topology": topology, "L": lim, **r}
                        if "rtf" in r:
                            row["rtf_over_L"] = r["rtf"] / lim
                        rows.append(row)
                        print(f"  {label} {graph} N={n} {topology}: "
                              + (r["failed"] if "failed" in r else
                                 f"start-up {cell(r['startup_s'])} s, step {r['step_p50_ms']:.1f} ms, "
                                 f"RTF {r['rtf']:.3g} ({r['rtf'] / lim:.2f} L)")
                              + f" ({time.monotonic() - t0:.0f} s)", flush=True)
    return rows


def starts(a) -> None:
    """a.starts launches of each size (short runs): how many reach tick 0 and complete."""
    for n in a.robots:
        results = []
        for k in range(a.starts):
            results.append(apart(spec(a, n, a.graphs[0])))
            r = results[-1]
            print(f"  start {k + 1}: " + (r["failed"] if "failed" in r else f"{r['startup_s']:.1f} s"), flush=True)
        ok = [r["startup_s"] for r in results if "failed" not in r]
        print(f"N={n} {a.graphs[0]}: {len(ok)} of {a.starts} starts completed; start-up s "
              + (f"median {statistics.median(ok):.1f}, min {min(ok):.1f}, max {max(ok):.1f}" if ok else "-"))


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    fig, (ax_step, ax_mem) = plt.subplots(1, 2, figsize=(11, 4.2))
    for (runtime, graph), style in zip(sorted({(r["runtime"], r["graph"]) for r in rows}), ["o-", "s--", "^-", "v--"]):
        sel = sorted((r for r in rows if (r["runtime"], r["graph"]) == (runtime, graph) and "failed" not in r
                      and r["topology"] in ("graph", "-")), key=lambda r: r["robots"])
        ns = [r["robots"] for r in sel]
        ax_step.plot(ns, [r["step_p50_ms"] for r in sel], style, label=f"{runtime}, {graph}")
        ax_mem.plot(ns, [r["pss_total_mb"] or r["rss_total_mb"] for r in sel], style,
                    label=f"{runtime}, {graph} ({'PSS' if runtime == 'distributed' else 'RSS'})")
    for ax, what in ((ax_step, "control step, median [ms]"), (ax_mem, "memory of the run [MB]")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("robots N")
        ax.set_ylabel(what)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("formation-mpc at scale (2 cores)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, nargs="+", default=list(SIZES), metavar="N", help="team sizes (default 3 6 12 24 48 96)")
    p.add_argument("--graphs", nargs="+", default=["ring", "nearest"], choices=["ring", "nearest", "complete"],
                   help="neighbour graphs (default ring nearest; nearest: 4 nearest slots, both ways)")
    p.add_argument("--runtimes", nargs="+", default=["inprocess", "distributed"], choices=["inprocess", "distributed"])
    p.add_argument("--agents-per-process", nargs="+", default=["1"], metavar="K",
                   help="distributed runs with K robots' agents per process, each value in turn; 'half': two "
                        "processes of N / 2 (default 1)")
    p.add_argument("--topology", nargs="+", default=["graph"], choices=["graph", "mesh"],
                   help="distributed links: graph (the launcher's) and/or mesh (every pair, as before)")
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds per run (default 3)")
    p.add_argument("--particles", type=int, default=100, help="particles per swarm (default 100, the paper's)")
    p.add_argument("--generations", type=int, default=100, help="generations per step (default 100, the paper's)")
    p.add_argument("--no-record", action="store_true", help="distributed runs without a logger")
    p.add_argument("--starts", type=int, default=0, metavar="K",
                   help="instead of the sweep: K launches of each --robots size (first --graphs), how many complete")
    p.add_argument("--out", type=Path, help="write scale.csv and scale.png here")
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: one distributed run, as JSON
    a = p.parse_args(argv)
    if a.one:
        one(json.loads(a.one))
        return 0
    if any(n < 1 for n in a.robots) or a.duration <= 0 or a.particles < 1 or a.generations < 1 or a.starts < 0:
        p.error("--robots, --particles and --generations must be >= 1, --duration > 0, --starts >= 0")
    if any(k != "half" and not (k.isdigit() and int(k) >= 1) for k in a.agents_per_process):
        p.error(f"--agents-per-process: expected integers >= 1 or 'half', got {' '.join(a.agents_per_process)}")
    if a.starts:
        starts(a)
        return 0
    rows = sweep(a)
    print()
    print(table([h for _, h in COLUMNS], [[cell(r.get(k)) for k, _ in COLUMNS] for r in rows if "failed" not in r]))
    for r in rows:
        if "failed" in r:
            print(f"failed: {r['runtime']} {r['graph']} N={r['robots']} {r['topology']}: {r['failed']}")
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        keys = [k for k, _ in COLUMNS] + sorted({k for r in rows for k in r} - {k for k, _ in COLUMNS})
        with open(a.out / "scale.csv", "w", newline="") as f:
            w = csv.DictWriter(f, keys)
            w.writeheader()
            w.writerows(rows)
        plot(rows, a.out / "scale.png")
        print(f"wrote {a.out / 'scale.csv'} and {a.out / 'scale.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
