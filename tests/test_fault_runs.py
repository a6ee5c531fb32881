"""Runs under communication faults and agent failures, in both runtimes.

Each test asserts figures that could fail: exact equality between runtimes where the
design promises it, counts that must match the fault model's own, and error bounds
derived from a deterministic in-process baseline (with the margin stated) where wall
time decides the details: never a bound relative to a transient of the run itself."""

from __future__ import annotations

import contextlib
import os
import signal

import numpy as np
import pytest

from broker_free_sim.faults import FaultModel
from broker_free_sim.metrics import formation_error
from tests.support import (EXACT, SMALL, distributed, inprocess, launch_main, metrics, run_to_end, running, scenario_of,
                           summary, temporal)


@pytest.mark.parametrize("faults", [["--delay", "10", "--jitter", "5", "--drop", "0.2"], ["--bandwidth", "250"]],
                         ids=["delay-jitter-drop", "bandwidth"])
def test_sync_delays_and_bandwidth_are_simulated_alike_in_both_runtimes(tmp_path, faults):
    """A delay or a slow link changes what the robots know (the run differs from the one
    without), the same in both runtimes: every value and every count, bytes included."""
    args = ["--duration", "2", *SMALL, *EXACT]
    csv = distributed(tmp_path, "d", *args, *faults)
    assert csv == inprocess(tmp_path, "i", *args, *faults)
    assert csv != inprocess(tmp_path, "perfect", *args)
    s = summary(tmp_path / "d")
    assert s["messages"] == summary(tmp_path / "i")["messages"]
    assert s["messages"]["missed"] > 0  # rounds that went on without a newer particle


def test_sync_with_30_percent_drops_matches_inprocess(tmp_path):
    args = ["--duration", "3", *SMALL, *EXACT, "--drop", "0.3"]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    m = summary(tmp_path / "d")["messages"]
    assert 0.25 < m["dropped"] / (m["received"] + m["dropped"]) < 0.35
    assert m == summary(tmp_path / "i")["messages"]


def test_async_with_delay_and_jitter_keeps_the_formation(tmp_path):
    """Async, 2 ms + exponential 2 ms per message: each agent uses the freshest particle it
    has. Bound: 5x the formation error of the in-process run without any communication
    (measured here: 1.6-1.8x; a controller that lost the formation is at 100x)."""
    args = ["paper_tuned", "--duration", "5"]
    distributed(tmp_path, "a", *args, "--mode", "async", "--delay", "2", "--jitter", "2",
                "--jitter-distribution", "exponential")
    inprocess(tmp_path, "cut", *args, "--drop", "1")
    s = summary(tmp_path / "a")
    assert s["ticks"] == 50 and s["mode"] == "async"
    assert s["formation_error"]["mean_last_half"] < 5 * summary(tmp_path / "cut")["formation_error"]["mean_last_half"]
    assert s["messages"]["missed"] > 0  # rounds without a newer particle: it was still on its way


def expected_drops(sc, ticks, generations):
    """Replay the fault model over every message each agent sent: the drops per link."""
    model = FaultModel(sc.network.faults, sc.seed)
    per_link = {}
    for k in range(ticks):
        for g in range(generations + 1):
            seq = k * (generations + 1) + g + 1
            for j, nbrs in enumerate(sc.neighbours):
                for i in nbrs:  # message of sender j seen by receiver i
                    if not model.decide(j, i, seq, k * sc.dt).delivered:
                        per_link[f"{j}->{i}"] = per_link.get(f"{j}->{i}", 0) + 1
    return per_link


@pytest.mark.parametrize("runtime", ["inprocess", "distributed"])
def test_burst_loss_and_partition_counts_match_the_fault_model(tmp_path, runtime):
    args = ["--duration", "3", *SMALL, *EXACT, "--burst", "0.05", "0.3", "--partition", "0|1,2@1-2"]
    (inprocess if runtime == "inprocess" else distributed)(tmp_path, "r", *args)
    s = summary(tmp_path / "r")
    want = expected_drops(scenario_of(*args), s["ticks"], 20)
    got = {link: c["dropped"] for link, c in s["messages"]["links"].items() if c["dropped"]}
    assert got == want
    assert want["0->1"] >= 21 * 10 and want["1->0"] >= 21 * 10  # the partition alone: 10 ticks x 21
    assert want.get("1->2", 0) < 21 * 10  # within a group only the bursts
    assert s["ticks"] == 30


def test_total_loss_is_uncoordinated_tracking_as_in_process(tmp_path):
    """Every particle dropped: no agent waits for one. A single wait would last the whole
    exchange timeout, 600 s, far beyond the 120 s the run is given: it would fail. (With
    30 s a run of 40 ticks on a loaded machine could reach the bound without waiting.)"""
    args = ["--duration", "4", *SMALL, "--drop", "1"]
    csv = distributed(tmp_path, "cut", *args, "--exchange-timeout", "600", timeout=120)  # a wait: killed, fails
    s = summary(tmp_path / "cut")
    m = s["messages"]
    assert s["ticks"] == 40 and m["received"] == 0 and m["dropped"] == m["sent"] * 2
    assert csv == inprocess(tmp_path, "i", *args)  # each robot tracks its own slot, the same in both runtimes


def survivors_error(out, sc, alive):
    """Per-tick formation error over the edges between the given robots only."""
    cols = metrics(out)
    edges = [(i, j) for i in alive for j in sc.neighbours[i] if i < j and j in alive]
    poses = np.stack([np.column_stack([cols[f"{c}_{j}"] for c in ("x", "y", "theta")]) for j in range(sc.robots)], 1)
    return np.array([formation_error(p, sc.offsets, sc.reference.poses(t), edges) for p, t in zip(poses, cols["t"])])


