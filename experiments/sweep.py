#!/usr/bin/env python3
"""Sweep: run a scenario over a grid of communication and swarm settings and several
seeds, in parallel, and report per grid cell the mean and a 95 % confidence interval
over the seeds of the tracking error, the formation error, the closed-loop cost, the
prediction error and the control-step time.

  formation-mpc sweep                                         drops 0-0.9, paper_tuned, 5 seeds
  formation-mpc sweep --grid drop=0,0.3,0.6,0.9 --grid delay=0,5 --mode async
  formation-mpc sweep --grid exchange-every=1,2,5,10,25,100 --runtime distributed
  formation-mpc sweep ring5_tuned --grid particles=20,50,100 --duration 30 --seeds 0 1 2 3 4 5 6 7
  formation-mpc sweep paper_tuned --grid drop=0,0.5 --scheduler tcp://10.0.0.5:8786    on a Dask cluster

A grid axis is any numeric or named scenario flag of formation-mpc run, by its name: drop, delay,
jitter, burst (P_ENTER:P_EXIT), exchange-every, particles, generations, ..., controller,
first-step, neighbour-seeds, ... (see formation-mpc run --help); several --grid axes make
their product. Every other scenario flag of
formation-mpc run (--duration, --mode, --particles, ...) sets all runs. Every cell x seed is one
run in OUT/runs/<cell>-seed<s>/ (its metrics.csv, summary.json). OUT (--out, default
runs/sweep-<timestamp>/) gets:

  runs.csv   one row per run: the axes, seed, status, its figures (below), wall_s, attempts,
             run_dir, error
  sweep.csv  one row per cell: the axes, runs ok, then for each figure its mean and ci95
             (the half-width of the 95 % confidence interval of the mean: Student's t over
             the seeds, t(0.975, n-1) s / sqrt(n); empty for a single run)
  sweep.md   the same as a Markdown table, mean +- ci95
  sweep.png  each figure against the first axis, one line per value of the second, error
             bars the 95 % intervals

Figures: e_T, e_F, closed_loop_cost, prediction_error (each the mean over the second half
of a run, in m, m, cost units, m), missed (the share of exchange rounds that went on
without a newer particle from a neighbour, over every link), step_ms (median control-step time), rounds (best
messages a robot sends per control step: G/K + 1 with K = exchange-every), kbit_s (the
mean load offered to a link, over the links), generations_run (per agent and tick: fewer
than G where the compute budget stopped the swarm); with bodies or obstacles, the run's
smallest separation and clearance, its collisions and its time below the safety distance
(below_s), and whether it completed (completed: 1 if every robot ended within
safety.complete_within of its slot, so that a cell's mean is its completion rate),
complete_s (the time from which they stayed there, over the runs that completed) and
deadlocked_s (docs/completion.md). sweep.md and sweep.png show the figures some run has.

Where the runs execute: by default a pool of processes on this machine (--jobs at once);
with --scheduler, the workers of a running Dask cluster (`dask scheduler`, `dask worker
ADDRESS` on each machine, formation-mpc installed on each; every run's folder is written on
the worker that ran it, at the same path). runs.csv is the same either way. A run that
fails, or whose worker dies, is tried once more (attempts 2); then its row is marked
failed and the sweep goes on. The progress bar counts the runs done, failed and remaining.

Exit status: 0 every run succeeded, 1 some run failed (its row marked failed, the sweep
goes on) or the cluster could not be reached, 2 bad flag, grid value or scenario (named),
130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np


from experiments import dispatch
from broker_free_sim import scenario as scenario_mod
from broker_free_sim.validation import ScenarioError
from runtime import cli

PROG = "formation-mpc sweep"
RUNTIMES = ("inprocess", "distributed")
FIGURES = ("e_T", "e_F", "closed_loop_cost", "prediction_error", "missed", "step_ms", "rounds", "kbit_s",
           "generations_run", "age_rounds", "burst_max", "min_separation", "min_clearance", "collisions", "below_s",
           "completed", "complete_s", "deadlocked_s")
UNITS = {"e_T": "m", "e_F": "m", "closed_loop_cost": "", "prediction_error": "m", "missed": "", "step_ms": "ms",
         "rounds": "", "kbit_s": "kbit/s", "generations_run": "", "min_separation": "m", "min_clearance": "m",
         "collisions": "", "below_s": "s", "age_rounds": "rounds", "burst_max": "rounds", "completed": "",
         "complete_s": "s", "deadlocked_s": "s"}
AXES = {f.name: f for f in cli.FLAGS
        if (f.type in (int, float) or f.choices) and f.const is None and f.field != "seed"}
FIGSIZE, DPI = (16.0, 12.0), 100  # -> 1600 x 1200 pixels


class SweepError(ValueError):
    """A bad grid value or flag: exit status 2, with this message."""


@dataclass(frozen=True)
class Axis:
    """One --grid axis: a scenario flag and its values (flag units)."""

    flag: cli.Flag
    values: tuple

    def label(self, value) -> str:
        return f"{self.flag.name}={format_value(value)}"


def format_value(value) -> str:
    if isinstance(value, str):
        return value
    return ":".join(f"{v:g}" for v in value) if isinstance(value, tuple) else f"{value:g}"


def parse_value(flag: cli.Flag, text: str):
    """One value of an axis as --grid takes it and runs.csv writes it (format_value): '0.3',
    'random', '0.05:0.5' for a pair; ValueError if it is none."""
    return tuple(flag.type(x) for x in text.split(":")) if flag.nargs else flag.type(text)


def value_kind(flag: cli.Flag) -> str:
    """What parse_value takes, for an error: 'float', 'int', 'P:Q pairs'."""
    return "P:Q pairs" if flag.nargs else flag.type.__name__


def parse_axis(text: str) -> Axis:
    """'drop=0,0.3' -> Axis; argparse turns a ValueError into exit status 2 naming --grid."""
    name, eq, values = text.partition("=")
    flag = AXES.get(name.strip())
    if not eq or flag is None:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=V1,V2,... with NAME one of {', '.join(AXES)}")
    try:
        parsed = tuple(parse_value(flag, v) for v in values.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {name} takes {value_kind(flag)} values, comma-separated") from None
    if flag.choices and any(v not in flag.choices for v in parsed):
        raise argparse.ArgumentTypeError(f"{text!r}: {name} takes {', '.join(flag.choices)}")
    if flag.nargs and any(len(v) != flag.nargs for v in parsed):
        raise argparse.ArgumentTypeError(f"{text!r}: each {name} value is {flag.nargs} numbers joined by ':'")
    return Axis(flag, tuple(dict.fromkeys(parsed)))


@dataclass(frozen=True)
class Point:
    """One run: a cell of the grid (axis values, flag units) and a seed."""

    cell: tuple
    seed: int

    def name(self, axes) -> str:
        return "-".join(a.label(v) for a, v in zip(axes, self.cell)).replace("=", "") + f"-seed{self.seed}"


# ---------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="paper_tuned",
                   help="scenario TOML file or a name in scenarios/ (default: paper_tuned, which converges)")
    g = p.add_argument_group("the grid (every cell x seed is one run)")
    g.add_argument("--grid", type=parse_axis, action="append", metavar="NAME=V1,V2,...",
                   help="an axis: a numeric or named scenario flag and its values; repeat for a product "
                        "(default: drop=0,0.3,0.6,0.9)")
    seeds = g.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], metavar="SEED",
                       help="run seeds (default 0 1 2 3 4); at least 2 for an interval")
    seeds.add_argument("--seed-count", type=int, metavar="N", help="seeds 0 to N - 1 (e.g. 40)")
    r = p.add_argument_group("every run")
    r.add_argument("--runtime", choices=RUNTIMES, default="inprocess",
                   help="inprocess (one process per run) or distributed (Zenoh peer processes); default inprocess")
    o = p.add_argument_group("execution and output")
    o.add_argument("--jobs", type=int, default=None, metavar="J",
                   help=f"runs at once on this machine (default: the number of cores, {os.cpu_count()}, in-process; "
                        "1 distributed, each run being several processes already)")
    o.add_argument("--scheduler", type=scheduler_address, default=None, metavar="ADDRESS",
                   help="send the runs to the Dask cluster of this scheduler, e.g. tcp://10.0.0.5:8786 (its workers "
                        "run as many at once as they have threads; needs formation-mpc[dask]); default: a pool of "
                        "processes here")
    o.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (default runs/sweep-<timestamp>/)")
    o.add_argument("--baseline", action="append", default=None, metavar="NAME=VALUE",
                   help="compare every cell against the cell with this axis at this value (experiments/compare.py: "
                        "differences with 95 %% intervals, Welch's p, seeds for significance) into compare.md")
    cli.add_scenario_flags(p)
    p.set_defaults(duration=20.0)
    return p


def scenarios(args, axes, points) -> dict:
    """Each point's validated scenario tables; SweepError naming the flag or the grid value."""
    fixed = cli.overrides(args)
    sources = {}
    for pt in points:
        ov = {**fixed, "seed": pt.seed}
        for axis, value in zip(axes, pt.cell):
            ov[axis.flag.field] = axis.flag.to_field(list(value) if isinstance(value, tuple) else value)
        try:
            sources[pt] = scenario_mod.load(args.scenario, ov).source
        except ScenarioError as e:
            axis = next((a for a in axes if cli.flag_of(e.field) is a.flag), None)
            where = f"--grid {axis.label(pt.cell[axes.index(axis)])}: " if axis else ""
            raise SweepError(where + cli.describe(e, args)) from None
    return sources


