"""The sweep (experiments/sweep.py): a tiny grid run through main() into a temporary folder, its
statistics recomputed from the runs, and the flags and grid values it must refuse."""

from __future__ import annotations

import csv
import json
import math
import struct

import numpy as np
import pytest

from experiments import sweep
from tests.support import summary

TINY = ["--seeds", "0", "1", "2", "--duration", "1", "--particles", "10", "--generations", "5", "--jobs", "2"]
GRID = ["--grid", "drop=0,0.5", "--grid", "exchange-every=1,5"]


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    status = sweep.main([*GRID, *TINY, "--out", str(out)])
    return status, out


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_tiny_sweep_runs_every_cell_and_seed(tiny_sweep):
    status, out = tiny_sweep
    assert status == 0
    runs = read_csv(out / "runs.csv")
    assert [(float(r["drop"]), int(r["exchange-every"]), int(r["seed"])) for r in runs] == [
        (d, k, s) for d in (0.0, 0.5) for k in (1, 5) for s in (0, 1, 2)]
    for r in runs:  # each row's figures are its run's
        s = summary(out / "runs" / f"drop{float(r['drop']):g}-exchange-every{r['exchange-every']}-seed{r['seed']}")
        assert r["status"] == "ok" and s["seed"] == int(r["seed"]) and s["exchange_every"] == int(r["exchange-every"])
        assert float(r["e_F"]) == s["formation_error"]["mean_last_half"]
        assert float(r["closed_loop_cost"]) == s["closed_loop_cost"]["mean_last_half"]
        assert float(r["prediction_error"]) == s["prediction_error"]["mean_last_half"]
        assert float(r["rounds"]) == {1: 6, 5: 2}[int(r["exchange-every"])]  # G / K + 1 bests per step
        assert (s["messages"]["dropped"] > 0) == (float(r["drop"]) > 0)


def test_cells_hold_the_mean_and_the_95_percent_interval_of_their_runs(tiny_sweep):
    _, out = tiny_sweep
    runs, cells = read_csv(out / "runs.csv"), read_csv(out / "sweep.csv")
    assert len(cells) == 4
    t_975_2 = 4.302652729911275  # Student's t, 97.5 % quantile, 2 degrees of freedom
    for c in cells:
        mine = [r for r in runs if (r["drop"], r["exchange-every"]) == (c["drop"], c["exchange-every"])]
        assert int(c["runs"]) == int(c["ok"]) == 3
        for name in ("e_T", "e_F", "closed_loop_cost", "prediction_error", "step_ms"):
            x = np.array([float(r[name]) for r in mine])
            assert math.isclose(float(c[f"{name}_mean"]), x.mean(), rel_tol=1e-12)
            assert math.isclose(float(c[f"{name}_ci95"]), t_975_2 * x.std(ddof=1) / math.sqrt(3), rel_tol=1e-9)
    md = (out / "sweep.md").read_text().splitlines()
    for c in cells:
        assert sum(line.startswith(f"| {c['drop']} | {c['exchange-every']} | 3/3 |") for line in md) == 1


def test_plot_is_a_png_of_the_fixed_size(tiny_sweep):
    _, out = tiny_sweep
    data = (out / "sweep.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert struct.unpack(">II", data[16:24]) == (sweep.FIGSIZE[0] * sweep.DPI, sweep.FIGSIZE[1] * sweep.DPI)


def test_an_interval_needs_two_runs():
    assert sweep.interval([0.5]) == (0.5, None)
    mean, ci = sweep.interval([1.0, 3.0])
    assert mean == 2.0 and math.isclose(ci, 12.706204736174705 * math.sqrt(2) / math.sqrt(2))


def test_no_axis_is_named_like_a_figure():
    """runs.csv holds both: a shared name would make the axis unreadable (generations)."""
    assert not set(sweep.AXES) & set(sweep.FIGURES)


def test_equal_values_have_no_spread():
    assert sweep.interval([54.2, 54.2, 54.2]) == (54.2, 0.0)  # not the float sum's 1e-15


def test_a_named_setting_is_an_axis(tmp_path):
    """--grid first-step=standstill,random: each run gets its value, the two cells differ,
    and the plot puts them side by side."""
    out = tmp_path / "s"
    assert sweep.main(["--grid", "first-step=standstill,random", *TINY, "--out", str(out)]) == 0
    runs = read_csv(out / "runs.csv")
    assert [(r["first-step"], int(r["seed"])) for r in runs] == [(v, s) for v in ("standstill", "random") for s in (0, 1, 2)]
    for r in runs:
        sc = json.loads((out / "runs" / f"first-step{r['first-step']}-seed{r['seed']}" / "scenario.json").read_text())
        assert sc["swarm"]["first_step"] == r["first-step"]
    by = {v: [float(r["e_T"]) for r in runs if r["first-step"] == v] for v in ("standstill", "random")}
    assert by["standstill"] != by["random"]
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_failed_run_is_a_row_not_an_exception(tmp_path):
    row = sweep.run_point({"dt": -1.0}, "inprocess", str(tmp_path / "r"))
    assert row["status"] == "failed" and "dt" in row["error"]


@pytest.mark.parametrize("argv, named", [
    (["--grid", "drop=0,1.5"], "--grid drop=1.5: scenario field 'network.faults.drop'"),
    (["--grid", "exchange-every=0"], "--grid exchange-every=0: scenario field 'swarm.exchange_every'"),
    (["--grid", "drop=0,x"], "--grid"),
    (["--grid", "colour=1,2"], "--grid"),
    (["--grid", "burst=0.1"], "--grid"),
    (["--grid", "first-step=standstill,walk"], "first-step takes standstill, random"),
    (["--grid", "drop=0", "--grid", "drop=1"], "given twice"),
    (["--grid", "drop=0", "--drop", "0.1"], "either as --grid or as a flag"),
    (["--particles", "0"], "(set by --particles)"),
    (["--jobs", "0"], "--jobs"),
])
def test_bad_flags_and_grid_values_exit_2_naming_them(argv, named, tmp_path, capsys):
    try:
        status = sweep.main([*argv, "--out", str(tmp_path)])
    except SystemExit as e:  # argparse's own errors
        status = e.code
    assert status == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "runs.csv").exists()


