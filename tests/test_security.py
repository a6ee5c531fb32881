"""Authenticated runs: a process outside the run cannot join it, a role cannot speak for
another, and no secret leaves the launcher except through the spawn pipe.

The rogue peers are the test's own Zenoh sessions on loopback; they know every endpoint
and the run id, as a process on the same machine reading processes.json would."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
import zenoh

from broker_free_sim import codec
from broker_free_sim.messages import Best, Control, State
from runtime import certificates
from tests.support import (EXACT, SMALL, finish, inprocess, make_credentials, peer_config, run_to_end, running,
                           start_roles, summary, wait_for)

SECRET_MARKERS = (b"PRIVATE KEY", b"LS0tLS1CRUdJTi")  # a PEM key, and base64 of '-----BEGIN' (the config's form)


def forged(run_id: str, robot: int, tick: int, seq: int) -> dict[str, bytes]:
    """Well-formed messages speaking for `robot`: full speed and a hard turn, a far pose."""
    plan = np.concatenate([np.full(9, 10.0), np.full(9, 3.14)])
    return {f"control/{robot}": codec.encode(Control(robot, tick, 10.0, 3.14, plan, 0.0, np.zeros((2, 10, 2)))),
            f"best/{robot}": codec.encode(Best(robot, tick, 1, np.array([5.0, 5.0, 0.0]), plan, 0.0, False, seq)),
            f"state/{robot}": codec.encode(State(robot, tick, tick * 0.1, np.array([5.0, 5.0, 0.0])))}


def attack(session, run_id: str, robot: int, until, puts: int = 400) -> None:
    """Publish forged messages for `robot` on its keys, at every tick it could act, until
    `until()` (bounded by `puts` rounds)."""
    prefix = f"cpso/{run_id}/"
    pubs = {key: session.declare_publisher(prefix + key) for key in forged(run_id, robot, 0, 0)}
    for n in range(puts):
        if until():
            break
        for tick in range(max(0, n // 4 - 2), n // 4 + 3):  # around the run's current tick, roughly
            for key, data in forged(run_id, robot, tick, 10**6 + n).items():
                pubs[key].put(data)
        time.sleep(0.02)


def test_a_peer_without_the_runs_credentials_cannot_join_or_steer(tmp_path):
    args = ["--duration", "6", *SMALL, *EXACT]
    out = tmp_path / "d"
    with running(out, *args, "--no-record", min_ticks=3) as (p, pids):
        info = json.loads((out / "processes.json").read_text())
        endpoints = list(info["endpoints"].values())
        assert all(e.startswith("tls/127.0.0.1:") for e in endpoints)
        other_run = certificates.make("another-run", ["agent:1"])["agent:1"]  # a valid-looking role from another CA
        other_file = tmp_path / "other.json"
        other_run.save(other_file)
        plain = peer_config([e.replace("tls/", "tcp/") for e in endpoints])  # plain TCP to the TLS ports
        foreign = peer_config(endpoints, other_file)  # TLS with a certificate the run did not sign
        with zenoh.open(plain) as s1, zenoh.open(foreign) as s2:
            for s in (s1, s2):
                attack(s, info["run_id"], 1, lambda: p.poll() is not None, puts=60)
                assert list(s.info.peers_zid()) == []  # no peer of the run accepted this one
        p.communicate(timeout=90)
        assert p.returncode == 0
    assert (out / "metrics.csv").read_text() == inprocess(tmp_path, "i", *args)


def test_a_peer_with_agent_0s_credentials_cannot_speak_for_robot_1(tmp_path):
    """The credentials are valid, so the peer joins; the run's access rules let robot 0's
    identity put robot 0's keys only, and read only what agent 0 reads."""
    args = ["--duration", "4", *SMALL, *EXACT]
    creds, out = make_credentials(tmp_path, "stolen", *args), tmp_path / "d"
    procs, eps = start_roles(["plant", "agent:0", "agent:1", "agent:2"], "stolen", args, out, creds)
    got = {"state/0": 0, "state/1": 0, "control/2": 0}
    try:
        with zenoh.open(peer_config(eps, creds / "agent-0.json")) as s:  # an attacker applies no rules
            subs = [s.declare_subscriber(f"cpso/stolen/{key}", lambda sample, key=key: got.__setitem__(key, got[key] + 1),
                                         allowed_origin=zenoh.Locality.REMOTE)  # not its own forgeries
                    for key in got]
            assert wait_for(lambda: len(list(s.info.peers_zid())) >= 4, 60), "the run's peers did not accept this one"
            attack(s, "stolen", 1, lambda: any(proc.poll() is not None for proc in procs))
            for sub in subs:
                sub.undeclare()
    finally:
        statuses = finish(procs)
    assert statuses == [0, 0, 0, 0]
    assert got["state/0"] > 0 and got["state/1"] == 0 and got["control/2"] == 0  # what agent 0 reads, only
    assert (out / "metrics.csv").read_text() == inprocess(tmp_path, "i", *args)


