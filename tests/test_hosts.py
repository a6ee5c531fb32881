"""Runs across hosts: the hosts file and the plan made from it (runtime/hosts.py, launch.py
--plan-hosts), and real runs over network namespaces (experiments/netns.py's Lab, which
bench/hosts.py uses too), each host's roles started by the script the plan wrote for it:
a plant, a logger and three agents on three hosts equal the in-process run; a real cut of
one agent's link mid-run is survived and reported. The namespace tests need root and
iproute2 and are skipped without."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from experiments.netns import THREE_HOSTS, HostRun, Lab, cut_and_rejoin, events, namespaces_unavailable
from runtime import hosts
from tests.support import EXACT, SMALL, inprocess, launch_main, metrics, summary

NO_NAMESPACES = namespaces_unavailable()
needs_namespaces = pytest.mark.skipif(NO_NAMESPACES is not None, reason=f"hosts as namespaces: {NO_NAMESPACES}")
THREE = [{"name": "a", "address": "10.0.0.1", "roles": ["plant", "logger"]},
         {"name": "b", "address": "10.0.0.2", "roles": ["agent:0", "agent:1"]},
         {"name": "c", "address": "10.0.0.3", "roles": ["agent:2"], "port": 9000}]


@pytest.fixture
def labs():
    """Make Labs (namespaces and links, unique names); every one is removed afterwards,
    with whatever still runs inside it, whether the test passed or not."""
    made = []

    def make(placement):
        lab = Lab(placement)
        made.append(lab)
        lab.open()
        return lab
    yield make
    for lab in made:
        lab.close()


def plan_hosts(tmp_path, host_tables, *args):
    """launch.py --plan-hosts on a hosts file of these tables: (status, stderr, plan folder)."""
    lines = []
    for t in host_tables:
        lines.append("[[host]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in t.items()]
    (tmp_path / "hosts.toml").write_text("\n".join(lines) + "\n")
    code, err = launch_main(*args, "--plan-hosts", tmp_path / "hosts.toml", "--run-id", "demo", "--out", tmp_path / "plan")
    return code, err, tmp_path / "plan"


# ---------------------------------------------------------------- the hosts file and the plan


@pytest.mark.parametrize("tables, field", [
    ([{"name": "b", "address": "10.0.0.2", "roles": ["agent:0", "agent:1", "agent:2"]}], "roles: plant"),
    ([{**THREE[0], "adress": "x"}, *THREE[1:]], "host[0].adress"),
    ([THREE[0], {**THREE[1], "roles": ["agent:0", "agent:7"]}, THREE[2]], "host[1].roles"),
    ([THREE[0], {**THREE[1], "roles": ["agent:0", "agent:1", "plant"]}, THREE[2]], "plant is placed on host 'a'"),
    ([{**THREE[0], "port": "7447"}, *THREE[1:]], "host[0].port"),
    ([{**THREE[0], "port": 65535}, *THREE[1:]], "host[0].port"),
    ([THREE[0], {**THREE[1], "address": "10.0.0.1"}, THREE[2]], "host[1].port: 10.0.0.1:7447 is taken"),
    ([{**THREE[0], "address": "not an address"}, *THREE[1:]], "host[0].address"),
    ([{**THREE[0], "name": "../a"}, *THREE[1:]], "host[0].name"),
    ([THREE[0], {**THREE[1], "name": "a"}, THREE[2]], "host[1].name"),
    ([{k: v for k, v in THREE[0].items() if k != "roles"}, *THREE[1:]], "host[0].roles: missing"),
], ids=["no-plant", "unknown-key", "bad-role", "twice", "port-type", "port-range", "port-taken", "address",
        "name", "same-name", "missing-roles"])
def test_hosts_file_errors_name_the_field(tables, field):
    with pytest.raises(hosts.HostsError, match=re.escape(field)):
        hosts.parse({"host": tables}, robots=3)


def test_a_bad_hosts_file_exits_2_naming_the_file_and_the_field(tmp_path):
    code, err, plan = plan_hosts(tmp_path, [THREE[0], {**THREE[1], "roles": ["agent:0", "agent:9"]}, THREE[2]])
    assert code == 2 and "hosts.toml: host[1].roles" in err and "agent:9" in err
    assert not plan.exists()
    (tmp_path / "hosts.toml").write_text("[[host]\n")
    code, err = launch_main("--plan-hosts", tmp_path / "hosts.toml", "--run-id", "demo", "--out", plan)
    assert code == 2 and "not valid TOML" in err


def host_roles(folder):
    """(role, listen, connect list) of each role a host's start.sh starts (its roles.json)."""
    return [(r["role"], r["listen"], r["connect"]) for r in json.loads((folder / "roles.json").read_text())["roles"]]


