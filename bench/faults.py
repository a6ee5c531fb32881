#!/usr/bin/env python3
"""Fault sweep: run a scenario over a grid of link drop rates, delays and seeds, in
parallel, and tabulate and plot how tracking (e_T), formation (e_F) and the control-step
time degrade.

  python bench/faults.py                                   in-process, async, ~1 min on 2 cores
  python bench/faults.py ring5 --drops 0 0.2 --delays 0 5 --seeds 0 1 2 --duration 30
  python bench/faults.py --runtime distributed --mode sync --drops 0 0.3 --delays 0 2

Every drop x delay x seed is one run, in its own folder OUT/runs/drop<d>-delay<ms>-seed<s>/
(its metrics.csv and summary.json). OUT (--out, default runs/sweep-<timestamp>/) gets:

  sweep.csv  one row per run: drop, delay_ms, seed, status, e_T_mean_last_half,
             e_F_mean_last_half, e_F_max [m], step_time_median_ms, dropped, missed, late
             (messages, summed over links), wall_s (the run's whole wall time, start-up
             included), run_dir, error
  sweep.md   a Markdown table per (drop, delay): mean and std over the seeds (sample std,
             ddof 1; '-' for a single run) of e_T, e_F and the step time; failed runs left out
  sweep.png  e_T, e_F and step time against the drop rate, one line per delay, error bars
             one std over the seeds (1200 x 400 pixels)

The in-process runtime turns a delay into whole generations of lag (scenario
network.generation_time, 0.5 ms by default), so delays only matter there in async mode,
the default; in sync mode the receiver waits for every delayed particle. The distributed
runtime really waits on the wire; each of its runs is already several processes, hence
--jobs 1 by default.

Exit status: 0 every run succeeded, 1 some run failed (reported, its row marked
status=failed, the sweep goes on), 2 bad flag or scenario, 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
import os
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from broker_free_sim import scenario as scenario_mod  # noqa: E402
from broker_free_sim.validation import ScenarioError  # noqa: E402
from runtime.cli import default_out_dir  # noqa: E402

PROG = "faults.py"
RUNTIMES = ("inprocess", "distributed")
SWEEP_MODES = ("sync", "async")  # realtime runs on the wall clock: not a like-for-like sweep
CSV_HEADER = ("drop", "delay_ms", "seed", "status", "e_T_mean_last_half", "e_F_mean_last_half", "e_F_max",
              "step_time_median_ms", "dropped", "missed", "late", "wall_s", "run_dir", "error")
FIGSIZE = (12.0, 4.0)  # inches
DPI = 100  # -> 1200 x 400 pixels
FLAG_OF_FIELD = {"duration": "duration", "swarm.particles": "particles", "swarm.generations": "generations",
                 "network.faults.drop": "drops", "network.faults.delay": "delays", "seed": "seeds",
                 "network.mode": "mode"}


@dataclass(frozen=True)
class Point:
    """One run of the grid."""

    drop: float
    delay_ms: float
    seed: int

    @property
    def name(self) -> str:
        return f"drop{self.drop:g}-delay{self.delay_ms:g}-seed{self.seed}"

    def describe(self) -> str:
        return f"drop {self.drop:g} delay {self.delay_ms:g} ms seed {self.seed}"


# ---------------------------------------------------------------- command line


def _number(kind, check, what):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}")
        if not check(v):
            raise argparse.ArgumentTypeError(f"got {text}, expected {what}")
        return v
    return parse


probability = _number(float, lambda v: 0.0 <= v <= 1.0, "a probability in [0, 1]")
non_negative = _number(float, lambda v: math.isfinite(v) and v >= 0.0, "a number >= 0")
seed_value = _number(int, lambda v: v >= 0, "an integer >= 0")
positive = _number(float, lambda v: math.isfinite(v) and v > 0.0, "a number > 0")
count = _number(int, lambda v: v >= 1, "an integer >= 1")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML file or a name in scenarios/ (default: paper_triangle)")
    g = p.add_argument_group("the grid (every drop x delay x seed is one run)")
    g.add_argument("--drops", type=probability, nargs="+", default=[0.0, 0.1, 0.3, 0.5], metavar="P",
                   help="loss probabilities per robot-to-robot message, each in [0, 1] (default 0 0.1 0.3 0.5)")
    g.add_argument("--delays", type=non_negative, nargs="+", default=[0.0, 2.0, 5.0], metavar="MS",
                   help="fixed link delays, ms, each >= 0 (default 0 2 5)")
    g.add_argument("--seeds", type=seed_value, nargs="+", default=[0, 1, 2], metavar="SEED",
                   help="run seeds, each an integer >= 0 (default 0 1 2)")
    r = p.add_argument_group("every run")
    r.add_argument("--runtime", choices=RUNTIMES, default="inprocess",
                   help="inprocess (one process per run) or distributed (Zenoh peer processes); "
                        "default inprocess")
    r.add_argument("--mode", choices=SWEEP_MODES, default="async",
                   help="exchange mode: sync waits for every neighbour's particle, async never "
                        "waits (default async, so that in-process delays become generations of lag)")
    r.add_argument("--duration", type=positive, default=20.0, metavar="S",
                   help="simulated seconds per run (default 20)")
    r.add_argument("--particles", type=count, default=50, metavar="N", help="particles per swarm (default 50)")
    r.add_argument("--generations", type=count, default=50, metavar="N",
                   help="PSO generations per control step (default 50)")
    o = p.add_argument_group("execution and output")
    o.add_argument("--jobs", type=count, default=None, metavar="J",
                   help=f"runs at once, >= 1 (default: the number of cores, {os.cpu_count()}, in-process; "
                        "1 distributed, each run being several processes already)")
    o.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default runs/sweep-<timestamp>/)")
    return p


def unique(values: list) -> list:
    return list(dict.fromkeys(values))


def grid(drops, delays, seeds) -> list[Point]:
    return [Point(d, ms, s) for d in unique(drops) for ms in unique(delays) for s in unique(seeds)]


def load_scenarios(args, points: list[Point]) -> dict[Point, dict]:
    """Each point's validated scenario tables (Scenario.source); ScenarioError on a bad one."""
    common = {"duration": args.duration, "swarm.particles": args.particles, "swarm.generations": args.generations,
              "network.mode": args.mode}
    sources = {}
    for pt in points:
        sc = scenario_mod.load(args.scenario, {**common, "seed": pt.seed, "network.faults.drop": pt.drop,
                                               "network.faults.delay": pt.delay_ms / 1000.0})
        sources[pt] = sc.source
    return sources