# ---------------------------------------------------------------- one run (in a worker process)


def run_point(source: dict, runtime: str, run_dir: str, threads: int = 1) -> dict:
    """Run one point into run_dir; its figures, or status 'failed' and the error. Never raises.
    threads: an in-process run's share of the cores (the other runs at once have theirs)."""
    t0 = time.perf_counter()
    out = Path(run_dir)
    row = {"status": "ok", "run_dir": run_dir, "error": ""}
    try:
        sc = scenario_mod.from_dict(source)
        if runtime == "inprocess":
            from agents.team import use_threads
            from runtime.inprocess import run_inprocess
            use_threads(threads)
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
    ticks, robots = summary["ticks"], summary["robots"]
    return {"e_T": summary["tracking_error"]["mean_last_half"], "e_F": summary["formation_error"]["mean_last_half"],
            "closed_loop_cost": summary["closed_loop_cost"]["mean_last_half"],
            "prediction_error": summary["prediction_error"]["mean_last_half"],
            "step_ms": summary["step_time_ms"]["median"],
            "rounds": summary["messages"]["sent"] / (ticks * robots) if ticks else None,
            "kbit_s": _mean([link["kbit_s"] for link in summary["messages"]["links"].values()]),
            "missed": missed_share(summary),
            "generations_run": summary["generations"]["mean"] if "generations" in summary else None,
            **staleness_figures(summary.get("trace")),
            **safety_figures(summary.get("safety")), **completion_figures(summary)}