def test_welch_difference_by_hand():
    """a = 1..4, b = 2, 4, 6, 8: means 2.5 and 5, variances 5/3 and 20/3, so the standard
    error is sqrt(5/12 + 5/3) = 1.4434, the Welch-Satterthwaite degrees of freedom
    (25/12)^2 / ((5/12)^2 / 3 + (5/3)^2 / 3) = 4.4118, t = 2.5 / 1.4434 = 1.7321; with the
    same spreads 7 seeds a side make the difference significant (6 do not)."""
    from scipy.stats import t, ttest_ind

    from experiments.compare import seeds_needed, welch
    d = welch([1, 2, 3, 4], [2, 4, 6, 8])
    se, dof = math.sqrt(5 / 12 + 5 / 3), (25 / 12) ** 2 / ((5 / 12) ** 2 / 3 + (5 / 3) ** 2 / 3)
    assert (d.mean_a, d.mean_b, d.difference) == (2.5, 5.0, -2.5)
    assert math.isclose(dof, 4.4118, rel_tol=1e-4) and math.isclose(2.5 / se, 1.7321, rel_tol=1e-4)
    assert math.isclose(d.ci95, t.ppf(0.975, dof) * se, rel_tol=1e-12)
    assert math.isclose(d.p, 2 * t.sf(2.5 / se, dof), rel_tol=1e-12)
    assert math.isclose(d.p, ttest_ind([1, 2, 3, 4], [2, 4, 6, 8], equal_var=False).pvalue, rel_tol=1e-9)
    assert not d.significant and d.seeds_needed == 7
    assert seeds_needed(5 / 3, 20 / 3, 2.5) == 7 and seeds_needed(1.0, 1.0, 0.0) is None


def test_compare_reads_a_sweep_and_names_a_bad_baseline(tmp_path, capsys):
    import csv

    from experiments import compare
    with open(tmp_path / "runs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["drop", "seed", "status", "e_T", "e_F", "closed_loop_cost", "wall_s", "run_dir", "error"])
        for drop, values in (("0", [1.0, 1.1, 0.9]), ("0.3", [2.0, 2.2, 1.8]), ("0.6", [1.05, 0.95, 1.0])):
            for seed, v in enumerate(values):
                w.writerow([drop, seed, "ok", v, v, v, 1.0, "", ""])
    assert compare.main([str(tmp_path), "--baseline", "drop=0.0", "--figures", "e_F"]) == 0
    rows = {r["cell"]: r for r in read_csv(tmp_path / "compare.csv")}
    assert set(rows) == {"drop=0.3", "drop=0.6"} and float(rows["drop=0.3"]["difference"]) == pytest.approx(1.0)
    assert float(rows["drop=0.3"]["p"]) < 0.05 < float(rows["drop=0.6"]["p"])
    assert "| drop=0.3 | e_F | 1 | 2 | +1 ± " in (tmp_path / "compare.md").read_text()
    assert compare.main([str(tmp_path), "--baseline", "drop=0.9"]) == 2
    assert "no such value of drop" in capsys.readouterr().err
    assert compare.main([str(tmp_path), "--baseline", "delay=0"]) == 2


def children_of(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(c) for c in f.read().split()]
    except OSError:
        return []


def test_the_pool_workers_end_with_a_killed_sweep(tmp_path):
    """SIGKILL of the sweep (no handler runs) still ends its pool's workers: each asked for its
    parent-death signal; before, they ran their runs on as orphans. Each worker's run gets its
    share of the cores (threads_per_run)."""
    import signal
    import subprocess
    import sys

    from experiments.dispatch import threads_per_run
    from tests.support import kill_all, pid_alive, wait_for
    assert threads_per_run(1) >= 1 and threads_per_run(10_000) == 1
    p = subprocess.Popen([sys.executable, "-m", "experiments.sweep", "--seeds", "0", "1", "2", "3", "--duration", "60",
                          "--jobs", "2", "--out", str(tmp_path / "s")], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    workers = []
    try:
        # the pool's two workers (and multiprocessing's resource tracker, which ends by itself)
        assert wait_for(lambda: len(children_of(p.pid)) >= 2, 60), "the sweep started no pool"
        workers = children_of(p.pid)
        # both in the middle of a run (each streams its metrics.csv)
        assert wait_for(lambda: len(list((tmp_path / "s" / "runs").glob("*/metrics.csv"))) >= 2, 60)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
        assert wait_for(lambda: not any(pid_alive(w) for w in workers), 10), "a worker outlived the sweep"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        kill_all(workers)
