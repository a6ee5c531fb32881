"""The distributed runtime: equivalence with in-process, shutdown, crash report, roles.

Every process is started through launch.py on 127.0.0.1 and cleaned up by PID."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from tests.support import (EXACT, SMALL, all_gone, distributed, finish, index_values, inprocess, make_credentials,
                           metrics, peer_config, pid_alive, png_size, run_to_end, running, start_roles, summary,
                           temporal, wait_for)


@pytest.mark.parametrize("args", [
    ["--duration", "3", *SMALL, *EXACT],                              # the paper scenario
    ["scenarios/ring5.toml", "--duration", "2", *SMALL, *EXACT],      # 5 robots on a ring
], ids=["paper", "ring5"])
def test_sync_run_matches_inprocess(tmp_path, args):
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    s = summary(tmp_path / "d")
    assert s["runtime"] == "distributed"
    m = s["messages"]
    robots, ticks, gens = s["robots"], s["ticks"], 20
    assert m["sent"] == robots * ticks * (gens + 1)
    assert m["missed"] == 0 and m["rejected"] == 0 and m["overflow"] == 0
    assert m == summary(tmp_path / "i")["messages"]  # bytes included
    assert set(s["step_time_ms"]) >= {"median", "p95", "compute", "wait"}
    pids = json.loads((tmp_path / "d" / "processes.json").read_text())["pids"]
    assert len(pids) == robots + 3  # launcher, its fork server, plant, agents
    assert not any(pid_alive(pid) for role, pid in pids.items() if role != "launcher")


def test_sigterm_ends_every_process_and_keeps_completed_ticks(tmp_path):
    out = tmp_path / "run"
    with running(out, "--duration", "60", "--no-record") as (p, pids):
        p.send_signal(signal.SIGTERM)
        p.communicate(timeout=15)
        assert p.returncode == 128 + signal.SIGTERM
        assert all_gone(pids)
        rows = (out / "metrics.csv").read_text().splitlines()
        assert 1 < len(rows) - 1 == summary(out)["ticks"] < 600


def test_sigint_like_ctrl_c_on_the_process_group(tmp_path):
    out = tmp_path / "run"
    with running(out, "--duration", "60", "--no-record", start_new_session=True) as (p, pids):
        os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        p.communicate(timeout=15)
        assert p.returncode == 128 + signal.SIGINT
        assert all_gone(pids)
        assert summary(out)["ticks"] >= 5


def test_a_dead_agent_is_reported_and_the_others_are_stopped(tmp_path):
    out = tmp_path / "run"
    with running(out, "--duration", "60", "--no-record") as (p, pids):
        os.kill(pids["agent:1"], signal.SIGKILL)
        _, err = p.communicate(timeout=20)
        assert p.returncode == 1
        assert "agent:1" in err and "SIGKILL" in err
        assert all_gone(pids)
        assert summary(out)["ticks"] > 0


def test_killing_the_launcher_takes_its_children_down(tmp_path):
    with running(tmp_path / "run", "--duration", "60", "--no-record", min_ticks=0) as (p, pids):
        time.sleep(1.0)
        p.kill()  # SIGKILL: the launcher cannot clean up; the parent-death signal must
        p.communicate(timeout=10)
        assert all_gone(pids, 10.0)


def test_roles_started_by_hand_with_credentials_give_the_launchers_result(tmp_path):
    args = ["--duration", "2", *SMALL, *EXACT]
    creds = make_credentials(tmp_path, "byhand", *args)
    modes = {path.name: path.stat().st_mode & 0o777 for path in creds.iterdir()}
    assert modes == dict.fromkeys(["plant.json", "logger.json", "agent-0.json", "agent-1.json", "agent-2.json"], 0o600)
    procs, _ = start_roles(["plant", "agent:0", "agent:1", "agent:2"], "byhand", args, tmp_path / "roles", creds)
    assert finish(procs) == [0, 0, 0, 0]
    assert (tmp_path / "roles" / "metrics.csv").read_text() == inprocess(tmp_path, "i", *args)
    assert summary(tmp_path / "roles")["authenticated"] is True


def test_missing_peers_fail_with_status_1_and_a_clear_error(tmp_path):
    code, _, err = run_to_end("--role", "plant", "--run-id", "alone", "--listen", "tcp/127.0.0.1:0", "--insecure",
                              "--ready-timeout", "1", "--quiet", "--no-record", "--out", tmp_path / "x")
    assert code == 1
    error = next(line for line in err.splitlines() if line.startswith("plant: error:"))
    assert "waited 1 s, since " in error  # who waits, since when, for whom, what it saw
    assert "for agent 0 ready, agent 1 ready, agent 2 ready:" in error
    assert "seen 0 of 3 awaited" in error and "0 Zenoh link(s) open" in error


def test_bad_role_exits_2(tmp_path):
    code, _, err = run_to_end("--role", "agent:7", "--run-id", "x")
    assert code == 2 and "agent:7" in err


def test_distributed_run_leaves_recording_and_figures(tmp_path):
    from rerun.chunk import RrdReader
    out = tmp_path / "rec"
    code, _, err = run_to_end("--duration", "2", *SMALL, "--quiet", "--out", out)
    assert code == 0, err
    pids = json.loads((out / "processes.json").read_text())["pids"]
    assert "logger" in pids and not pid_alive(pids["logger"])
    series = temporal(out / "run.rrd")
    assert index_values(series["/metrics/e_F"], "tick") == list(range(20))
    assert index_values(series["/world/plans/2"], "tick") == list(range(20))
    assert len(RrdReader(out / "run.rrd").blueprints()) == 1  # one layout: the viewer opens on it
    for name in ("trajectories.png", "errors.png"):  # their content: test_viz
        assert png_size(out / name) == (1200, 800)
    levels = [(level[0], text[0]) for ch in series["/log"] for text, level in zip(
        *(ch.to_record_batch().column(c).to_pylist() for c in ("TextLog:text", "TextLog:level")))]
    assert levels and not [text for level, text in levels if level != "INFO"]  # a clean run: no warning, no "lost"


def test_ctrl_c_on_a_recorded_run_leaves_a_valid_recording_and_no_process(tmp_path):
    import subprocess
    out = tmp_path / "rec"
    with running(out, "--duration", "60", min_ticks=25, start_new_session=True) as (p, pids):
        os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        p.communicate(timeout=20)
        assert p.returncode == 128 + signal.SIGINT
        assert all_gone(pids)
        verify = subprocess.run(["rerun", "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True,
                                timeout=60)
        assert verify.returncode == 0, verify.stderr
        ticks = summary(out)["ticks"]
        logged = index_values(temporal(out / "run.rrd")["/metrics/e_F"], "tick")
        assert logged == list(range(len(logged))) and 25 <= len(logged) <= ticks  # every tick up to the stop


def matched(publisher, timeout=30.0) -> bool:
    """Wait until the run's subscribers have reached this publisher (bounded)."""
    return wait_for(lambda: publisher.matching_status, timeout, step=0.02)