def test_hosts_plan_writes_each_hosts_credentials_and_a_full_mesh(tmp_path):
    code, err, plan = plan_hosts(tmp_path, THREE, "paper_tuned", "--duration", "4", "--drop", "0.1",
                                 "--partition", "0|1,2@1-2")
    assert code == 0, err
    assert sorted(p.name for p in plan.iterdir()) == ["a", "b", "c"]
    assert {f.name: f.stat().st_mode & 0o777 for f in (plan / "b").iterdir()} == {
        "agent-0.json": 0o600, "agent-1.json": 0o600, "roles.json": 0o644, "start.sh": 0o755}
    assert json.loads((plan / "c" / "agent-2.json").read_text())["role"] == "agent:2"
    placed = {}
    for host in "abc":
        text = (plan / host / "start.sh").read_text()
        assert "paper_tuned --duration 4.0 --drop 0.1 --partition '0|1,2@1-2'" in text  # the scenario on every host
        assert text.count(" -m formation_mpc run ") == 1 and "--host-roles" in text  # one process forks its roles
        for role, listen, connect in host_roles(plan / host):
            placed[role] = (host, listen, connect)
    assert placed["agent:2"][1] == "tls/10.0.0.3:9000" and placed["logger"][1] == "tls/10.0.0.1:7448"
    assert json.loads((plan / "a" / "roles.json").read_text())["roles"][0] == {
        "role": "plant", "listen": placed["plant"][1], "connect": [], "credentials": "plant.json", "expect_logger": True}
    listen = {role: ep for role, (_, ep, _) in placed.items()}
    pairs = [frozenset((a, b)) for a, (_, _, connect) in placed.items()
             for b in (r for r, ep in listen.items() if ep in connect)]
    assert len(pairs) == len(set(pairs)) == 5 * 4 // 2  # every pair of roles linked, once
    assert "warning" not in err  # the logger is beside the plant


def test_hosts_plan_warns_of_a_logger_away_from_the_plant(tmp_path):
    """A cut between them stalls the plant (README: Across machines): the plan says so."""
    away = [{**THREE[0], "roles": ["plant"]}, {**THREE[1], "roles": ["agent:0", "agent:1", "logger"]}, THREE[2]]
    code, err, plan = plan_hosts(tmp_path, away)
    assert code == 0, err
    assert "warning: the logger is on host 'b', the plant on 'a'" in err
    assert "logger" in [role for role, _, _ in host_roles(plan / "b")]


def test_hosts_plan_refuses_a_logger_without_recording(tmp_path):
    code, err, _ = plan_hosts(tmp_path, THREE, "--no-record")
    assert code == 2 and "logger" in err


# ---------------------------------------------------------------- real runs over namespaces


@needs_namespaces
def test_hosts_run_across_namespaces_equals_the_inprocess_run(tmp_path, labs):
    placement = {**THREE_HOSTS, "a": ["plant", "logger"]}
    args = ["--duration", "3", *SMALL, *EXACT]
    lab = labs(placement)
    run = HostRun(lab, placement, tmp_path / "hosts", args)
    run.plan()
    try:
        run.start_all()
        status = run.wait(120)
    finally:
        run.stop()
    assert status == {"a": 0, "b": 0, "c": 0}, run.logs()
    assert not any(lab.pids(lab.ns(h)) for h in placement)  # every role ended by itself
    assert (run.out / "metrics.csv").read_text() == inprocess(tmp_path, "inprocess", *args)
    s = run.summary()
    assert s["authenticated"] is True and s["agent_events"] == []
    assert s["messages"] == summary(tmp_path / "inprocess")["messages"]
    assert (run.out / "run.rrd").stat().st_size > 0  # the logger on host a recorded it


