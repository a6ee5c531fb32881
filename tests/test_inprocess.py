"""The in-process runtime: its outputs, determinism, the paper's figures, and what
communication does to a converging formation."""

import csv
import signal

import numpy as np

import launch
from broker_free_sim import scenario
from runtime.inprocess import run_inprocess
from tests.support import SMALL, launch as launch_process, overrides, summary, ticks_written, wait_for

SUMMARY_KEYS = {"scenario", "seed", "runtime", "mode", "robots", "ticks", "duration_s", "wall_time_s",
                "real_time_factor", "step_time_ms", "tracking_error", "formation_error"}
SHORT = overrides("--duration", "2", *SMALL)


def run(tmp_path, name, path=None, **ov):
    out = tmp_path / name
    return run_inprocess(scenario.load(path, {**SHORT, **ov}), out, quiet=True, plots=False), out


def test_run_writes_summary_and_one_csv_row_per_tick(tmp_path):
    _, out = run(tmp_path, "a")
    saved = summary(out)
    assert SUMMARY_KEYS <= saved.keys() and saved["runtime"] == "inprocess" and saved["ticks"] == 20
    assert saved["numerics"] == 2  # the draws and arithmetic that made its figures (docs/numerics.md)
    assert set(saved["tracking_error"]) == {"initial", "max", "mean_last_half", "final"}
    assert set(saved["step_time_ms"]) == {"median", "p95"}
    rows = list(csv.DictReader(open(out / "metrics.csv")))
    assert len(rows) == 20 and [int(r["tick"]) for r in rows] == list(range(20))
    e_f = np.array([float(r["e_F"]) for r in rows])
    assert float(rows[0]["e_F"]) == saved["formation_error"]["initial"]
    assert e_f[10:].mean() == saved["formation_error"]["mean_last_half"] and e_f.max() == saved["formation_error"]["max"]
    # the row holds the state at tick k and the input applied until k + 1: the next row's pose follows
    x, y, th, v = (np.array([float(r[f"{c}_2"]) for r in rows]) for c in ("x", "y", "theta", "v"))
    np.testing.assert_allclose(x[1:], x[:-1] + 0.1 * np.cos(th[:-1]) * v[:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(y[1:], y[:-1] + 0.1 * np.sin(th[:-1]) * v[:-1], rtol=0, atol=1e-12)


def test_same_seed_same_metrics_other_seed_other_metrics(tmp_path):
    run(tmp_path, "a")
    run(tmp_path, "b")
    run(tmp_path, "c", seed=1)
    a, b, c = ((tmp_path / n / "metrics.csv").read_text() for n in "abc")
    assert a == b
    assert a != c


def test_launch_cli_runs_the_same_as_the_api_and_prints_its_summary(tmp_path, capsys):
    out = tmp_path / "cli"
    assert launch.main(["--inprocess", "--duration", "2", *SMALL, "--no-record", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result, api = run(tmp_path, "api")
    assert (out / "metrics.csv").read_text() == (api / "metrics.csv").read_text()
    assert f"{result['formation_error']['mean_last_half']:.4g}" in printed and str(out) in printed


def test_ring_scenario_runs_with_named_pattern(tmp_path):
    result, _ = run(tmp_path, "ring", **{"robots.count": 5, "formation.pattern": "polygon", "graph.kind": "ring"})
    assert result["robots"] == 5 and result["ticks"] == 20
    assert result["messages"]["sent"] == 5 * 20 * 21 and len(result["messages"]["links"]) == 10


def test_paper_scenario_gives_its_pinned_figures(tmp_path):
    """Paper section 3.4, full swarm, 60 s, seed 0: the deterministic figures of this
    implementation, numerics version 2 (broker_free_sim/streams.py; e_F falls from 0.2121 m).
    A change to the method or its draws moves them. Seed 0 is one draw: over seeds 0-39,
    e_T 0.0066 +- 0.0005 m and e_F 0.0204 +- 0.0005 m (docs/numerics.md)."""
    result, _ = run(tmp_path, "paper", duration=60.0, **{"swarm.particles": 100, "swarm.generations": 100})
    te, fe = result["tracking_error"], result["formation_error"]
    assert abs(fe["initial"] - 0.21213203435596428) < 1e-15
    for got, pinned in ((te["mean_last_half"], 0.010849519439639698), (fe["mean_last_half"], 0.016070560874945735),
                        (fe["final"], 0.013495648686763406), (te["max"], 0.11289136661957326)):
        assert abs(got - pinned) <= 1e-6 * pinned, (got, pinned)


def test_cooperation_beats_no_communication_on_the_converging_scenario(tmp_path):
    """paper_tuned, 20 s: every particle exchanged, 30 % of them lost, all of them lost.
    Measured (seeds 0, 1): e_F 3.0-3.2e-5, 6.0-8.1e-5, 3.5-4.0e-4 m."""
    full = {"duration": 20.0, "swarm.particles": 100, "swarm.generations": 100}
    perfect, lossy, cut = (run(tmp_path, name, "paper_tuned", **full, **{"network.faults.drop": drop})[0]
                           ["formation_error"]["mean_last_half"] for name, drop in (("p", 0.0), ("l", 0.3), ("c", 1.0)))
    assert perfect < cut / 5  # cooperation, not just each robot tracking its own slot
    assert perfect < lossy < cut / 2  # lost particles cost accuracy; what gets through still helps


def test_a_link_delay_costs_formation_accuracy(tmp_path):
    """paper_tuned, 10 s, seeds 0 and 1: a 10 ms delay (20 generations of 0.5 ms) leaves each
    robot steering by its neighbours' plans of 20 generations before. Measured: e_F 2.5-2.6e-5
    without, 3.5-3.8e-4 m with (20 s, seeds 0-2: 2.9-3.2e-5 against 4.2-4.5e-4)."""
    full = {"duration": 10.0, "swarm.particles": 100, "swarm.generations": 100}
    e_f = {(d, s): run(tmp_path, f"d{d}-s{s}", "paper_tuned", **full, seed=s, **{"network.faults.delay": d})[0]
           ["formation_error"]["mean_last_half"] for d in (0.0, 0.010) for s in (0, 1)}
    assert min(e_f[0.010, s] for s in (0, 1)) > 3 * max(e_f[0.0, s] for s in (0, 1))


def test_ctrl_c_stops_an_inprocess_run_and_keeps_its_completed_ticks(tmp_path):
    out = tmp_path / "run"
    p = launch_process("--inprocess", "--duration", "600", "--quiet", "--out", out)
    try:
        assert wait_for(lambda: ticks_written(out) >= 5, 60), "no tick was completed"
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130 and "SIGINT" in err
    rows = (out / "metrics.csv").read_text().splitlines()
    assert 5 <= summary(out)["ticks"] == len(rows) - 1 < 6000
    from rerun.chunk import RrdReader
    assert len(RrdReader(out / "run.rrd").store()) > 0  # the recording was closed with its footer