def staleness_figures(trace: dict | None) -> dict:
    """What the run's trace shows of its links, team-wide (runtime/trace_stats.py): the mean
    age in rounds of the plans held, and the longest burst of rounds with nothing new
    (distributed runs only: an in-process run writes no trace)."""
    team = (trace or {}).get("team")
    if not team:
        return {}
    return {"age_rounds": team["age_rounds"]["mean"], "burst_max": team["bursts"]["max"]}


def safety_figures(safety: dict | None) -> dict:
    """The run's smallest separation and clearance, its collisions, its time below the
    safety distance (none without bodies or obstacles)."""
    if safety is None:
        return {}
    return {"min_separation": safety["min_separation"], "min_clearance": safety["min_clearance"],
            "collisions": safety["collisions"], "below_s": safety["time_below_s"]}


def completion_figures(summary: dict) -> dict:
    """Whether the run completed (1 or 0: a cell's mean is its completion rate), its time
    to completion (none where it did not complete) and its deadlocked time
    (broker_free_sim/completion.py); like the safety figures, only of a run with bodies or
    obstacles (and none of a summary written before they were)."""
    completion = summary.get("completion")
    if summary.get("safety") is None or completion is None:
        return {}
    return {"completed": int(completion["completed"]), "complete_s": completion["time_s"],
            "deadlocked_s": completion["deadlocked_s"]}