# ---------------------------------------------------------------- one run (in a worker process)


def run_point(source: dict, runtime: str, point: Point, run_dir: str) -> dict:
    """Run one grid point into run_dir; its sweep.csv row. Never raises for a failed run."""
    t0 = time.perf_counter()
    out = Path(run_dir)
    row = {"drop": point.drop, "delay_ms": point.delay_ms, "seed": point.seed, "status": "ok",
           "run_dir": run_dir, "error": ""}
    try:
        sc = scenario_mod.from_dict(source)
        if runtime == "inprocess":
            from runtime.inprocess import run_inprocess
            summary = run_inprocess(sc, out, quiet=True, record=None, plots=False)
        else:
            from runtime.launcher import run_distributed
            status = run_distributed(sc, out, quiet=True, record=None)
            if status != 0:
                raise RuntimeError(f"distributed run ended with status {status}")
            summary = json.loads((out / "summary.json").read_text())
        row.update(figures(summary))
    except Exception as e:  # reported in the row; the sweep goes on
        traceback.print_exc(file=sys.stderr)
        row.update(status="failed", error=f"{type(e).__name__}: {e}")
    row["wall_s"] = time.perf_counter() - t0
    return row


def figures(summary: dict) -> dict:
    """The sweep's figures of one run's summary.json."""
    msgs = summary.get("messages", {})
    return {"e_T_mean_last_half": summary["tracking_error"]["mean_last_half"],
            "e_F_mean_last_half": summary["formation_error"]["mean_last_half"],
            "e_F_max": summary["formation_error"]["max"],
            "step_time_median_ms": summary["step_time_ms"]["median"],
            "dropped": msgs.get("dropped"), "missed": msgs.get("missed"), "late": msgs.get("late")}


def failed_row(point: Point, run_dir: Path, error: str) -> dict:
    return {"drop": point.drop, "delay_ms": point.delay_ms, "seed": point.seed, "status": "failed",
            "run_dir": str(run_dir), "error": error}


# ---------------------------------------------------------------- outputs


def _cell(v) -> str:
    if v is None:
        return ""
    return repr(v) if isinstance(v, float) else str(v)


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_HEADER)
        for row in rows:
            w.writerow([_cell(row.get(k)) for k in CSV_HEADER])