def test_no_secret_in_argv_environment_or_outputs(tmp_path):
    out = tmp_path / "rec"
    with running(out, "--duration", "3", *SMALL, min_ticks=3) as (p, pids):
        children = {role: pid for role, pid in pids.items() if role != "launcher"}
        assert set(children) == {"fork server", "plant", "agent:0", "agent:1", "agent:2", "logger"}
        for role, pid in children.items():
            for what in ("cmdline", "environ"):
                with open(f"/proc/{pid}/{what}", "rb") as f:
                    data = f.read()
                assert not any(m in data for m in SECRET_MARKERS), (role, what)
        p.communicate(timeout=90)
        assert p.returncode == 0
    files = [f for f in out.rglob("*") if f.is_file()]
    assert {f.name for f in files} >= {"run.rrd", "metrics.csv", "summary.json", "processes.json", "scenario.json"}
    for f in files:
        assert not any(m in f.read_bytes() for m in SECRET_MARKERS), f.name
    assert summary(out)["authenticated"] is True


def test_insecure_runs_warn_and_say_so(tmp_path):
    code, _, err = run_to_end("--duration", "0.5", *SMALL, "--insecure", "--quiet", "--no-record", "--out", tmp_path / "x")
    assert code == 0 and "warning: --insecure" in err
    s = summary(tmp_path / "x")
    assert s["authenticated"] is False
    assert all(e.startswith("tcp/") for e in json.loads((tmp_path / "x" / "processes.json").read_text())["endpoints"].values())


@pytest.fixture
def creds(tmp_path):
    return make_credentials(tmp_path, "r1")


@pytest.mark.parametrize("problem", ["missing", "loose_mode", "other_role", "other_run", "not_json", "tcp_endpoint"])
def test_a_role_with_unusable_credentials_exits_2_saying_why(tmp_path, creds, problem):
    flag = ["--credentials", creds / "agent-0.json"]
    listen = "tls/127.0.0.1:0"
    run_id = "r1"
    want = {"missing": "--role needs --credentials", "loose_mode": "chmod 600", "other_role": "made for agent:1",
            "other_run": "of run 'r1', not agent:0 of run 'r2'", "not_json": "not a credentials file",
            "tcp_endpoint": "authenticated runs use tls/"}[problem]
    if problem == "missing":
        flag = []
    elif problem == "loose_mode":
        os.chmod(creds / "agent-0.json", 0o644)
    elif problem == "other_role":
        flag = ["--credentials", creds / "agent-1.json"]
    elif problem == "other_run":
        run_id = "r2"
        want = "made for agent:0 of run 'r1', not agent:0 of run 'r2'"
    elif problem == "not_json":
        bad = tmp_path / "bad.json"
        bad.write_text("{not json")
        os.chmod(bad, 0o600)
        flag = ["--credentials", bad]
    else:
        listen = "tcp/127.0.0.1:0"
    code, _, err = run_to_end("--role", "agent:0", "--run-id", run_id, "--listen", listen, *flag, "--quiet",
                              "--no-record", "--out", tmp_path / "x", timeout=60)
    assert code == 2 and want in err, err