def missed_share(summary: dict) -> float | None:
    """The share of exchange rounds, over every link, that went on without a newer particle
    from the neighbour: its missed count over the rounds its receiver took (every best a
    robot sends but its final ones)."""
    m, ticks = summary["messages"], summary["ticks"]
    sent = {name.split("->")[0]: link["sent"] for name, link in m["links"].items()}
    takes = sum(sent.get(name.split("->")[1], 0) - ticks for name in m["links"])
    return m["missed"] / takes if takes > 0 else None


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


# ---------------------------------------------------------------- statistics and outputs


def mean_and_var(x: np.ndarray) -> tuple[float, float]:
    """The mean and the sample variance (ddof 1) of x (at least 2 values); equal values have
    none (the float sum would leave ~1e-15 of it, and a spread where there is none)."""
    if np.all(x == x[0]):
        return float(x[0]), 0.0
    return float(x.mean()), float(x.var(ddof=1))


def interval(values) -> tuple[float, float | None]:
    """Mean and the half-width of its 95 % confidence interval (Student's t; None for n < 2)."""
    from scipy.stats import t
    x = np.asarray([v for v in values if v is not None], float)
    if x.size == 0:
        return math.nan, None
    if x.size < 2:
        return float(x.mean()), None
    mean, var = mean_and_var(x)
    return mean, float(t.ppf(0.975, x.size - 1) * math.sqrt(var) / math.sqrt(x.size))


def aggregate(axes, points, rows) -> list[dict]:
    """Per cell: its axis values, the runs and those that succeeded, mean and ci95 of each figure."""
    cells = []
    for cell in dict.fromkeys(pt.cell for pt in points):
        runs = [rows[pt] for pt in points if pt.cell == cell]
        ok = [r for r in runs if r["status"] == "ok"]
        agg = {"cell": cell, "runs": len(runs), "ok": len(ok)}
        for name in FIGURES:
            agg[name] = interval([r.get(name) for r in ok])
        cells.append(agg)
    return cells


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return repr(v) if isinstance(v, float) else str(v)


def write_runs(path: Path, axes, points, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([a.flag.name for a in axes] + ["seed", "status", *FIGURES, "wall_s", "attempts", "run_dir", "error"])
        for pt in points:
            if pt in rows:
                r = rows[pt]
                w.writerow([format_value(v) for v in pt.cell] + [pt.seed, r["status"]]
                           + [_cell(r.get(k)) for k in (*FIGURES, "wall_s", "attempts", "run_dir", "error")])


def read_runs(folder: Path) -> tuple[list[str], list[dict]]:
    """The axes (their names) and the successful rows of a sweep's runs.csv (write_runs), the
    axis values as format_value wrote them; SweepError for a folder without a readable one."""
    path = Path(folder) / "runs.csv"
    if not path.is_file():
        raise SweepError(f"{folder}: no runs.csv (is this the output folder of experiments/sweep.py?)")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        rows = [r for r in reader if r.get("status") == "ok"]
    if "seed" not in header:
        raise SweepError(f"{path}: no seed column")
    twice = sorted({h for h in header if header.count(h) > 1})
    if twice:  # an axis named like a figure (older sweeps: generations): its cells cannot be told
        raise SweepError(f"{path}: column(s) {', '.join(twice)} given twice")
    return header[:header.index("seed")], rows


def write_cells(path: Path, axes, cells) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([a.flag.name for a in axes] + ["runs", "ok"] + [f"{n}_{s}" for n in FIGURES for s in ("mean", "ci95")])
        for c in cells:
            w.writerow([format_value(v) for v in c["cell"]] + [c["runs"], c["ok"]]
                       + [_cell(x) for n in FIGURES for x in c[n]])


def _pm(mean, ci) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.3g}" + ("" if ci is None else f" ± {ci:.2g}")


