#!/usr/bin/env python3
"""Controllers compared on the same cost, in-process, over seeds: the paper's CPSO, the
conventional distributed MPC (dmpc, iterated best responses), the centralised baselines,
at chosen link conditions; and CPSO's optimality and Nash gaps over time.

  formation-mpc controllers
      the reference points: CPSO 100x100 and 30x30, central-pso, central-opt on the
      paper scenario and paper_tuned, 60 s, seeds 0-4, perfect links (~5 min on 2 cores)
  formation-mpc controllers --scenarios paper_tuned swap corridor --variants cpso cpso-k10 dmpc central-opt \\
      --drops 0 0.3 0.6 0.9 --delays 5 20 --duration 20
      the distributed controllers under loss and delay (a centralised one has no links:
      it runs at the perfect link only)

Variants: cpso (100x100, the paper's), cpso-30 (30x30), cpso-k10 (exchanging every 10th
generation: 11 rounds a step, dmpc's), dmpc (10 damped best responses), gradient (20
projected gradient steps: the README's example controller), central-pso, central-opt. Per
scenario, variant and link condition, the mean and the half-width of the 95 % interval
over the seeds (Student's t) of: e_T and e_F (means over the second half), the closed-loop
cost (sum of J_j of the plans followed, mean over the second half), smoothness (rms change
of v between ticks, over the robots, second half), the Nash gap (median after 3 s of the
gaps measured every --gap-every ticks; the optimality and potential gaps go to the CSV),
collisions per run, the share of runs that completed and their time to completion (with
bodies or obstacles: docs/completion.md), rounds (bests a robot sends per step), kB a
robot sends per step over all its links, and the median control-step time. OUT (--out,
default runs/controllers-<timestamp>/) gets controllers.csv (one row per run),
controllers.md (the table), gaps.png (CPSO's gaps over time at the perfect link, median
over seeds) and each run's folder.

Exit status: 0 every run succeeded, 1 some run failed (reported), 2 bad flag, 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np


from experiments.sweep import _pm, interval
from broker_free_sim import scenario as scenario_mod
from broker_free_sim.validation import ScenarioError
from runtime import cli

PROG = "formation-mpc controllers"
VARIANTS = {  # name: (label, scenario overrides)
    "cpso": ("CPSO 100x100", {"controller": "cpso"}),
    "cpso-30": ("CPSO 30x30", {"controller": "cpso", "swarm.particles": 30, "swarm.generations": 30}),
    "cpso-k10": ("CPSO, exchange every 10", {"controller": "cpso", "swarm.exchange_every": 10}),
    "dmpc": ("dmpc", {"controller": "dmpc"}),
    "gradient": ("projected gradient (README's example)", {"controller": "gradient"}),
    "central-pso": ("central-pso", {"controller": "central-pso"}),
    "central-opt": ("central-opt", {"controller": "central-opt"}),
}
DEFAULT_VARIANTS = ("cpso", "cpso-30", "central-pso", "central-opt")
FIGURES = ("e_T", "e_F", "closed_loop_cost", "smoothness", "nash_gap", "collisions", "completed", "complete_s",
           "rounds", "kB", "step_ms")
HEADS = ("e_T [m]", "e_F [m]", "closed-loop cost", "smoothness [m/s]", "Nash gap", "collisions", "completed",
         "complete [s]", "rounds", "kB / step", "step [ms]")
GAPS = ("optimality_gap", "potential_gap", "nash_gap")


def run_one(source: dict, out: str) -> dict:
    """One run in a worker; its figures (and per-tick gaps), or an error. Never raises."""
    from runtime.inprocess import run_inprocess
    from viz.plots import load_metrics
    try:
        s = run_inprocess(scenario_mod.from_dict(source), Path(out), quiet=True, plots=False)
        cols = load_metrics(Path(out) / "metrics.csv")
        m, per_step = s["messages"], s["ticks"] * s["robots"]
        v = np.column_stack([cols[f"v_{j}"] for j in range(s["robots"])])[len(cols["t"]) // 2:]  # 2nd half
        return {"status": "ok", "e_T": s["tracking_error"]["mean_last_half"],
                "e_F": s["formation_error"]["mean_last_half"],
                "closed_loop_cost": s["closed_loop_cost"]["mean_last_half"],
                "smoothness": float(np.sqrt(np.mean(np.diff(v, axis=0) ** 2))),
                "nash_gap": (s.get("nash_gap") or {}).get("median_after_3s"),
                "collisions": s["safety"]["collisions"] if "safety" in s else None,
                "completed": int(s["completion"]["completed"]) if "safety" in s else None,
                "complete_s": s["completion"]["time_s"] if "safety" in s else None,  # None: not completed
                "rounds": m["sent"] / per_step if per_step else None,
                "kB": 1e-3 * m["bytes"] / per_step if per_step else None,  # over all of a robot's links
                "step_ms": s["step_time_ms"]["median"], "t": cols["t"].tolist(),
                "gaps": {k: cols[k].tolist() for k in GAPS}}
    except Exception as e:  # reported in the row; the others go on
        return {"status": "failed", "error": f"{type(e).__name__}: {e}"}


def conditions(drops, delays) -> list[tuple[str, dict]]:
    """The link conditions: (label, scenario overrides)."""
    out = [(f"drop {d:g}", {"network.faults.drop": d}) for d in drops]
    out += [(f"delay {d:g} ms", {"network.faults.delay": d * 1e-3}) for d in delays]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["paper_triangle", "paper_tuned"], metavar="NAME")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS), metavar="NAME",
                   help=f"controllers to compare, of {', '.join(VARIANTS)} (default {' '.join(DEFAULT_VARIANTS)})")
    p.add_argument("--drops", type=float, nargs="+", default=[0.0], metavar="P", help="loss rates (default 0)")
    p.add_argument("--delays", type=float, nargs="*", default=[], metavar="MS", help="link delays, ms (default none)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], metavar="SEED")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated seconds (default 60)")
    p.add_argument("--gap-every", type=int, default=5, metavar="K", help="ticks between the gaps (default 5)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J", help="runs at once")
    p.add_argument("--out", type=Path, default=None, metavar="DIR")
    a = p.parse_args(argv)
    if a.jobs < 1 or a.gap_every < 1 or min(a.seeds) < 0 or not all(0 <= d <= 1 for d in a.drops) \
            or any(d < 0 for d in a.delays):
        p.error("--jobs and --gap-every must be >= 1, --seeds >= 0, drops in [0, 1], delays >= 0")
    conds = conditions(a.drops, a.delays)
    jobs = {}
    try:
        for name in a.scenarios:
            for variant in a.variants:
                for cond, cov in conds:
                    for seed in a.seeds:
                        sc = scenario_mod.load(name, {"duration": a.duration, "seed": seed, "gap_every": a.gap_every,
                                                      **VARIANTS[variant][1], **cov})
                        if not sc.distributed and any(v for v in cov.values()):
                            continue  # one solver for the team has no links
                        jobs[(name, variant, cond, seed)] = sc.source
    except ScenarioError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    out = a.out or cli.default_out_dir("controllers")
    out.mkdir(parents=True, exist_ok=True)
    from runtime.roles import load_run_kernels
    load_run_kernels(scenario_mod.load(a.scenarios[0]))
    print(f"{PROG}: {len(jobs)} runs, {a.jobs} at a time, into {out}", file=sys.stderr, flush=True)
    rows, t0 = {}, time.perf_counter()
    try:
        with ProcessPoolExecutor(a.jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_one, src, str(out / "runs" / "-".join([n, v, c.replace(" ", ""), f"seed{s}"]))):
                       (n, v, c, s) for (n, v, c, s), src in jobs.items()}
            for i, fut in enumerate(as_completed(futures), 1):
                key = futures[fut]
                rows[key] = fut.result()
                r = rows[key]
                what = f"e_T {r['e_T']:.4g} e_F {r['e_F']:.4g}" if r["status"] == "ok" else r["error"]
                print(f"[{i}/{len(jobs)}] {' '.join(map(str, key))}: {what}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130
    write_outputs(out, a, conds, rows)
    print((out / "controllers.md").read_text())
    failed = sum(r["status"] != "ok" for r in rows.values())
    print(f"{PROG}: {len(jobs)} runs in {time.perf_counter() - t0:.0f} s, {failed} failed", file=sys.stderr)
    return 1 if failed else 0


def write_outputs(out: Path, a, conds, rows: dict) -> None:
    with open(out / "controllers.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "variant", "condition", "seed", "status", *FIGURES, "error"])
        for (n, v, c, s), r in sorted(rows.items()):
            w.writerow([n, v, c, s, r["status"], *[repr(r.get(k)) if r.get(k) is not None else "" for k in FIGURES],
                        r.get("error", "")])
    lines = [f"# Controllers: {', '.join(a.scenarios)}, in-process, {a.duration:g} s, seeds "
             f"{' '.join(map(str, a.seeds))}", "",
             "Mean ± half-width of the 95 % confidence interval over the seeds. e_T, e_F [m] and the closed-loop "
             "cost: means over the second half; smoothness: rms change of v between ticks [m/s]; Nash gap: median "
             "after 3 s of the gaps measured every "
             f"{a.gap_every} ticks; collisions per run; completed: the share of runs that ended with every robot "
             "at its slot, complete: their time to completion [s]; rounds and kB: bests and kilobytes a robot sends per step; "
             "step: median control-step time [ms].", "",
             "| scenario | controller | link | " + " | ".join(HEADS) + " |",
             "|---|---|---|" + "---:|" * len(FIGURES)]
    for n in a.scenarios:
        for v in a.variants:
            for c, _ in conds:
                ok = [rows[k] for s in a.seeds if (k := (n, v, c, s)) in rows and rows[k]["status"] == "ok"]
                if not ok:
                    continue
                cells = [_percent(interval([r[k] for r in ok])) if k == "nash_gap" else _pm(*interval([r[k] for r in ok]))
                         for k in FIGURES]
                lines.append(f"| {n} | {VARIANTS[v][0]} | {c} | " + " | ".join(cells) + " |")
    (out / "controllers.md").write_text("\n".join(lines) + "\n")
    plot_gaps(out / "gaps.png", a, conds[0][0], rows)


def _percent(mean_ci) -> str:
    mean, ci = mean_ci
    if np.isnan(mean):
        return "-"
    return f"{100 * mean:.3g} %" + ("" if ci is None else f" ± {100 * ci:.2g}")


def plot_gaps(path: Path, a, cond: str, rows: dict) -> None:
    """CPSO's (or the first variant's) gaps over time at the first link condition."""
    from matplotlib.figure import Figure
    variant = "cpso" if "cpso" in a.variants else a.variants[0]
    fig = Figure(figsize=(12.0, 4.0 * len(a.scenarios)), dpi=100)
    for ax, n in zip(np.atleast_1d(fig.subplots(len(a.scenarios), 1)), a.scenarios):
        ok = [rows[k] for s in a.seeds if (k := (n, variant, cond, s)) in rows and rows[k]["status"] == "ok"]
        if not ok:
            continue
        t = np.array(ok[0]["t"])
        for key, label in (("optimality_gap", "optimality gap (team cost)"), ("potential_gap", "potential gap"),
                           ("nash_gap", "Nash gap")):
            g = np.array([r["gaps"][key] for r in ok], float)
            have = ~np.isnan(g[0])
            ax.semilogy(t[have], 100 * np.median(g[:, have], axis=0), marker=".", lw=1, label=label)
        ax.set_title(f"{n}: {VARIANTS[variant][0]}'s gaps ({cond}), median over {len(ok)} seeds")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("gap [%]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path)


if __name__ == "__main__":
    sys.exit(main())
