"""The fault sweep (bench/faults.py): a tiny grid run through main() into a temporary
folder, its three outputs read back, and the flags it must refuse."""

from __future__ import annotations

import csv
import json
import struct

import pytest

from bench import faults as sweep

TINY = ["--delays", "2", "--seeds", "0", "--runtime", "inprocess", "--mode", "async",
        "--duration", "1", "--particles", "10", "--generations", "5", "--jobs", "2"]
DROPS = (0.0, 0.3)


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    status = sweep.main(["--drops", *map(str, DROPS), *TINY, "--out", str(out)])
    return status, out


def rows_of(out):
    with open(out / "sweep.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_tiny_sweep_succeeds_with_a_row_per_run(tiny_sweep):
    status, out = tiny_sweep
    assert status == 0
    rows = rows_of(out)
    assert [(float(r["drop"]), float(r["delay_ms"]), int(r["seed"])) for r in rows] == [(d, 2.0, 0) for d in DROPS]
    assert all(r["status"] == "ok" for r in rows)
    for r in rows:  # each row's figures are its run's
        s = json.loads((out / "runs" / f"drop{float(r['drop']):g}-delay2-seed0" / "summary.json").read_text())
        assert float(r["e_F_mean_last_half"]) == s["formation_error"]["mean_last_half"]
        assert float(r["e_F_max"]) == s["formation_error"]["max"]
        assert float(r["step_time_median_ms"]) == s["step_time_ms"]["median"]


def test_only_the_lossy_links_drop_messages(tiny_sweep):
    _, out = tiny_sweep
    dropped = {float(r["drop"]): int(r["dropped"]) for r in rows_of(out)}
    assert dropped[0.0] == 0
    assert dropped[0.3] > 0


def test_markdown_has_a_table_row_per_drop_and_delay(tiny_sweep):
    _, out = tiny_sweep
    lines = (out / "sweep.md").read_text().splitlines()
    for drop in DROPS:
        assert sum(line.startswith(f"| {drop:g} | 2 | 1/1 |") for line in lines) == 1


def test_plot_is_a_png_of_the_fixed_size(tiny_sweep):
    _, out = tiny_sweep
    data = (out / "sweep.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (sweep.FIGSIZE[0] * sweep.DPI, sweep.FIGSIZE[1] * sweep.DPI)


def test_a_failed_run_is_a_row_not_an_exception(tmp_path):
    row = sweep.run_point({"dt": -1.0}, "inprocess", sweep.Point(0.0, 0.0, 0), str(tmp_path / "r"))
    assert row["status"] == "failed" and "dt" in row["error"]


@pytest.mark.parametrize("flags, named", [
    (["--drops", "-0.1"], "--drops"),
    (["--drops", "1.5"], "--drops"),
    (["--delays", "-1"], "--delays"),
    (["--drops"], "--drops"),
    (["--seeds"], "--seeds"),
    (["--jobs", "0"], "--jobs"),
])
def test_bad_flags_exit_2_naming_the_flag(flags, named, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        sweep.main([*flags, "--out", str(tmp_path)])
    assert e.value.code == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "sweep.csv").exists()


def test_bad_scenario_exits_2_with_its_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("dt = -0.1\n")
    assert sweep.main([str(bad), "--out", str(tmp_path / "out")]) == 2
    assert "scenario field 'dt'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