def shown(cells) -> list[str]:
    """The figures some cell has a value of (sweep.md and sweep.png leave the rest out: the
    safety figures of a run without bodies, the generations of a central controller)."""
    return [n for n in FIGURES if any(not math.isnan(c[n][0]) for c in cells)]


def write_markdown(path: Path, axes, cells, about: str) -> None:
    names = shown(cells)
    heads = [f"{n} [{UNITS[n]}]" if UNITS[n] else n for n in names]
    lines = [f"# Sweep: {about}", "",
             "Mean ± half-width of the 95 % confidence interval over the seeds (Student's t); failed runs left out. "
             "e_T, e_F, closed_loop_cost, prediction_error: means over the second half of each run; missed: the share "
             "of exchange rounds without a newer particle from a neighbour; step_ms: median control-step time; rounds: "
             "best messages per robot and control step; kbit_s: the mean load offered to a link; generations_run: per "
             "agent and tick" + ("; min_separation, min_clearance: the smallest of the run; collisions: per run; "
                                 "below_s: time below the safety distance" if "collisions" in names else "")
             + ("; completed: the share of runs that ended with every robot at its slot; complete_s: the time to "
                "completion, over the runs that completed; deadlocked_s: time at a standstill short of the slots"
                if "completed" in names else "") + ".", "",
             "| " + " | ".join([a.flag.name for a in axes] + ["runs ok"] + heads) + " |",
             "|" + "---:|" * (len(axes) + 1 + len(names))]
    for c in cells:
        lines.append("| " + " | ".join([format_value(v) for v in c["cell"]] + [f"{c['ok']}/{c['runs']}"]
                                       + [_pm(*c[n]) for n in names]) + " |")
    path.write_text("\n".join(lines) + "\n")


def write_plot(path: Path, axes, cells, about: str) -> None:
    from matplotlib.figure import Figure  # the Agg canvas, no pyplot state

    names = shown(cells)
    rows = max(1, math.ceil(len(names) / 3))
    fig = Figure(figsize=(FIGSIZE[0], FIGSIZE[1] * rows / 3), dpi=DPI)
    panels = np.atleast_1d(fig.subplots(rows, 3)).ravel()
    for ax in panels[len(names):]:
        ax.set_visible(False)
    first, rest = axes[0], axes[1:]
    groups = dict.fromkeys(c["cell"][1:] for c in cells)
    if first.flag.choices:  # a named setting: its values side by side, in the order given
        x_of = first.values.index
    else:
        x_of = (lambda v: v[0]) if first.flag.nargs else (lambda v: v)
    xs = [x_of(v) for v in first.values]
    for ax, name in zip(panels, names):
        for group in groups:
            pts = [(x_of(c["cell"][0]), *c[name]) for c in cells if c["cell"][1:] == group]
            x, y, err = (np.array([np.nan if v is None else v for v in col], float) for col in zip(*pts))
            label = ", ".join(a.label(v) for a, v in zip(rest, group)) or None
            ax.errorbar(x, y, yerr=np.nan_to_num(err), marker="o", capsize=3, label=label)
        ax.set_xlabel(first.flag.name + (" (P_ENTER)" if first.flag.nargs else ""))
        ax.set_ylabel(f"{name} [{UNITS[name]}]" if UNITS[name] else name)
        if first.flag.choices:
            ax.set_xticks(xs, first.values)
            ax.set_xlim(-0.5, len(xs) - 0.5)
        elif min(xs) > 0 and max(xs) / min(xs) >= 10:
            ax.set_xscale("log")
        finite = [c[name][0] for c in cells if c[name][0] > 0]
        if name in ("e_T", "e_F", "closed_loop_cost", "prediction_error", "kbit_s") and finite and max(finite) / min(finite) >= 10:
            ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    if rest:
        panels[0].legend(fontsize="small")
    fig.suptitle(about + "\nmean and 95 % confidence interval over the seeds", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)


