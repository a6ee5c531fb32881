"""PNG figures of a finished run, from its metrics.csv and scenario.json (paper Figs. 2 and 3).

`trajectories.png`: the reference path, each robot's path, the formation polygon every
5 s and the formation centre. `errors.png`: e_T and e_F over time. Both are drawn with
matplotlib's object API on the Agg canvas (no pyplot state) at a fixed size, so a PNG is
always FIGSIZE x DPI pixels.

`--compare OUT.png RUN_DIR...` draws e_T and e_F of several runs on one log axis each
(e.g. the paper scenario against paper_tuned, with and without communication).

    python -m viz.plots RUN_DIR
    python -m viz.plots --compare OUT.png RUN_DIR [RUN_DIR ...] [--labels A B ...]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np
import matplotlib
import matplotlib.cm
import matplotlib.colors
from matplotlib.figure import Figure

from broker_free_sim import scenario as scenario_mod
from viz.team import LABELS, PER_ROBOT_MAX  # the recording's threshold and labels: the PNGs follow them

FIGSIZE = (12.0, 8.0)  # inches
DPI = 100  # -> 1200 x 800 pixels
SNAPSHOT_EVERY = 5.0  # s between drawn formation polygons, as in the paper's Fig. 2
MARKERS = ("s", "*", "^", "o", "D", "v", "P", "X")  # robot j: paper's squares, stars, triangles, then more
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple",
          "tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan")  # = viz.layout.PALETTE


class RunDirError(FileNotFoundError):
    """A run folder without the files the plots are made from."""


def load_metrics(path: Path) -> dict[str, np.ndarray]:
    """metrics.csv as one float array per column (empty arrays for a run with no ticks; NaN
    where a value is missing, as the gaps at the ticks that did not measure them)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise RunDirError(f"{path}: empty file, expected a header row (tick, t, e_T, e_F, x_0, ...)")
    header = rows[0]
    body = np.array([[float(x) if x else np.nan for x in r] for r in rows[1:]], dtype=float).reshape(-1, len(header))
    missing = {"t", "e_T", "e_F"} - set(header)
    if missing:
        raise RunDirError(f"{path}: no column(s) {', '.join(sorted(missing))}")
    return {name: body[:, i] for i, name in enumerate(header)}


def require(run_dir: Path, *names: str) -> None:
    """RunDirError unless run_dir holds every file in names."""
    for name in names:
        if not (Path(run_dir) / name).is_file():
            raise RunDirError(f"{run_dir}: no {name} (is this the output folder of a run?)")


def make_plots(run_dir: Path) -> list[Path]:
    """Write trajectories.png and errors.png into run_dir; returns their paths."""
    run_dir = Path(run_dir)
    require(run_dir, "metrics.csv", "scenario.json")
    cols = load_metrics(run_dir / "metrics.csv")
    with open(run_dir / "scenario.json") as f:
        sc = scenario_mod.from_dict(json.load(f))
    missing = [f"{c}_{j}" for j in range(sc.robots) for c in "xy" if f"{c}_{j}" not in cols]
    if missing:
        raise RunDirError(f"{run_dir / 'metrics.csv'}: no column(s) {', '.join(missing)} for the "
                          f"scenario's {sc.robots} robots")
    out = [run_dir / "trajectories.png", run_dir / "errors.png"]
    trajectories_figure(sc, cols).savefig(out[0], dpi=DPI)
    errors_figure(sc, cols).savefig(out[1], dpi=DPI)
    return out


def make_plots_or_warn(run_dir: Path) -> None:
    """make_plots after a run: its results are written already, so a failure only warns."""
    try:
        make_plots(run_dir)
    except Exception as e:
        print(f"launch.py: warning: could not draw the plots: {e}", file=sys.stderr)


def capsule_outline(obstacle, points: int = 24) -> np.ndarray:
    """The outline (n, 2) of an obstacle (ax, ay, bx, by, radius): the points within its
    radius of the segment, a disc when a = b; the segment itself when the radius is 0."""
    a, b, r = np.asarray(obstacle[0:2], float), np.asarray(obstacle[2:4], float), float(obstacle[4])
    if r == 0:
        return np.array([a, b])
    e = b - a
    base = np.arctan2(e[1], e[0]) if np.any(e) else 0.0
    half = np.linspace(-np.pi / 2, np.pi / 2, points)
    around_b = b + r * np.column_stack([np.cos(base + half), np.sin(base + half)])
    around_a = a + r * np.column_stack([np.cos(base + np.pi + half), np.sin(base + np.pi + half)])
    return np.vstack([around_b, around_a, around_b[:1]])


