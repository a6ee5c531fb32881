#!/usr/bin/env python3
"""Differences between cells of a sweep, with their intervals: is one setting better than
another beyond the seed noise?

For each cell of a sweep and each chosen figure, against its baseline cell (the same cell
with the --baseline axes set to the given values): the difference of the means, its 95 %
interval (Welch: unequal variances, Welch-Satterthwaite degrees of freedom), Welch's
t-test p-value, and the seeds per cell that would make the difference significant at the
5 % level if the spreads stayed as observed.

  formation-mpc compare SWEEP_DIR --baseline drop=0 [--figures e_F closed_loop_cost]
  formation-mpc sweep ... --baseline drop=0          (the same, at the end of the sweep)

Reads SWEEP_DIR/runs.csv; writes SWEEP_DIR/compare.csv and compare.md and prints the table.
Exit status: 0 done, 2 bad folder, axis or value (named).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.sweep import AXES, SweepError, format_value, mean_and_var, parse_value, read_runs, value_kind

PROG = "formation-mpc compare"
DEFAULT_FIGURES = ("e_T", "e_F", "closed_loop_cost")
MAX_SEEDS = 100_000  # beyond it a difference is reported as "not within reach"


class CompareError(ValueError):
    """A bad folder, baseline or figure: exit status 2, with this message."""


@dataclass(frozen=True)
class Difference:
    """a - b of two samples' means: the difference, its 95 % interval's half-width, Welch's
    p-value, and the seeds per sample that would make it significant (None: out of reach,
    or no difference at all)."""

    mean_a: float
    mean_b: float
    difference: float
    ci95: float
    p: float
    seeds_needed: int | None
    n_a: int
    n_b: int

    @property
    def significant(self) -> bool:
        return self.p < 0.05


def welch(a, b) -> Difference:
    """The difference of the means of a and b (at least 2 values each), Welch's way."""
    from scipy.stats import t
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size < 2 or b.size < 2:
        raise ValueError("welch: need at least 2 values in each sample")
    (ma, var_a), (mb, var_b) = mean_and_var(a), mean_and_var(b)
    va, vb = var_a / a.size, var_b / b.size
    d = ma - mb
    se = math.sqrt(va + vb)
    if se == 0:
        return Difference(ma, mb, d, 0.0, 1.0 if d == 0 else 0.0, None, a.size, b.size)
    dof = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
    p = float(2 * t.sf(abs(d) / se, dof))
    return Difference(ma, mb, d, float(t.ppf(0.975, dof) * se), p, seeds_needed(var_a, var_b, d), a.size, b.size)


def seeds_needed(var_a: float, var_b: float, d: float) -> int | None:
    """The smallest n (seeds per sample) whose 95 % interval of the difference, at these
    variances, excludes zero: t(0.975, dof(n)) sqrt((var_a + var_b) / n) < |d|."""
    from scipy.stats import t
    if d == 0:
        return None

    def enough(n: int) -> bool:
        se2 = (var_a + var_b) / n
        dof = se2 ** 2 / ((var_a / n) ** 2 / (n - 1) + (var_b / n) ** 2 / (n - 1)) if se2 > 0 else n - 1
        return t.ppf(0.975, dof) * math.sqrt(se2) < abs(d)

    if enough(2):
        return 2
    lo, hi = 2, 4
    while not enough(hi):
        lo, hi = hi, 2 * hi
        if hi > MAX_SEEDS:
            return None
    while hi - lo > 1:  # enough(lo) false, enough(hi) true
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if enough(mid) else (mid, hi)
    return hi


# ---------------------------------------------------------------- a sweep's cells (runs.csv: experiments/sweep.py)


def parse_baseline(texts, axes) -> dict[str, str]:
    """{axis: value} of --baseline NAME=VALUE texts, each value parsed as --grid parses it and
    spelled as the sweep writes it in runs.csv ('0' for '0.0')."""
    out = {}
    for text in texts:
        name, eq, value = text.partition("=")
        if not eq or name not in axes:
            raise CompareError(f"--baseline {text!r}: expected NAME=VALUE with NAME one of the sweep's axes "
                               f"({', '.join(axes) or 'none'})")
        flag = AXES.get(name)  # None: an axis no flag of today has (an older sweep's): its value as given
        try:
            out[name] = value if flag is None else format_value(parse_value(flag, value))
        except ValueError:
            raise CompareError(f"--baseline {text!r}: {name} takes {value_kind(flag)} values") from None
    return out