def write_outputs(out: Path, axes, points, rows, about: str) -> list[dict]:
    write_runs(out / "runs.csv", axes, points, rows)
    cells = aggregate(axes, points, rows)
    write_cells(out / "sweep.csv", axes, cells)
    write_markdown(out / "sweep.md", axes, cells, about)
    try:
        write_plot(out / "sweep.png", axes, cells, about)
    except Exception as e:  # the figures are in sweep.csv and sweep.md already
        print(f"{PROG}: warning: could not draw sweep.png: {e}", file=sys.stderr)
    return cells


# ---------------------------------------------------------------- the sweep


def sweep(args, axes, points, sources, out: Path, jobs: int, client=None) -> dict:
    """Run every point, on the Dask cluster of `client` or in a spawn-context process pool;
    rows by point as they finish (experiments/dispatch.py: a failed run is tried twice)."""
    rows: dict[Point, dict] = {}
    progress = cli.Progress(len(points), label=PROG)
    run_dirs = {pt: str(out / "runs" / pt.name(axes)) for pt in points}
    workers = min(jobs, len(points))
    threads = 1 if client is not None else dispatch.threads_per_run(workers)  # a Dask worker runs tasks side by side
    work = [dispatch.Job(pt, (sources[pt], args.runtime, run_dirs[pt], threads)) for pt in points]

    def retry(pt, row):
        if not progress.enabled:
            print(f"{PROG}: {point_label(axes, pt)} failed ({row['error']}): trying it once more", file=sys.stderr,
                  flush=True)
    finished = (dispatch.on_dask(client, run_point, work, retry) if client is not None
                else dispatch.on_pool(run_point, work, workers, retry))
    try:
        with contextlib.closing(finished):
            for pt, row in finished:
                rows[pt] = {"run_dir": run_dirs[pt], "wall_s": None, **row}
                report(rows, len(points), axes, pt, progress)
                write_runs(out / "runs.csv", axes, points, rows)  # partial results so far
    finally:
        progress.close()
    return rows


def point_label(axes, pt: Point) -> str:
    return f"{', '.join(a.label(v) for a, v in zip(axes, pt.cell))} seed {pt.seed}".lstrip(", ")


def report(rows: dict, n: int, axes, pt: Point, progress: cli.Progress) -> None:
    """The bar (or, off a terminal, a line) after a run: runs done, failed, remaining, and this one."""
    row = rows[pt]
    failed = sum(r["status"] != "ok" for r in rows.values())
    what = f"e_F {row['e_F']:.3g} m" if row["status"] == "ok" else f"FAILED: {row['error']}"
    wall = "" if row["wall_s"] is None else f", wall {row['wall_s']:.1f} s"
    tries = f", {row['attempts']} attempts" if row.get("attempts", 1) > 1 else ""
    counts = f"done {len(rows) - failed}, failed {failed}, remaining {n - len(rows)}"
    text = f"{point_label(axes, pt)}: {what}{wall}{tries}"
    if progress.enabled:
        progress.update(len(rows), f"{counts} | {text}")
    else:
        print(f"[{len(rows):>{len(str(n))}}/{n}] {counts}: {text}", file=sys.stderr, flush=True)


