"""This code against an earlier revision, side by side in one invocation: the same runs,
old and new in turn, their ratio pair by pair, and both against the machine's limit.

  python -m bench.baseline --rev fe40bfe                     every case below, 3 pairs each
  python -m bench.baseline --rev fe40bfe --cases paper-inprocess ring96-inprocess --pairs 5

Machines here differ 2-4x from one to the next, and one machine's speed drifts by 1.5x
within minutes: an absolute figure says little, a ratio measured in one invocation holds.
The earlier revision is checked out with `git worktree add` into --work (default
.bench-baseline/<rev>, beside the clone; reused) with a virtual environment of its own,
made with its own pyproject.toml. Each version's kernels are compiled (or loaded) by a
short run of each case's scenario first, so that no timed run compiles. Then each case
runs old, new, old, new, ...: a launch.py run to its end (its summary.json's step median
and real-time factor), distributed runs with --no-record (no logger), and the trace on,
as a user runs them.

The limit L is bench/limit.py's (the minimal compiled loop of the same rollout, on every
core), measured here for each case's team: the table gives each run's RTF over L.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RING = ["--graph", "ring", "--formation", "polygon"]
PATIENT = ["--exchange-timeout", "30", "--control-timeout", "60"]  # a stall of a loaded machine is no miss
CASES = {  # name -> (robots, arguments of launch.py, whether the earlier revision can run it)
    "paper-inprocess": (3, ["--inprocess", "--duration", "20"], True),
    "ring96-inprocess": (96, ["--inprocess", "--robots", "96", *RING, "--duration", "3"], True),
    "paper-distributed": (3, ["--duration", "10", *PATIENT], True),
    "ring96-distributed": (96, ["--robots", "96", *RING, "--duration", "1", *PATIENT], True),
    "ring96-two-processes": (96, ["--robots", "96", *RING, "--duration", "3", "--agents-per-process", "48",
                                  *PATIENT], False),
}


def checkout(rev: str, work: Path) -> Path:
    """The earlier revision in its own worktree with its own venv; its Python."""
    if not (work / ".git").exists():
        work.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(work), rev], check=True,
                       capture_output=True)
    python = work / ".venv" / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(work / ".venv")], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "-e", str(work)], check=True)
    return python


def launch(python: str, tree: Path, args: list[str], timeout: float) -> dict:
    """One launch.py run of `tree` to its end: its summary's step median, and the real-time
    factor of that step (the tick's dt over it: the run's own figure also counts its first
    tick, which loads the kernels)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        p = subprocess.run([python, str(tree / "launch.py"), *args, "--quiet", "--no-record", "--out", str(out)],
                           capture_output=True, text=True, cwd=tree, timeout=timeout)
        if p.returncode != 0:
            return {"failed": f"status {p.returncode}: {p.stderr.strip().splitlines()[-1:]}"}
        s = json.loads((out / "summary.json").read_text())
        step = s["step_time_ms"]["median"]
        return {"step_ms": step, "rtf": s["duration_s"] / s["ticks"] / (step / 1e3)}


def limit_of(robots: int) -> float:
    """L for a team of `robots` (bench/limit.py, every core)."""
    import numba  # noqa: PLC0415

    from bench import limit  # noqa: PLC0415
    threads = numba.config.NUMBA_NUM_THREADS
    ns = limit.measure(max(robots, 2), 100, 100, 10, False, threads)
    return limit.limit_rtf(ns, robots, 100, 100, 10)


def warm(python: str, tree: Path, args: list[str]) -> None:
    """A short run of the case's scenario: the kernels compiled or loaded before any timed run."""
    short = [a for a in args]
    if "--duration" in short:
        short[short.index("--duration") + 1] = "0.3"
    launch(python, tree, short, 600)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rev", required=True, help="the earlier revision (a commit or tag), e.g. fe40bfe")
    p.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    p.add_argument("--pairs", type=int, default=3, help="old/new pairs per case (default 3)")
    p.add_argument("--work", type=Path, help="where the earlier revision is checked out (default .bench-baseline/REV)")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds one run may take (default 900)")
    a = p.parse_args(argv)
    if a.pairs < 1:
        p.error("--pairs must be >= 1")
    work = a.work or ROOT / ".bench-baseline" / a.rev
    print(f"checking out {a.rev} into {work} (its own venv) ...", flush=True)
    old_python = str(checkout(a.rev, work))
    versions = {"new": (sys.executable, ROOT), "old": (old_python, work)}
    rows = []
    for name in a.cases:
        robots, args, old_runs = CASES[name]
        runs = {v: [] for v in versions if v == "new" or old_runs}
        print(f"{name}: warming up ...", flush=True)
        for v in runs:
            warm(*versions[v], args)
        for k in range(a.pairs):
            for v in sorted(runs, reverse=True):  # old, then new: each pair in one stretch of the machine's speed
                r = launch(*versions[v], args, a.timeout)
                runs[v].append(r)
                print(f"  pair {k + 1} {v}: " + (r["failed"] if "failed" in r else
                                                 f"step {r['step_ms']:.2f} ms, RTF {r['rtf']:.3g}"), flush=True)
        limit = limit_of(robots)
        ok = {v: [r for r in rs if "failed" not in r] for v, rs in runs.items()}
        row = {"case": name, "L": limit}
        for v, rs in ok.items():
            if rs:
                row[f"{v}_step_ms"] = statistics.median(r["step_ms"] for r in rs)
                row[f"{v}_rtf"] = statistics.median(r["rtf"] for r in rs)
        if ok.get("old") and ok["new"]:
            pairs = [o["step_ms"] / n["step_ms"] for o, n in zip(runs["old"], runs["new"])
                     if "failed" not in o and "failed" not in n]
            row["speedup"] = statistics.median(pairs)
            row["speedup_range"] = (min(pairs), max(pairs))
        rows.append(row)
    print()
    print("| case | L | new step ms | new RTF | new RTF / L | old step ms | old RTF | old RTF / L | "
          "old step / new step (pairs: median, range) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        def f(key, fmt="{:.3g}"):
            return fmt.format(r[key]) if key in r else "-"
        ratio = (f"{r['speedup']:.2f} ({r['speedup_range'][0]:.2f}-{r['speedup_range'][1]:.2f})"
                 if "speedup" in r else "-")
        new_l = f"{r['new_rtf'] / r['L']:.2f}" if "new_rtf" in r else "-"
        old_l = f"{r['old_rtf'] / r['L']:.2f}" if "old_rtf" in r else "-"
        print(f"| {r['case']} | {r['L']:.3g} | {f('new_step_ms')} | {f('new_rtf')} | {new_l} | {f('old_step_ms')} | "
              f"{f('old_rtf')} | {old_l} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