@needs_namespaces
def test_hosts_run_of_a_process_of_several_robots_equals_the_inprocess_run(tmp_path, labs):
    """Robots 0 and 1 in one agent process on host b (--agents-per-process 2), robot 2 alone
    on host c, under delay and loss: each host's roles forked from one process by its
    start.sh, and the run is the in-process one, bit for bit."""
    placement = {"a": ["plant"], "b": ["agents:0-1"], "c": ["agent:2"]}
    args = ["--duration", "2", *SMALL, *EXACT, "--delay", "10", "--drop", "0.2", "--agents-per-process", "2"]
    lab = labs(placement)
    run = HostRun(lab, placement, tmp_path / "hosts", [*args, "--no-record"])
    run.plan()
    assert [r for r, _, _ in host_roles(tmp_path / "hosts" / "plan" / "b")] == ["agents:0-1"]
    try:
        run.start_all()
        status = run.wait(120)
    finally:
        run.stop()
    assert status == {"a": 0, "b": 0, "c": 0}, run.logs()
    assert (run.out / "metrics.csv").read_text() == inprocess(tmp_path, "inprocess", *args)
    assert run.summary()["messages"] == summary(tmp_path / "inprocess")["messages"]


@needs_namespaces
def test_hosts_real_link_cut_is_survived_and_reported(tmp_path, labs):
    """Agent 2's link goes down for 2 s mid-run: after the lease (1 s) the plant and its
    neighbours stop waiting for it and the plant applies the fallback; the agent, having
    lost the plant, waits for it, and when the link is back it rejoins by itself (nothing
    restarts it) and the run completes. The outage's ticks are wall time: the baseline is
    the in-process run with the same outage (kill and restart at the ticks the plant
    reported), as for a killed and restarted agent. The default exchange timeout (0.5 s):
    with 30 s a neighbour waited all of it once, for bests of the tick the agent joined at."""
    args = ["--duration", "60", *SMALL]
    lab = labs(THREE_HOSTS)
    run = HostRun(lab, THREE_HOSTS, tmp_path / "hosts", args)
    run.plan()
    try:
        run.start_all()
        cut = cut_and_rejoin(run, "c", after_s=2.0, cut_s=2.0)
        status = run.wait(120)
        assert not cut["ended_by_itself"]  # the cut agent waited for the plant
    finally:
        run.stop()
    assert status == {"a": 0, "b": 0, "c": 0}, run.logs()
    s = run.summary()
    assert s["ticks"] == 600
    ev = events(s)
    assert [(r, e) for r, e, _ in ev] == [(2, "lost"), (2, "joined")], ev  # no other robot was lost
    lost, joined = ev[0][2], ev[-1][2]
    assert cut["rows_at_cut"] <= lost < joined < 600
    inprocess(tmp_path, "same_outage", *args, "--kill", f"2@{lost / 10:g}", "--restart", f"2@{joined / 10:g}")
    baseline = summary(tmp_path / "same_outage")
    assert baseline["fallback_ticks"] <= s["fallback_ticks"] <= baseline["fallback_ticks"] + 10
    # The formation recovers after the rejoin as it does after the same outage in-process.
    # The run after an outage is chaotic (a tick's shift of the outage moves e_F over the
    # last 20 ticks by 2x either way: 0.03-0.08 m in 6 bench runs, real and in-process
    # alike), so the check is the recovery itself: the end's e_F is below the start's
    # (0.21 m, which the team converges from); a robot that never caught up would leave
    # it near the outage's peak (1.8-3.7 m).
    for folder in (run.out, tmp_path / "same_outage"):
        e_F = metrics(folder)["e_F"]
        assert np.isfinite(e_F).all()
        assert e_F[-20:].mean() < e_F[0], folder
    # What the cut did is in the roles' traces (one folder here; across machines, copied
    # together): the run replays in-process, bit for bit.
    code, err = launch_main("--replay", run.out, "--out", tmp_path / "replayed", "--quiet", "--no-record")
    assert code == 0, err
    assert (tmp_path / "replayed" / "metrics.csv").read_bytes() == (run.out / "metrics.csv").read_bytes()