def test_killed_agent_is_survived_and_reported(tmp_path):
    """Robots 0 and 2 keep their formation once robot 1's agent is killed: bound 2x the
    survivors' error in the in-process run of the same kill, plus 0.1 mm (the agent may
    die a moment later in the distributed run). Robot 1 runs on the fallback from the kill
    on, as in-process, or from one tick later if its control of the kill's tick got out."""
    args = ["paper_tuned", "--duration", "8", "--kill", "1@2"]
    out = tmp_path / "k"
    code, _, err = run_to_end(*args, "--quiet", "--out", out)
    assert code == 0, err
    inprocess(tmp_path, "i", *args)
    s = summary(out)
    events = [(e["robot"], e["event"]) for e in s["agent_events"]]
    assert (1, "killed") in events and (1, "lost") in events
    same_kill = summary(tmp_path / "i")["fallback_ticks"]
    assert s["ticks"] == 80 and same_kill - 1 <= s["fallback_ticks"] <= same_kill
    sc = scenario_of(*args)
    bound = 2 * survivors_error(tmp_path / "i", sc, (0, 2))[40:].max() + 1e-4
    assert survivors_error(out, sc, (0, 2))[40:].max() < bound
    texts = [str(v) for ch in temporal(out / "run.rrd")["/log"]
             for v in ch.to_record_batch().column("TextLog:text").to_pylist()]
    assert any("robot 1" in t and ("lost" in t or "killed" in t) for t in texts)


def test_killed_and_restarted_agent_rejoins_and_the_formation_recovers(tmp_path):
    """The outage lasts from the kill to the rejoin, which wall time decides. Baseline: the
    in-process run with the same outage (restart at the tick the agent rejoined); the
    distributed run ends within 2x its formation error, plus 0.1 mm."""
    args = ["paper_tuned", "--duration", "14", "--kill", "1@2"]
    distributed(tmp_path, "kr", *args, "--restart", "1@3", timeout=120)
    s = summary(tmp_path / "kr")
    events = [(e["robot"], e["event"]) for e in s["agent_events"]]
    assert events[:3] == [(1, "killed"), (1, "lost"), (1, "restarted")] and (1, "joined") in events
    joined = next(e["t"] for e in s["agent_events"] if e["event"] == "joined")
    assert 3.0 <= joined < 13.0  # the agent came back while the run went on
    inprocess(tmp_path, "same_outage", *args, "--restart", f"1@{joined:g}")
    end = metrics(tmp_path / "kr")["e_F"][-10:].mean()
    baseline = metrics(tmp_path / "same_outage")["e_F"][-10:].mean()
    assert end < 2 * baseline + 1e-4
    assert s["fallback_ticks"] >= 10  # robot 1 was out for at least the second between kill and restart


def test_frozen_agent_is_detected_through_the_lease(tmp_path):
    out = tmp_path / "f"
    with running(out, "--duration", "8", *SMALL, "--no-record", min_ticks=20) as (p, pids):
        os.kill(pids["agent:2"], signal.SIGSTOP)
        assert p.poll() is None, "the run ended before the agent was frozen"
        try:
            p.communicate(timeout=90)
        finally:
            with contextlib.suppress(ProcessLookupError):  # the launcher may have reaped it
                os.kill(pids["agent:2"], signal.SIGCONT)
        s = summary(out)
        assert p.returncode == 0 and s["ticks"] == 80  # every tick was stepped
        assert (2, "lost") in [(e["robot"], e["event"]) for e in s["agent_events"]]


def test_realtime_keeps_the_wall_clock_with_the_paper_swarm(tmp_path):
    """30 ticks of 0.1 s on the wall clock: tick k starts k x 0.1 s after tick 0, never
    earlier (the plant's trace holds the wall time of each step, which ends within its
    tick: tick 0's up to 0.1 s after the start), every deadline missed is a fallback, and
    the run, how many misses it had being the machine's doing, replays bit for bit from its
    trace. No bound depends on how loaded the machine is."""
    from runtime import trace
    csv = distributed(tmp_path, "rt", "--duration", "3", "--mode", "realtime")
    s = summary(tmp_path / "rt")
    assert s["fallback_ticks"] == s["deadline_misses"]
    walls = trace.read(tmp_path / "rt").plant.columns["wall_ns"]
    assert len(walls) == 30 and ((walls - walls[0]) >= (np.arange(30) - 1) * 0.1e9).all()
    assert s["wall_time_s"] >= 2.9
    code, err = launch_main("--replay", tmp_path / "rt", "--out", tmp_path / "again", "--quiet", "--no-record")
    assert code == 0, err
    assert (tmp_path / "again" / "metrics.csv").read_text() == csv


def test_realtime_with_an_impossible_swarm_counts_misses_and_falls_back(tmp_path):
    """Realtime mode keeps the wall clock, so what it counts is the machine's: here a swarm
    of 20,000 particles (the largest telemetry of 100,000 would not fit a message), whose
    single generation takes far longer (about 5 ms on this machine) than the 1 ms tick
    (--speed 100) on any machine, so every control misses its tick and
    every tick runs on the fallback."""
    distributed(tmp_path, "rt", "--duration", "2", "--mode", "realtime", "--particles", "20000", "--speed", "100")
    s = summary(tmp_path / "rt")
    assert s["ticks"] == 20 and s["deadline_misses"] == 20 * 3 and s["fallback_ticks"] == s["deadline_misses"]
    assert s["wall_time_s"] >= 19 * 0.1 / 100  # the plant kept the (100x) wall clock, waiting for no one
