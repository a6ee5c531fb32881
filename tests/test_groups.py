"""Agent processes of several robots (`--agents-per-process K`, runtime/groups.py): any K
gives the in-process run bit for bit, under delay, jitter and loss, with kills and
restarts that a process carries out for its own robots while the others go on, and the
run replays from its trace. Every process is started through launch.py on 127.0.0.1 and
cleaned up by PID."""

from __future__ import annotations

import json

import pytest

from runtime import credentials, topology, trace
from runtime.groups import agent_groups, robots_of, role_of
from runtime.roles import parse_role
from tests.support import EXACT, SMALL, distributed, inprocess, launch_main, pid_alive, summary

FAULTS = ["--delay", "10", "--jitter", "5", "--drop", "0.2"]
RING24 = ["--robots", "24", "--graph", "ring", "--formation", "polygon"]


def test_robots_go_to_processes_in_blocks_and_roles_name_them():
    assert agent_groups(7, 3) == [(0, 1, 2), (3, 4, 5), (6,)]
    assert agent_groups(3, 48) == [(0, 1, 2)] and agent_groups(3) == [(0,), (1,), (2,)]
    assert [role_of(g) for g in agent_groups(7, 3)] == ["agents:0-2", "agents:3-5", "agent:6"]
    assert robots_of("agents:3-5") == (3, 4, 5) and robots_of("agent:6") == (6,) and robots_of("plant") is None
    groups = agent_groups(7, 3)
    assert parse_role("agents:0-2", groups) == ("agent", (0, 1, 2))
    for bad in ("agents:0-3", "agent:1", "agents:2-0", "agent:7"):  # not this run's processes
        with pytest.raises(ValueError, match="agents:0-2"):
            parse_role(bad, groups)


def test_a_process_of_several_robots_links_to_what_its_robots_need_and_says_only_their_keys():
    ring = [((j - 1) % 8, (j + 1) % 8) for j in range(8)]
    groups = agent_groups(8, 4)
    linked = topology.peers(ring, groups=groups)
    assert linked["agents:0-3"] == ["plant", "agents:4-7", "logger"]  # the ring's two cuts: one link
    assert topology.link_count(ring, groups=groups) == 2 + 1 + 2 + 1  # plant, the other group, logger; plant-logger
    puts, subs, tokens = credentials.role_keys("agents:4-7", ring)
    assert sorted(puts) == sorted(f"{t}/{j}" for j in range(4, 8) for t in ("best", "control", "telemetry"))
    assert subs == [f"state/{j}" for j in range(4, 8)] + ["best/0", "best/3"]  # its robots' neighbours elsewhere
    assert "alive/agents:4-7" in tokens and "alive/5/ready" in tokens and "alive/0" not in tokens


@pytest.mark.parametrize("scenario, k", [
    ("paper_triangle", 2), ("paper_triangle", 5), ("corridor", 1), ("corridor", 2), ("ring24", 1), ("ring24", 5),
    ("ring24", 48)])
def test_any_grouping_gives_the_inprocess_run_under_delay_jitter_and_loss(tmp_path, scenario, k):
    args = (RING24 if scenario == "ring24" else [scenario]) + ["--duration", "1", *SMALL, *EXACT, *FAULTS]
    csv = distributed(tmp_path, "d", *args, "--agents-per-process", str(k), timeout=240)
    assert csv == inprocess(tmp_path, "i", *args)
    d, i = summary(tmp_path / "d"), summary(tmp_path / "i")
    assert d["messages"] == i["messages"]  # bytes, drops and misses included
    assert d["messages"]["dropped"] > 0 and d["messages"]["missed"] > 0
    pids = json.loads((tmp_path / "d" / "processes.json").read_text())["pids"]
    groups = agent_groups(d["robots"], k)
    assert sorted(r for r in pids if r.startswith("agent")) == sorted(role_of(g) for g in groups)
    assert not any(pid_alive(pid) for role, pid in pids.items() if role != "launcher")


def test_a_killed_robot_of_a_process_stops_while_the_others_go_on_as_in_process(tmp_path):
    """Robots 0-2 in one process, 3-5 in another: robot 1 (inside) and robot 3 (at the
    other's border) are killed and restarted by their processes at the ticks the schedule
    says; the run, its messages and its fallbacks are those of the in-process run."""
    args = ["--robots", "6", "--graph", "ring", "--formation", "polygon", "--duration", "2", *SMALL, *EXACT, *FAULTS,
            "--kill", "1@0.5", "--restart", "1@1.2", "--kill", "3@0.8", "--restart", "3@1.5"]
    csv = distributed(tmp_path, "d", *args, "--agents-per-process", "3")
    assert csv == inprocess(tmp_path, "i", *args)
    d, i = summary(tmp_path / "d"), summary(tmp_path / "i")
    assert d["messages"] == i["messages"] and d["fallback_ticks"] == i["fallback_ticks"] > 0
    events = [(e["robot"], e["event"], e["tick"]) for e in d["agent_events"]]
    for robot, kill, restart in ((1, 5, 12), (3, 8, 15)):
        assert (robot, "killed", kill) in events and (robot, "restarted", restart) in events
    lives = trace.read(tmp_path / "d").lives
    assert [len(lives[j]) for j in range(6)] == [1, 2, 1, 2, 1, 1]  # a restart is a new life, in its process's stream


def test_an_async_run_of_processes_of_several_robots_replays_bit_for_bit(tmp_path):
    args = ["--robots", "6", "--graph", "ring", "--formation", "polygon", "--duration", "2", *SMALL, "--mode", "async",
            "--delay", "2", "--jitter", "1", "--agents-per-process", "3"]
    csv = distributed(tmp_path, "d", *args)
    assert sorted(p.name for p in (tmp_path / "d" / "trace").iterdir()) == [
        "agents-0-2-0.arrows", "agents-3-5-0.arrows", "plant.arrows"]
    code, err = launch_main("--replay", tmp_path / "d", "--out", tmp_path / "again", "--quiet", "--no-record")
    assert code == 0, err
    assert (tmp_path / "again" / "metrics.csv").read_text() == csv
    assert summary(tmp_path / "again")["replay"]["identical"] is True
