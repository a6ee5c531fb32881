"""Scale: the links of a run follow its graph, and a large team starts and runs the same
run as the in-process runtime. Every process is started through launch.py on 127.0.0.1
and cleaned up by PID."""

from __future__ import annotations

import json
import subprocess

from broker_free_sim.formation import graph_neighbours, pattern_offsets
from runtime import topology
from tests.support import EXACT, inprocess, launch, pid_alive, summary


def test_links_follow_the_graph_each_made_once_by_the_later_role():
    ring = graph_neighbours("ring", 8)
    linked = topology.peers(ring)
    assert linked["plant"] == [f"agent:{j}" for j in range(8)] + ["logger"]
    assert linked["logger"] == ["plant"] + [f"agent:{j}" for j in range(8)]
    assert linked["agent:0"] == ["plant", "agent:1", "agent:7", "logger"]
    assert topology.link_count(ring) == 3 * 8 + 1  # a link per agent to the plant, to the logger, per edge; plant-logger
    assert topology.link_count(ring, logger=False) == 2 * 8
    connects = topology.connects(ring)
    assert connects["plant"] == [] and connects["agent:0"] == ["plant"] and connects["agent:7"] == [
        "plant", "agent:0", "agent:6"]
    made = [frozenset((role, other)) for role, others in connects.items() for other in others]
    assert len(made) == len(set(made)) == topology.link_count(ring)  # every link once
    assert set(made) == {frozenset((a, b)) for a, others in linked.items() for b in others}
    # the paper's three robots on a complete graph: every pair, as a mesh of five roles
    assert topology.link_count(graph_neighbours("complete", 3)) == 5 * 4 // 2
    # 96 robots, 4 nearest slots of a polygon: links grow with the graph, not with N^2
    nearest = graph_neighbours("nearest", 96, offsets=pattern_offsets("polygon", 96, 0.5), k=4)
    edges = sum(len(n) for n in nearest) // 2
    assert edges == 2 * 96 and topology.link_count(nearest) == 2 * 96 + edges + 1
    assert max(len(v) for k, v in topology.peers(nearest).items() if k.startswith("agent:")) == 6


def test_48_robots_start_link_along_the_ring_and_match_inprocess(tmp_path):
    """48 robots on a ring: each agent links to the plant, the logger and its two
    neighbours (145 links where a full mesh had 1,225), starts within the default ready
    timeout, authenticated, and gives the in-process run bit for bit."""
    args = ["--robots", "48", "--graph", "ring", "--formation", "polygon", "--duration", "1",
            "--particles", "10", "--generations", "5", *EXACT, "--control-timeout", "60"]  # 48 on 2 cores: no miss
    out = tmp_path / "d"
    p = launch(*args, "--quiet", "--out", out)
    links_seen = []
    try:
        while p.poll() is None:  # count the links while the run goes on (bounded: the run ends)
            try:
                info = json.loads((out / "processes.json").read_text())
                if (out / "metrics.csv").exists():
                    links_seen.append(topology.established_links(info["endpoints"], info["pids"]))
            except (OSError, ValueError):
                pass
            try:
                p.wait(timeout=0.5)
            except subprocess.TimeoutExpired:
                pass
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    assert (out / "metrics.csv").read_text() == inprocess(tmp_path, "i", *args)
    s = summary(out)
    assert s["authenticated"] is True and s["fallback_ticks"] == 0
    assert s["links"]["total"] == 3 * 48 + 1
    assert s["links"]["per_role"]["agent:7"] == 4 and s["links"]["per_role"]["plant"] == 49
    shares = s["own_share_mb"]
    assert all(0 < shares[f"agent:{j}"]["uss"] <= shares[f"agent:{j}"]["pss"] for j in range(48))
    if links_seen and links_seen[-1] is not None:
        # no link beyond the graph's (a full mesh would be 1,225); not "all of them at one
        # poll": the logger may join after the plant wrote metrics.csv, on a loaded machine
        assert 0 < max(links_seen) <= 3 * 48 + 1
    pids = json.loads((out / "processes.json").read_text())["pids"]
    assert not any(pid_alive(pid) for role, pid in pids.items() if role != "launcher")
