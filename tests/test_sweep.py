"""The sweep (bench/sweep.py): a tiny grid run through main() into a temporary folder, its
statistics recomputed from the runs, and the flags and grid values it must refuse."""

from __future__ import annotations

import csv
import json
import math
import struct

import numpy as np
import pytest

from bench import sweep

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
        s = json.loads((out / "runs" / f"drop{float(r['drop']):g}-exchange-every{r['exchange-every']}-seed{r['seed']}"
                        / "summary.json").read_text())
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


def test_a_failed_run_is_a_row_not_an_exception(tmp_path):
    row = sweep.run_point({"dt": -1.0}, "inprocess", str(tmp_path / "r"))
    assert row["status"] == "failed" and "dt" in row["error"]


@pytest.mark.parametrize("argv, named", [
    (["--grid", "drop=0,1.5"], "--grid drop=1.5: scenario field 'network.faults.drop'"),
    (["--grid", "exchange-every=0"], "--grid exchange-every=0: scenario field 'swarm.exchange_every'"),
    (["--grid", "drop=0,x"], "--grid"),
    (["--grid", "colour=1,2"], "--grid"),
    (["--grid", "burst=0.1"], "--grid"),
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