def aggregate(rows: list[dict]) -> list[dict]:
    """Per (drop, delay): the runs, the successful ones, and mean and std of each figure."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        groups.setdefault((row["drop"], row["delay_ms"]), []).append(row)
    out = []
    for (drop, delay), rs in groups.items():
        ok = [r for r in rs if r["status"] == "ok"]
        agg = {"drop": drop, "delay_ms": delay, "runs": len(rs), "ok": len(ok)}
        for key in ("e_T_mean_last_half", "e_F_mean_last_half", "step_time_median_ms"):
            x = np.array([r[key] for r in ok if r.get(key) is not None], dtype=float)
            agg[key] = (float(x.mean()) if x.size else math.nan,
                        float(x.std(ddof=1)) if x.size > 1 else math.nan)
        out.append(agg)
    return out


def write_markdown(path: Path, aggs: list[dict], about: str) -> None:
    def f(v, digits):
        return "-" if math.isnan(v) else f"{v:.{digits}f}"

    lines = [f"# Fault sweep: {about}", "",
             "Mean and std over seeds (failed runs left out). e_T, e_F: mean over the last half of "
             "each run [m]; step: median control-step time [ms].", "",
             "| drop | delay ms | runs ok | e_T mean | e_T std | e_F mean | e_F std | step ms mean | step ms std |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for a in aggs:
        (et, et_s), (ef, ef_s), (st, st_s) = (a["e_T_mean_last_half"], a["e_F_mean_last_half"],
                                              a["step_time_median_ms"])
        lines.append(f"| {a['drop']:g} | {a['delay_ms']:g} | {a['ok']}/{a['runs']} | {f(et, 4)} | {f(et_s, 4)} "
                     f"| {f(ef, 4)} | {f(ef_s, 4)} | {f(st, 2)} | {f(st_s, 2)} |")
    path.write_text("\n".join(lines) + "\n")


def write_plot(path: Path, aggs: list[dict], about: str) -> None:
    from matplotlib.figure import Figure  # the Agg canvas, no pyplot state

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    axes = fig.subplots(1, 3)
    panels = (("e_T_mean_last_half", "e_T, mean of last half [m]"),
              ("e_F_mean_last_half", "e_F, mean of last half [m]"),
              ("step_time_median_ms", "control step, median [ms]"))
    delays = unique([a["delay_ms"] for a in aggs])
    for ax, (key, label) in zip(axes, panels):
        for delay in delays:
            pts = sorted((a["drop"], *a[key]) for a in aggs if a["delay_ms"] == delay)
            x, y, err = (np.array(c, dtype=float) for c in zip(*pts))
            ax.errorbar(x, y, yerr=np.nan_to_num(err), marker="o", capsize=3, label=f"delay {delay:g} ms")
        ax.set_xlabel("drop probability")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize="small")
    fig.suptitle(about, fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)


def write_outputs(out: Path, rows: list[dict], about: str) -> None:
    write_csv(out / "sweep.csv", rows)
    aggs = aggregate(rows)
    write_markdown(out / "sweep.md", aggs, about)
    try:
        write_plot(out / "sweep.png", aggs, about)
    except Exception as e:  # the figures are in sweep.csv and sweep.md already
        print(f"{PROG}: warning: could not draw sweep.png: {e}", file=sys.stderr)


# ---------------------------------------------------------------- the sweep


def sweep(args, points: list[Point], sources: dict, out: Path, jobs: int) -> dict[Point, dict]:
    """Run every point in a spawn-context process pool; rows by point as they finish."""
    rows: dict[Point, dict] = {}
    n = len(points)
    with ProcessPoolExecutor(max_workers=min(jobs, n), mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_point, sources[pt], args.runtime, pt, str(out / "runs" / pt.name)): pt
                   for pt in points}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    pt = futures[fut]
                    try:
                        row = fut.result()
                    except BrokenProcessPool as e:  # a worker died: this and every later run fail
                        row = failed_row(pt, out / "runs" / pt.name, f"worker process died ({e})")
                    rows[pt] = row
                    report(len(rows), n, pt, row)
                write_csv(out / "sweep.csv", [rows[p] for p in points if p in rows])  # partial results so far
        except KeyboardInterrupt:
            for fut in pending:
                fut.cancel()
            raise
    return rows


def report(i: int, n: int, pt: Point, row: dict) -> None:
    width = len(str(n))
    if row["status"] == "ok":
        e_f = row["e_F_mean_last_half"]
        what = f"e_F {e_f:.4f} m" if e_f is not None else "e_F -"
    else:
        what = f"FAILED: {row['error']}"
    wall = f"{row['wall_s']:.1f} s" if "wall_s" in row else "-"
    print(f"[{i:>{width}}/{n}] {pt.describe()}: {what}, wall {wall}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    jobs = args.jobs or (1 if args.runtime == "distributed" else (os.cpu_count() or 1))
    points = grid(args.drops, args.delays, args.seeds)
    try:
        sources = load_scenarios(args, points)
    except ScenarioError as e:
        flag = FLAG_OF_FIELD.get(e.field)
        print(f"{PROG}: error: {e}" + (f" (set by --{flag})" if flag else ""), file=sys.stderr)
        return 2
    sc = scenario_mod.from_dict(next(iter(sources.values())))
    about = (f"{sc.name}, {args.runtime}, {args.mode} mode, {sc.robots} robots, {args.duration:g} s, "
             f"{args.particles} particles x {args.generations} generations, "
             f"seeds {' '.join(map(str, unique(args.seeds)))}")
    out = args.out or default_out_dir("sweep")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    print(f"{PROG}: {len(points)} runs ({about}), {min(jobs, len(points))} at a time, into {out}",
          file=sys.stderr, flush=True)
    if args.runtime == "inprocess":
        from runtime.roles import warm_up
        warm_up(sc)  # compile the numba kernels once, here; the workers load them from the cache
    t0 = time.perf_counter()
    try:
        rows = sweep(args, points, sources, out, jobs)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; the finished runs are in {out / 'sweep.csv'}", file=sys.stderr)
        return 130
    ordered = [rows[p] for p in points]
    write_outputs(out, ordered, about)
    failed = [r for r in ordered if r["status"] != "ok"]
    print(f"{PROG}: {len(points)} runs in {time.perf_counter() - t0:.1f} s, {len(failed)} failed; "
          f"{out / 'sweep.csv'}, sweep.md, sweep.png", file=sys.stderr)
    print((out / "sweep.md").read_text())
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