def compare(folder: Path, baseline: dict[str, str], figures=DEFAULT_FIGURES) -> list[dict]:
    """Every cell against its baseline cell (parse_baseline's values), per figure (rows for compare.csv)."""
    axes, rows = read_runs(folder)
    missing = [f for f in figures if rows and f not in rows[0]]
    if missing:
        raise CompareError(f"{folder}/runs.csv: no figure(s) {', '.join(missing)}")
    cells: dict[tuple, list[dict]] = {}
    for r in rows:
        cells.setdefault(tuple(r[a] for a in axes), []).append(r)
    for name, value in baseline.items():
        values = sorted({k[axes.index(name)] for k in cells})
        if value not in values:
            raise CompareError(f"--baseline {name}={value}: no such value of {name} in the sweep ({', '.join(values)})")
    out = []
    for key, runs in cells.items():
        base_key = tuple(baseline.get(a, v) for a, v in zip(axes, key))
        if base_key == key or base_key not in cells:
            continue
        for fig in figures:
            a = [float(r[fig]) for r in runs if r[fig] != ""]
            b = [float(r[fig]) for r in cells[base_key] if r[fig] != ""]
            if len(a) < 2 or len(b) < 2:
                continue
            d = welch(a, b)
            out.append({"cell": dict(zip(axes, key)), "baseline": dict(zip(axes, base_key)), "figure": fig, "diff": d})
    return out


def write(folder: Path, results: list[dict]) -> str:
    lines = ["| cell | figure | baseline | cell's mean | difference (95 % interval) | relative | p (Welch) | "
             "seeds for significance |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    with open(Path(folder) / "compare.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["cell", "baseline", "figure", "mean", "baseline_mean", "difference", "ci95", "p", "seeds_needed",
                    "n", "baseline_n"])
        for r in results:
            d, cell = r["diff"], " ".join(f"{k}={v}" for k, v in r["cell"].items())
            base = " ".join(f"{k}={v}" for k, v in r["baseline"].items())
            w.writerow([cell, base, r["figure"], repr(d.mean_a), repr(d.mean_b), repr(d.difference), repr(d.ci95),
                        repr(d.p), d.seeds_needed if d.seeds_needed is not None else "", d.n_a, d.n_b])
            rel = f"{100 * d.difference / d.mean_b:+.0f} %" if d.mean_b else "-"
            need = "significant" if d.significant else ("-" if d.seeds_needed is None else str(d.seeds_needed))
            lines.append(f"| {cell} | {r['figure']} | {d.mean_b:.3g} | {d.mean_a:.3g} | {d.difference:+.3g} ± "
                         f"{d.ci95:.2g} | {rel} | {d.p:.2g} | {need} |")
    text = (f"Each cell against its baseline ({', '.join(sorted({b for r in results for b in r['baseline']}))} "
            "set), per figure: difference of the means with the half-width of its 95 % interval (Welch), "
            "Welch's p-value, and the seeds per cell that would make it significant at the observed spread.\n\n"
            + "\n".join(lines) + "\n")
    (Path(folder) / "compare.md").write_text(text)
    return text


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folder", type=Path, help="the output folder of experiments/sweep.py (its runs.csv)")
    p.add_argument("--baseline", action="append", required=True, metavar="NAME=VALUE",
                   help="an axis and the value of the baseline cell (repeat for several axes)")
    p.add_argument("--figures", nargs="+", default=list(DEFAULT_FIGURES), metavar="NAME",
                   help=f"figures to compare (default {' '.join(DEFAULT_FIGURES)})")
    a = p.parse_args(argv)
    try:
        axes, _ = read_runs(a.folder)
        print(write(a.folder, compare(a.folder, parse_baseline(a.baseline, axes), a.figures)))
    except (CompareError, SweepError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