def test_malformed_messages_are_rejected_counted_and_change_nothing(tmp_path):
    import numpy as np
    import zenoh

    from broker_free_sim import codec
    from broker_free_sim.messages import Best
    from runtime.transport import zenoh_config
    args = ["--duration", "15", *SMALL, *EXACT]
    out = tmp_path / "d"
    # --insecure: this peer is not of the run, so in an authenticated run nothing it sends
    # would arrive at all (test_security); here it does, and the decoder must refuse it
    garbage = [b"", b"\x00\xff" * 40, b"\x93\x01\x02", b"\x81\xa1v\xcb" + b"\x7f" * 8, b"not msgpack at all"]
    with running(out, *args, "--no-record", "--insecure", min_ticks=3) as (p, pids):
        info = json.loads((out / "processes.json").read_text())
        prefix = f"cpso/{info['run_id']}/"
        # a well-formed best of robot 0, on robot 2's key: a robot speaking for another
        impostor = codec.encode(Best(0, 10**6, 1, np.zeros(3), np.zeros(18), 0.0, False, 10**9))
        # the run's peers link along the graph and relay nothing: reach every one of them (loopback only)
        with zenoh.open(zenoh_config(None, list(info["endpoints"].values()))) as s:
            pubs = {key: s.declare_publisher(prefix + key) for key in ("best/0", "best/2", "state/1", "control/2")}
            assert wait_for(lambda: len(list(s.info.peers_zid())) >= 4, 30), "this peer never met the run's peers"
            assert all(matched(pub) for pub in pubs.values()), "the run's subscribers never reached this peer"
            for i in range(60):  # bounded: 60 puts on each key
                for key, pub in pubs.items():
                    pub.put(impostor if key == "best/2" and i % 2 else garbage[i % len(garbage)])
            assert p.poll() is None, "the run ended before the garbage was sent"
        p.communicate(timeout=90)
        assert p.returncode == 0
    s = summary(out)
    # best/0 and best/2 reach two agents each, state/1 one agent, control/2 the plant: 6 x 60
    assert s["messages"]["rejected"] == 6 * 60 and s["ticks"] == 150
    assert (out / "metrics.csv").read_text() == inprocess(tmp_path, "i", *args)


