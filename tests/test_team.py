"""A team of robots in one process (agents/team.py): CPSO's batched rounds give each robot
the bits it gets alone, round by round through its own generator (StepsTeam, the path of
a replayed agent), whatever the links, paces, failures and threads; and a generation is
one compiled call for the whole team."""

import numba
import numpy as np
import pytest

from agents import cpso
from agents.cpso_agent import CPSOAgent
from agents.cpso_team import CPSOTeam
from agents.team import StepsTeam, make_team
from broker_free_sim import scenario
from runtime.inprocess import InProcessRun

SMALL = {"swarm.particles": 12, "swarm.generations": 8}
CASES = {
    "paper": {},
    "faults": {"network.faults.delay": 0.002, "network.faults.jitter": 0.001, "network.faults.drop": 0.2},
    "bandwidth": {"network.faults.bandwidth": 120.0},
    "ring": {"robots.count": 7, "graph.kind": "ring", "formation.pattern": "polygon"},
    "every-3": {"swarm.exchange_every": 3},
    "kill-restart": {"network.kill": ["1@0.3"], "network.restart": ["1@0.7"]},
    "own-paces": {"network.generation_time": [0.0005, 0.0008, 0.0011]},  # robots at their own paces
    "bodies": {"robots.radius": 0.03, "safety.sense_radius": 0.5},
}


def run(sc, team=None):
    """metrics.csv's rows and summary's messages of an in-process run on `team`."""
    r = InProcessRun(sc, team=team)
    r.run()
    return r.log.rows, r.telemetry.messages(r.plant.t)


def scenario_of(name, **more):
    return scenario.load("corridor" if name == "bodies" else None, {"duration": 1.0, **SMALL, **CASES[name], **more})


@pytest.mark.parametrize("name", CASES)
def test_the_batched_team_gives_each_robot_the_bits_of_its_own_steps(name):
    sc = scenario_of(name)
    robots = range(sc.robots)
    batched = run(sc)
    assert batched == run(sc, StepsTeam(sc, robots))  # each robot's generator, every link through its inbox
    assert batched == run(sc, CPSOTeam(sc, robots, direct_links=False))  # batched, every link through the inboxes


def test_threads_change_nothing():
    sc = scenario.load(None, {"duration": 0.5, **SMALL, "robots.count": 12, "graph.kind": "ring",
                              "formation.pattern": "polygon"})
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = run(sc)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        assert numba.get_num_threads() >= 2, "the machine has one core: nothing to compare"
        assert run(sc) == one
    finally:
        numba.set_num_threads(before)


def test_a_generation_is_one_compiled_call_for_the_team_and_no_robots_python(monkeypatch):
    """Perfect links, one pace, nobody outside: per tick, the rounds before the final one are
    one compiled call (generations 1 to G - 1 of every robot, their in-memory exchanges
    included), the last generation one kernel call for every robot, and no robot's own
    round, plan or receive in between (their in-memory links are the team's)."""
    import agents.cpso_team as cpso_team
    sc = scenario.load(None, {"duration": 0.3, **SMALL, "robots.count": 6, "graph.kind": "ring",
                              "formation.pattern": "polygon"})
    team = make_team(sc, range(sc.robots))
    assert isinstance(team, CPSOTeam) and team.any_direct
    calls, driven = [], []
    for name in ("team_generation", "robot_generations"):
        real = getattr(cpso, name)
        monkeypatch.setattr(cpso, name, lambda which, *rest, _real=real: (calls.append(len(which)), _real(which, *rest)))
    real_rounds = cpso_team._direct_rounds
    monkeypatch.setattr(cpso_team, "_direct_rounds",
                        lambda *a: driven.append((len(a[2]), real_rounds(*a))) or driven[-1][1])
    for method in ("round", "receive", "plan_now"):
        monkeypatch.setattr(CPSOAgent, method, lambda *a, **k: pytest.fail("a robot's own Python between generations"))
    r = InProcessRun(sc, team=team)
    r.run()
    assert driven == [(sc.robots, sc.swarm.generations - 1)] * sc.ticks
    assert calls == [sc.robots] * sc.ticks


@pytest.mark.parametrize("name", ["every-3", "bodies"])
def test_the_rounds_in_one_call_give_the_lockstep_loops_run(name):
    """The in-memory rounds' one compiled call (CPSOTeam._in_memory_rounds) and the lockstep
    loop's calls one by one (what a team with a robot heard outside runs) give the same run,
    bit for bit."""
    sc = scenario_of(name)

    def run(one_call: bool) -> list:
        team = make_team(sc, range(sc.robots))
        if not one_call:
            team._in_memory_rounds = lambda tick, live, last, inputs: 0  # no rounds run: the loop runs them all
        r = InProcessRun(sc, team=team)
        controls = []  # each plan's cost: its neighbours' plans as taken at each round are in it
        r.bus.subscribe("control/*", lambda c: controls.append((c.robot, c.tick, c.plan.tobytes(), c.cost)))
        r.run()
        return [r.log.rows, controls]

    assert run(True) == run(False)


def test_a_restarted_robot_in_a_team_starts_cold():
    """After its restart robot 1 is a new agent: its sequence numbers start again and it holds
    no neighbour's plan older than its restart."""
    sc = scenario_of("kill-restart", duration=1.0)
    r = InProcessRun(sc)
    seqs = []
    while not r.plant.done:
        r.tick()
        seqs.append(r.team.controller(1).seq)
    kill, restart = 3, 7  # ticks (0.3 s, 0.7 s)
    assert seqs[kill - 1] == kill * (SMALL["swarm.generations"] + 1)
    assert seqs[kill:restart] == [seqs[kill - 1]] * (restart - kill)  # it sent nothing while killed
    assert seqs[restart] == SMALL["swarm.generations"] + 1  # its first tick back, numbered from 1


def test_an_agent_of_several_robots_loads_its_teams_kernels_before_it_joins():
    """load_controller_kernels (what an agent process runs before it joins a run) loads the
    batched team kernels too where a process holds several robots, so that its first step
    does not compile them past the plant's control timeout; a process of one robot loads
    only the kernels a lone robot's generator runs too. In a fresh interpreter: what an earlier test compiled is not counted."""
    import subprocess
    import sys
    code = ("import sys; from broker_free_sim import scenario; from agents.controller import load_controller_kernels;"
            "import agents.cpso_team as t, agents.cpso as c;"
            "load_controller_kernels(scenario.load(None, {'network.agents_per_process': int(sys.argv[1])}));"
            "print([len(f.signatures) for f in (t._direct_rounds, t._publish, t._take, c.team_generation,"
            " c.robot_generations, c.initial_swarms_into)])")
    loaded = {k: subprocess.run([sys.executable, "-c", code, str(k)], capture_output=True, text=True, check=True,
                                timeout=300).stdout.split("\n")[-2] for k in (1, 2)}
    assert loaded[1] == "[0, 0, 0, 0, 1, 1]"
    assert loaded[2] == ("[1, 1, 1, 1, 1, 1]" if numba.config.NUMBA_NUM_THREADS > 1 else "[1, 1, 1, 0, 1, 1]")