def scheduler_address(text: str) -> str:
    try:
        return dispatch.scheduler_address(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    axes = args.grid or [parse_axis("drop=0,0.3,0.6,0.9")]
    names = [a.flag.name for a in axes]
    if len(set(names)) != len(names):
        parser.error(f"--grid: an axis given twice ({', '.join(names)})")
    for a in axes:
        if getattr(args, a.flag.dest) is not None:
            parser.error(f"--{a.flag.name} is a grid axis: give it either as --grid or as a flag")
    if args.jobs is not None and args.jobs < 1:
        parser.error("--jobs must be >= 1")
    if args.scheduler and args.jobs is not None:
        parser.error("--jobs goes with the pool on this machine: a Dask cluster (--scheduler) runs as many at once "
                     "as its workers have threads")
    if args.scheduler and args.runtime == "distributed":
        parser.error("--scheduler runs in-process runs: a distributed run forks its roles and handles signals, which "
                     "a Dask worker's task thread may not (drop --scheduler to sweep it on this machine)")
    if args.seed_count is not None:
        if args.seed_count < 1:
            parser.error("--seed-count must be >= 1")
        args.seeds = list(range(args.seed_count))
    if min(args.seeds) < 0:
        parser.error("--seeds must be >= 0")
    if args.runtime == "inprocess" and args.mode not in (None, "sync"):
        parser.error(f"--mode {args.mode} runs on the wall clock: add --runtime distributed (in-process runs are in "
                     "simulated time, sync mode)")
    if args.baseline:
        from experiments.compare import CompareError, parse_baseline
        try:
            parse_baseline(args.baseline, names)
        except CompareError as e:
            parser.error(str(e))
    seeds = list(dict.fromkeys(args.seeds))
    points = [Point(cell, s) for cell in itertools.product(*(a.values for a in axes)) for s in seeds]
    try:
        sources = scenarios(args, axes, points)
    except SweepError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    sc = scenario_mod.from_dict(next(iter(sources.values())))
    jobs = args.jobs or (1 if args.runtime == "distributed" else (os.cpu_count() or 1))
    fixed = " ".join(f"--{f.name} {format_value(tuple(v)) if isinstance(v, list) else v}"
                     for f in cli.FLAGS if (v := getattr(args, f.dest)) is not None)
    about = (f"{sc.name}, {args.runtime}, {sc.network.mode} mode, {sc.robots} robots, {sc.duration:g} s, "
             f"{sc.swarm.particles} particles x {sc.swarm.generations} generations, {len(seeds)} seeds"
             + (f" ({fixed})" if fixed else ""))
    try:
        with dispatch.cluster(args.scheduler) if args.scheduler else contextlib.nullcontext() as client:
            return execute(args, axes, points, sources, about, jobs, client)
    except dispatch.DispatchError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1


def execute(args, axes, points, sources, about: str, jobs: int, client) -> int:
    """The sweep after its flags are checked: the runs, then the outputs; the exit status."""
    sc = scenario_mod.from_dict(next(iter(sources.values())))
    out = args.out or cli.default_out_dir("sweep")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    where = (f"on the Dask cluster at {args.scheduler} ({sum(client.nthreads().values())} worker threads)"
             if client is not None else f"{min(jobs, len(points))} at a time")
    print(f"{PROG}: {len(points)} runs ({about}), {where}, into {out}", file=sys.stderr, flush=True)
    for cell in dict.fromkeys(pt.cell for pt in points):  # a budget that cuts the rounds asked for
        warning = cli.budget_warning(scenario_mod.from_dict(sources[next(p for p in points if p.cell == cell)]))
        if warning:
            label = ", ".join(a.label(v) for a, v in zip(axes, cell))
            print(f"{PROG}: warning: {label + ': ' if label else ''}{warning}", file=sys.stderr)
    if args.runtime == "inprocess":
        from runtime.roles import load_run_kernels
        load_run_kernels(sc)  # compile the numba kernels once, here; the workers load them from the cache
    t0 = time.perf_counter()
    try:
        rows = sweep(args, axes, points, sources, out, jobs, client)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; the finished runs are in {out / 'runs.csv'}", file=sys.stderr)
        return 130
    write_outputs(out, axes, points, rows, about)
    if args.baseline:
        from experiments import compare
        names = [a.flag.name for a in axes]
        print(compare.write(out, compare.compare(out, compare.parse_baseline(args.baseline, names))))
    failed = sum(r["status"] != "ok" for r in rows.values())
    print(f"{PROG}: {len(points)} runs in {time.perf_counter() - t0:.1f} s, {failed} failed; {out / 'sweep.md'}, "
          "sweep.csv, runs.csv, sweep.png", file=sys.stderr)
    print((out / "sweep.md").read_text())
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