def test_an_alive_but_silent_agent_gets_the_fallback_and_its_particles_are_missed(tmp_path):
    """Robot 1's agent holds its liveliness tokens and never speaks: the plant waits out
    control_timeout every tick and applies the fallback (standstill: it never had a plan);
    its neighbours miss its particle every generation but go on."""
    import zenoh

    from broker_free_sim import scenario
    ticks, gens, control_timeout = 5, 5, 1.0
    args = ["--duration", str(ticks * 0.1), "--particles", "10", "--generations", str(gens),
            "--exchange-timeout", "0.02", "--control-timeout", str(control_timeout)]
    creds, out = make_credentials(tmp_path, "silent", *args), tmp_path / "silent"
    procs, eps = start_roles(["plant", "agent:0", "agent:2"], "silent", args, out, creds)
    # the silent agent: a peer of the run with robot 1's credentials, on loopback
    with zenoh.open(peer_config(eps, creds / "agent-1.json", scenario.load(None))) as s:
        tokens = [s.liveliness().declare_token(f"cpso/silent/alive/{name}") for name in ("1", "1/ready")]
        try:
            assert finish(procs) == [0, 0, 0]
        finally:
            for t in tokens:
                t.undeclare()
    s = summary(out)
    assert s["ticks"] == ticks and s["fallback_ticks"] == ticks  # robot 1's, every tick
    assert s["step_time_ms"]["median"] >= 1e3 * control_timeout
    cols = metrics(out)
    for name in ("x_1", "y_1", "theta_1", "v_1", "omega_1"):  # robot 1 stood still
        assert (cols[name] == cols[name][0]).all() and (name[0] not in "vo" or cols[name][0] == 0), name
    assert (cols["x_0"] != cols["x_0"][0]).any()  # robot 0 moved
    for link in ("1->0", "1->2"):
        assert s["messages"]["links"][link]["received"] == 0
        assert s["messages"]["links"][link]["missed"] == ticks * gens


def test_a_team_of_one_runs_distributed_as_inprocess(tmp_path):
    """--robots 1: one agent with no links, the plant and the launcher; it ran its ticks and
    then the plant died in the summary (link_prediction_errors of no links)."""
    args = ["--robots", "1", "--duration", "0.5", "--particles", "5", "--generations", "3", *EXACT]
    assert distributed(tmp_path, "d", *args) == inprocess(tmp_path, "i", *args)
    s = summary(tmp_path / "d")
    assert s["robots"] == 1 and s["ticks"] == 5 and s["messages"]["links"] == {}
    assert s["prediction_error"]["links"] == {}
