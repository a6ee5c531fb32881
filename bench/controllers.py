#!/usr/bin/env python3
"""Controllers compared: the paper's CPSO (its 100 x 100 swarm and a 30 x 30 one), a
centralised PSO over the joint plan with CPSO's rollout budget, and the exact joint
minimum (L-BFGS-B), on the paper scenario and paper_tuned, in-process, over seeds; and
CPSO's optimality and Nash gaps over time (measured online, --gap-every).

  python bench/controllers.py                      60 s, seeds 0-4, both scenarios (~5 min on 2 cores)
  python bench/controllers.py --duration 20 --seeds 0 1 2 --scenarios paper_tuned

Per controller and scenario, the mean and the half-width of the 95 % confidence interval
over the seeds (Student's t) of: e_T and e_F (means over the second half), the closed-loop
cost (sum of J_j of the plans followed, mean over the second half), smoothness (rms change
of v between ticks, over robots, second half), and the median control-step time. OUT (--out,
default runs/controllers-<timestamp>/) gets controllers.csv (one row per run),
controllers.md (the table), gaps.png (CPSO's gaps over time, median over seeds) and each
run's folder.

Exit status: 0 every run succeeded, 1 some run failed (reported), 2 bad flag, 130 interrupted.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.sweep import interval  # noqa: E402
from broker_free_sim import scenario as scenario_mod  # noqa: E402
from broker_free_sim.validation import ScenarioError  # noqa: E402
from runtime import cli  # noqa: E402

PROG = "controllers.py"
VARIANTS = {  # name: scenario overrides
    "CPSO 100x100": {"controller": "cpso"},
    "CPSO 30x30": {"controller": "cpso", "swarm.particles": 30, "swarm.generations": 30},
    "central-pso": {"controller": "central-pso"},
    "central-opt": {"controller": "central-opt"},
}
GAPS_OF = "CPSO 100x100"  # the variant whose gaps are measured online
FIGURES = ("e_T", "e_F", "closed_loop_cost", "smoothness", "step_ms")


def run_one(source: dict, out: str) -> dict:
    """One run in a worker; its figures (and per-tick gaps), or an error. Never raises."""
    from runtime.inprocess import run_inprocess
    from viz.plots import load_metrics
    try:
        s = run_inprocess(scenario_mod.from_dict(source), Path(out), quiet=True, plots=False)
        cols = load_metrics(Path(out) / "metrics.csv")
        v = np.column_stack([cols[f"v_{j}"] for j in range(s["robots"])])[len(cols["t"]) // 2:]  # 2nd half
        return {"status": "ok", "e_T": s["tracking_error"]["mean_last_half"],
                "e_F": s["formation_error"]["mean_last_half"],
                "closed_loop_cost": s["closed_loop_cost"]["mean_last_half"],
                "smoothness": float(np.sqrt(np.mean(np.diff(v, axis=0) ** 2))),
                "step_ms": s["step_time_ms"]["median"], "t": cols["t"].tolist(),
                "gaps": {k: cols[k].tolist() for k in ("optimality_gap", "potential_gap", "nash_gap")},
                "gap_summary": {k: s.get(k) for k in ("optimality_gap", "potential_gap", "nash_gap")}}
    except Exception as e:  # reported in the row; the others go on
        return {"status": "failed", "error": f"{type(e).__name__}: {e}"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=["paper_triangle", "paper_tuned"], metavar="NAME")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4], metavar="SEED")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="simulated seconds (default 60)")
    p.add_argument("--gap-every", type=int, default=5, metavar="K", help="ticks between CPSO's gaps (default 5)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J", help="runs at once")
    p.add_argument("--out", type=Path, default=None, metavar="DIR")
    a = p.parse_args(argv)
    if a.jobs < 1 or a.gap_every < 1 or min(a.seeds) < 0:
        p.error("--jobs and --gap-every must be >= 1, --seeds >= 0")
    jobs = {}
    try:
        for name in a.scenarios:
            for variant, ov in VARIANTS.items():
                for seed in a.seeds:
                    extra = {"gap_every": a.gap_every} if variant == GAPS_OF else {}
                    sc = scenario_mod.load(name, {"duration": a.duration, "seed": seed, **ov, **extra})
                    jobs[(name, variant, seed)] = sc.source
    except ScenarioError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    out = a.out or cli.default_out_dir("controllers")
    out.mkdir(parents=True, exist_ok=True)
    from runtime.roles import warm_up
    warm_up(scenario_mod.load(a.scenarios[0]))
    print(f"{PROG}: {len(jobs)} runs, {a.jobs} at a time, into {out}", file=sys.stderr, flush=True)
    rows, t0 = {}, time.perf_counter()
    try:
        with ProcessPoolExecutor(a.jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = {pool.submit(run_one, src, str(out / "runs" / f"{n}-{v.replace(' ', '_')}-seed{s}")): (n, v, s)
                       for (n, v, s), src in jobs.items()}
            for i, fut in enumerate(as_completed(futures), 1):
                key = futures[fut]
                rows[key] = fut.result()
                what = f"e_T {rows[key]['e_T']:.4f} e_F {rows[key]['e_F']:.4f}" if rows[key]["status"] == "ok" \
                    else rows[key]["error"]
                print(f"[{i}/{len(jobs)}] {key[0]} {key[1]} seed {key[2]}: {what}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130
    write_outputs(out, a, rows)
    print((out / "controllers.md").read_text())
    failed = sum(r["status"] != "ok" for r in rows.values())
    print(f"{PROG}: {len(jobs)} runs in {time.perf_counter() - t0:.0f} s, {failed} failed", file=sys.stderr)
    return 1 if failed else 0


def write_outputs(out: Path, a, rows: dict) -> None:
    with open(out / "controllers.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "controller", "seed", "status", *FIGURES, "error"])
        for (n, v, s), r in sorted(rows.items()):
            w.writerow([n, v, s, r["status"], *[repr(r.get(k)) if r.get(k) is not None else "" for k in FIGURES],
                        r.get("error", "")])
    lines = [f"# Controllers: {', '.join(a.scenarios)}, in-process, {a.duration:g} s, seeds "
             f"{' '.join(map(str, a.seeds))}", "",
             "Mean ± half-width of the 95 % confidence interval over the seeds. e_T, e_F [m] and the closed-loop "
             "cost: means over the second half; smoothness: rms change of v between ticks [m/s]; step: median "
             "control-step time [ms].", "",
             "| scenario | controller | e_T [m] | e_F [m] | closed-loop cost | smoothness [m/s] | step [ms] |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for n in a.scenarios:
        for v in VARIANTS:
            ok = [rows[(n, v, s)] for s in a.seeds if rows[(n, v, s)]["status"] == "ok"]
            cells = []
            for k in FIGURES:
                mean, ci = interval([r[k] for r in ok])
                cells.append(f"{mean:.3g}" + ("" if ci is None else f" ± {ci:.2g}"))
            lines.append(f"| {n} | {v} | " + " | ".join(cells) + " |")
    lines += ["", f"CPSO 100x100's gaps (every {a.gap_every} ticks), median over the seeds of each run's median "
              "after t = 3 s:", "", "| scenario | optimality gap | potential gap | Nash gap |", "|---|---:|---:|---:|"]
    for n in a.scenarios:
        ok = [rows[(n, GAPS_OF, s)] for s in a.seeds if rows[(n, GAPS_OF, s)]["status"] == "ok"]
        med = [np.median([r["gap_summary"][k]["median_after_3s"] for r in ok]) if ok else np.nan
               for k in ("optimality_gap", "potential_gap", "nash_gap")]
        lines.append(f"| {n} | " + " | ".join(f"{100 * m:.3g} %" for m in med) + " |")
    (out / "controllers.md").write_text("\n".join(lines) + "\n")
    plot_gaps(out / "gaps.png", a, rows)


def plot_gaps(path: Path, a, rows: dict) -> None:
    from matplotlib.figure import Figure
    fig = Figure(figsize=(12.0, 4.0 * len(a.scenarios)), dpi=100)
    for ax, n in zip(np.atleast_1d(fig.subplots(len(a.scenarios), 1)), a.scenarios):
        ok = [rows[(n, GAPS_OF, s)] for s in a.seeds if rows[(n, GAPS_OF, s)]["status"] == "ok"]
        if not ok:
            continue
        t = np.array(ok[0]["t"])
        for key, label in (("optimality_gap", "optimality gap (team cost)"), ("potential_gap", "potential gap"),
                           ("nash_gap", "Nash gap")):
            g = np.array([r["gaps"][key] for r in ok], float)
            have = ~np.isnan(g[0])
            ax.semilogy(t[have], 100 * np.median(g[:, have], axis=0), marker=".", lw=1, label=label)
        ax.set_title(f"{n}: CPSO 100x100's gaps, median over {len(ok)} seeds")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("gap [%]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path)


if __name__ == "__main__":
    sys.exit(main())
