"""Message timing in simulated time: the schedule of the rounds, a link's arrival times
(delay, jitter, bandwidth, queue), whom a distributed agent must wait for, the budget."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.controller import create as Agent, run_steps
from broker_free_sim import scenario
from broker_free_sim.faults import FaultModel, LinkParams, parse_faults
from broker_free_sim.inbox import Inbox
from broker_free_sim.messages import Best, State
from broker_free_sim.timing import Link, Timing, to_ns
from tests.support import best

MS = 1_000_000  # ns


def test_rounds_fall_every_generation_time_and_exchange_every_k():
    sc = scenario.load(None, {"network.generation_time": 0.002, "swarm.generations": 12, "swarm.exchange_every": 5})
    t = Timing(sc)
    assert t.tick_ns == 100 * MS and t.rounds == (12, 12, 12)
    assert t.round_time(1, 3, 7) == 300 * MS + 14 * MS
    assert [g for g in range(13) if t.exchanges_at(0, g)] == [0, 5, 10, 12]
    assert [t.next_stamp(0, 3, g) for g in (0, 4, 5, 10, 11, 12)] == [(3, 5), (3, 5), (3, 10), (3, 12), (3, 12), (4, 0)]
    assert t.next_stamp(0, 0, -1) == (0, 0)  # before anything: the warm start of tick 0


def test_the_budget_cuts_the_generations_a_tick_holds():
    sc = scenario.load(None, {"network.generation_time": [0.002, 0.003, 0.0005], "network.compute_budget": 0.05})
    assert Timing(sc).rounds == (25, 16, 100)  # floor(50 ms / T), at most G = 100
    assert Timing(scenario.load(None, {"network.generation_time": 0.0015})).rounds == (66, 66, 66)  # dt = 100 ms


def test_a_link_sends_first_in_first_out_at_its_bandwidth_and_drops_at_a_full_queue():
    """Hand-computed: 250 kbit/s is 32 us a byte, so 100 bytes take 3.2 ms; a queue of one."""
    link = Link(LinkParams(delay=0.002, bandwidth=250.0, queue=1))
    assert link.transmit(0, 100) == 3_200_000  # A: the link is idle
    assert link.transmit(1 * MS, 100) == 6_400_000  # B waits for A, then takes its 3.2 ms
    assert link.transmit(2 * MS, 100) is None  # C finds B waiting: the queue of one is full
    assert link.transmit(5 * MS, 100) == 9_600_000  # D: B is being sent, nobody waits: D waits behind it
    assert link.earliest_arrival(7 * MS) == 9_600_000 + 2 * MS  # nothing can leave before D has
    assert link.transmit(20 * MS, 50) == 21_600_000  # idle again
    assert Link(LinkParams(delay=0.001)).transmit(7, 10**6) == 7  # unlimited bandwidth: no time on the link


def test_arrival_is_the_end_of_transmission_plus_delay_and_jitter():
    """The inbox of robot 1, hearing robot 0 over 2 ms + uniform jitter of 1 ms at 250 kbit/s,
    queue 1: each arrival is the link's end of transmission plus the verdict's own delay."""
    faults = parse_faults({"delay": 0.002, "jitter": 0.001, "bandwidth": 250, "queue": 1}, None, 2)
    jitters = [FaultModel(faults, 7).decide(0, 1, seq, 0.0).delay_s for seq in (1, 2, 3, 4)]
    assert all(0.002 <= d < 0.003 for d in jitters) and len(set(jitters)) == 4
    sc = scenario.load(None, {"robots.count": 2, "graph.kind": "complete"})
    inbox = Inbox(1, (0,), Timing(sc), FaultModel(faults, 7))
    ends = {1: 3_200_000, 2: 6_400_000, 4: 9_600_000}  # as in the test above; message 3 overflows
    for seq, sent in ((1, 0), (2, 1 * MS), (3, 2 * MS), (4, 5 * MS)):
        inbox.offer(best(0, 0, seq, seq), 100, sent)
    assert (inbox.received, inbox.overflow, inbox.dropped, inbox.bytes, inbox.bytes_received) == (
        [3], [1], [0], [400], [300])
    arrivals = {seq: ends[seq] + round(jitters[seq - 1] * 1e9) for seq in ends}
    for now in sorted(arrivals.values()):
        got = [m.seq for m in inbox.take((0, 99), now - 1)] + [m.seq for m in inbox.take((0, 99), now)]
        assert got == [s for s, a in arrivals.items() if a == now]  # not a nanosecond early


def test_a_lost_message_still_occupies_the_link():
    faults = parse_faults({"drop": 1.0, "bandwidth": 80}, None, 2)  # 100 us a byte
    sc = scenario.load(None, {"robots.count": 2, "graph.kind": "complete"})
    inbox = Inbox(1, (0,), Timing(sc), FaultModel(faults, 0))
    inbox.offer(best(0, 0, 0, 1), 10, 0)
    assert inbox.dropped == [1] and inbox.links[0].free_at == 1 * MS


def test_take_counts_a_miss_when_nothing_newer_arrived():
    sc = scenario.load(None, {})
    t = Timing(sc)
    inbox = Inbox(0, (1, 2), t)
    inbox.offer(best(1, 0, 0, 1), 270, t.round_time(1, 0, 0))
    assert [m.robot for m in inbox.take((0, 0), t.round_time(0, 0, 0))] == [1]
    inbox.offer(best(1, 0, 1, 2), 270, t.round_time(1, 0, 1))
    inbox.offer(best(2, 0, 1, 2), 270, t.round_time(2, 0, 1))
    assert [m.robot for m in inbox.take((0, 1), t.round_time(0, 0, 1))] == [1, 2]
    assert inbox.take((0, 2), t.round_time(0, 0, 2)) == []
    assert inbox.missed == [1, 2]  # robot 1 missed round 2; robot 2 rounds 0 and 2


def test_a_distributed_agent_waits_only_for_what_may_have_arrived():
    """Robot 0 hears robot 1 over 10 ms (20 generations of 0.5 ms) and robot 2 instantly."""
    sc = scenario.load(None, {"network.faults.delay": 0.0})
    links = parse_faults(None, [{"from": 1, "to": 0, "delay": 0.010}], 3)
    t = Timing(sc)
    inbox = Inbox(0, (1, 2), t, FaultModel(links, 0))
    assert inbox.due(0, t.round_time(0, 0, 0)) == [2]  # robot 1's warm start arrives at 10 ms
    assert inbox.due(0, t.round_time(0, 0, 20)) == [1, 2]
    for g in range(5):
        inbox.offer(best(1, 0, g, g + 1), 270, t.round_time(1, 0, g))
        inbox.offer(best(2, 0, g, g + 1), 270, t.round_time(2, 0, g))
    assert inbox.due(0, t.round_time(0, 0, 4)) == []  # robot 2's round 4 is in; robot 1's next comes at 12.5 ms
    assert inbox.due(0, t.round_time(0, 0, 24)) == [2]  # robot 1's round 5 arrives at 12.5 ms: round 25
    assert inbox.due(0, t.round_time(0, 0, 25)) == [1, 2]
    assert inbox.due(0, t.round_time(0, 0, 25), alive=lambda i: i != 1) == [2]  # a dead neighbour: never
    inbox.timed_out(2, 0)
    assert inbox.due(0, t.round_time(0, 0, 60)) == [1]  # robot 2 timed out in tick 0: not waited for again
    assert inbox.due(1, t.round_time(0, 1, 0)) == [1, 2]  # a new tick


def test_a_neighbour_lost_and_back_is_waited_for_from_the_current_tick():
    sc = scenario.load(None, {})
    t = Timing(sc)
    inbox = Inbox(0, (1, 2), t)
    for g in range(3):
        inbox.offer(best(1, 0, g, g + 1), 270, t.round_time(1, 0, g))
    inbox.lost(1)
    assert 1 not in inbox.due(7, t.round_time(0, 7, 0) - 1)  # its next best is at tick 7 or later
    assert 1 in inbox.due(7, t.round_time(0, 7, 0))


def test_a_budget_stops_the_swarm_after_the_generations_that_fit():
    sc = scenario.load(None, {"duration": 0.2, "swarm.particles": 10, "network.generation_time": 0.004})
    agent = Agent(sc, 0)
    sent = []
    control = run_steps({0: agent.control_step(State(0, 0, 0.0, sc.initial_poses[0]))},
                        lambda bests: (sent.append(bests[0]), {0: []})[1])
    assert [b.generation for b in sent] == list(range(26)) and sent[-1].final  # floor(100 ms / 4 ms) = 25
    assert agent.report(0)["iterations"] == 25 and control[0].tick == 0
    with pytest.raises(scenario.ScenarioError, match="at least one generation must fit"):
        scenario.load(None, {"network.generation_time": 0.2})
    with pytest.raises(scenario.ScenarioError, match="compute_budget"):
        scenario.load(None, {"network.compute_budget": 0.5})  # sync: at most the control period dt


def test_rounds_run_in_time_order_with_robots_of_different_speeds():
    """Robot 1 is twice as slow: between two of its rounds robot 0 runs two."""
    sc = scenario.load(None, {"duration": 0.1, "swarm.particles": 5, "swarm.generations": 4,
                              "network.generation_time": [0.001, 0.002, 0.001]})
    t = Timing(sc)
    agents = [Agent(sc, j) for j in range(3)]
    order = []

    def exchange(bests):
        order.append(sorted((b.robot, b.generation) for b in bests.values()))
        return {j: [] for j in bests}
    run_steps({j: a.control_step(State(j, 0, 0.0, sc.initial_poses[j])) for j, a in enumerate(agents)}, exchange,
              lambda b: t.round_time(b.robot, b.tick, b.generation))
    assert order == [[(0, 0), (1, 0), (2, 0)], [(0, 1), (2, 1)], [(0, 2), (1, 1), (2, 2)], [(0, 3), (2, 3)],
                     [(0, 4), (1, 2), (2, 4)], [(1, 3)], [(1, 4)]]
    assert math.isclose(t.round_time(1, 0, 4) / 1e9, 0.008)
    assert to_ns(0.0005) == 500_000


@pytest.mark.parametrize("rule,expected", [("newest", 2), ("current", 1), ("none", 0)])
def test_neighbour_seeds_are_the_newest_bests_advanced_to_the_tick(rule, expected):
    """Robot 0 at tick 5 holds robot 1's best of tick 5 and robot 2's of tick 4 (a delay held
    back its tick-5 warm start): newest seeds its first swarm with both after its own warm
    start, robot 2's shifted by one input; current with robot 1's; none with neither (the
    particles after the warm start are the stream's uniform ones)."""
    sc = scenario.load(None, {"swarm.neighbour_seeds": rule})
    agent = Agent(sc, 0)
    agent.tick = 5
    plan1, plan2 = np.linspace(-0.05, 0.05, 18), np.linspace(0.01, 0.06, 18)  # within the bounds: not clipped
    agent.receive([Best(1, 5, 0, np.zeros(3), plan1, np.nan, False, 1), Best(2, 4, 100, np.zeros(3), plan2, 0.1, True, 1)])
    agent.age_plans()
    warm = np.full(18, 0.02)
    agent.begin(5, warm)
    x = agent.swarm.x
    np.testing.assert_array_equal(x[:, 0], warm)
    seeds = [plan1, np.r_[plan2[1:9], plan2[8], plan2[10:], plan2[17]]][:expected]
    for k, seed in enumerate(seeds):
        np.testing.assert_array_equal(x[:, 1 + k], seed)
    drawn = x[:, 1 + expected]  # the next particle is a uniform draw, no neighbour's plan
    assert not any(np.allclose(drawn, p) for p in (plan1, plan2, warm))