def trajectories_figure(sc, cols) -> Figure:
    """Fig. 2: reference, paths, formation snapshots every SNAPSHOT_EVERY s, centre dots;
    the obstacles, and the robots' bodies at the snapshots when they have a radius."""
    from matplotlib.patches import Circle, Polygon

    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    ax = fig.add_subplot()
    for n, obstacle in enumerate(sc.safety.obstacles):
        outline = capsule_outline(obstacle)
        if obstacle[4] > 0:
            ax.add_patch(Polygon(outline, closed=True, fc="0.75", ec="0.35", lw=0.8,
                                 label="obstacles" if n == 0 else None))
        else:
            ax.plot(outline[:, 0], outline[:, 1], "-", color="0.35", lw=2.0, label="obstacles" if n == 0 else None)
    t = cols["t"]
    m = sc.robots
    t_end = float(t[-1]) if len(t) else sc.duration
    ref = sc.reference.poses(np.linspace(0.0, t_end, 1000))
    ax.plot(ref[:, 0], ref[:, 1], "--", color="0.45", lw=1.2, label="reference")
    if len(t):
        xy = np.stack([np.column_stack([cols[f"x_{j}"], cols[f"y_{j}"]]) for j in range(m)], axis=1)  # (T, M, 2)
        snap = np.unique(np.searchsorted(t, np.arange(0.0, t_end + 1e-9, SNAPSHOT_EVERY) - 1e-9).clip(0, len(t) - 1))
        closed = np.arange(m + 1) % m
        for k in snap:
            ax.plot(xy[k, closed, 0], xy[k, closed, 1], "-", color="0.2", lw=0.8)
        many = m > PER_ROBOT_MAX  # a legend of every robot would not fit: colours by index, a few labelled
        palette = matplotlib.colormaps["turbo"]
        for j in range(m):
            c = palette(0.05 + 0.9 * j / max(m - 1, 1)) if many else COLORS[j % len(COLORS)]
            mk = "o" if many else MARKERS[j % len(MARKERS)]
            ax.plot(xy[:, j, 0], xy[:, j, 1], "-", color=c, lw=0.6 if many else 1.0)
            ax.plot(xy[snap, j, 0], xy[snap, j, 1], mk, color=c, ms=3 if many else 7, mfc="none",
                    label=None if many else f"robot {j}")
            if sc.safety.radius > 0:
                for k in snap:
                    ax.add_patch(Circle(xy[k, j], sc.safety.radius, fc="none", ec=c, lw=0.6, alpha=0.7))
        if many:
            every = math.ceil(m / LABELS)
            for j in range(0, m, every):
                ax.annotate(str(j), xy[-1, j], xytext=(3, 3), textcoords="offset points", fontsize=8,
                            color=palette(0.05 + 0.9 * j / max(m - 1, 1)))
            bar = fig.colorbar(matplotlib.cm.ScalarMappable(matplotlib.colors.Normalize(0, m - 1), palette),
                               ax=ax, fraction=0.035, pad=0.02)
            bar.set_label(f"robot (every {every}th labelled at its last pose)" if every > 1 else "robot")
        centre = xy[snap].mean(axis=1)
        ax.plot(centre[:, 0], centre[:, 1], "o", color="k", ms=3, label="formation centre")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{sc.name}: trajectories, formation every {SNAPSHOT_EVERY:g} s")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=9)
    return fig


def errors_figure(sc, cols) -> Figure:
    """Fig. 3: tracking error e_T and formation error e_F over time."""
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for ax, name, label, color in ((top, "e_T", "tracking error $e_T$ [m]", "tab:blue"),
                                   (bottom, "e_F", "formation error $e_F$ [m]", "tab:red")):
        ax.plot(cols["t"], cols[name], color=color, lw=1.2)
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3)
    bottom.set_xlabel("t [s]")
    top.set_title(f"{sc.name}: tracking and formation errors")
    return fig


def compare_figure(runs: list[tuple[str, dict[str, np.ndarray]]]) -> Figure:
    """e_T and e_F over time of several runs (label, metrics columns), log10 y axes: the
    steady states of a converging and a non-converging run differ by orders of magnitude."""
    fig = Figure(figsize=FIGSIZE, dpi=DPI)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for i, (label, cols) in enumerate(runs):
        for ax, name in ((top, "e_T"), (bottom, "e_F")):
            positive = np.where(cols[name] > 0, cols[name], np.nan)  # a zero (t = 0 on the path) has no log
            ax.semilogy(cols["t"], positive, color=COLORS[i % len(COLORS)], lw=1.1, label=label)
    top.set_ylabel("tracking error $e_T$ [m]")
    bottom.set_ylabel("formation error $e_F$ [m]")
    bottom.set_xlabel("t [s]")
    for ax in (top, bottom):
        ax.grid(True, which="major", lw=0.3)
    top.legend(loc="upper right", fontsize=9)
    top.set_title("tracking and formation errors")
    return fig


def compare(out: Path, run_dirs: list[Path], labels: list[str] | None = None) -> Path:
    """Write compare_figure of the runs in run_dirs to out; labels default to the folder names."""
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"--labels: {len(labels)} labels for {len(run_dirs)} runs")
    for d in run_dirs:
        require(d, "metrics.csv")
    runs = [(labels[i] if labels else Path(d).name, load_metrics(Path(d) / "metrics.csv"))
            for i, d in enumerate(run_dirs)]
    compare_figure(runs).savefig(out, dpi=DPI)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m viz.plots",
        description="Remake trajectories.png and errors.png of a run from its metrics.csv and scenario.json, "
                    "or (--compare) draw the errors of several runs in one figure.")
    parser.add_argument("run_dirs", metavar="RUN_DIR", type=Path, nargs="+",
                        help="a run's output folder (holds metrics.csv and scenario.json); several with --compare")
    parser.add_argument("--compare", metavar="OUT.png", type=Path,
                        help="write one figure of e_T and e_F (log scale) of every RUN_DIR to OUT.png")
    parser.add_argument("--labels", nargs="+", metavar="LABEL", help="with --compare: one legend label per RUN_DIR "
                        "(default: the folder names)")
    args = parser.parse_args(argv)
    for d in args.run_dirs:
        if not d.is_dir():
            parser.error(f"{d}: no such folder")
    if args.compare is None and (len(args.run_dirs) > 1 or args.labels):
        parser.error("several RUN_DIRs and --labels go with --compare OUT.png")
    try:
        paths = [compare(args.compare, args.run_dirs, args.labels)] if args.compare else make_plots(args.run_dirs[0])
    except (RunDirError, ValueError) as e:  # ValueError: a bad scenario.json or metrics.csv
        parser.error(str(e))  # exits with status 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
