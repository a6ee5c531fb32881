"""The inbox and the waits on their own: the inbox on hand-made sequences, and the Zenoh bus's
waits over two real sessions on loopback (a deadline, a peer coming, the preferred
channel). Every wait is bounded; every session is closed."""

from __future__ import annotations

import time

import pytest
import zenoh

from broker_free_sim import scenario
from broker_free_sim.faults import FaultModel, parse_faults
from broker_free_sim.inbox import Inbox
from broker_free_sim.timing import Timing
from runtime.launcher import free_ports
from runtime.transport import ALIVE, MESSAGE, ZenohBus, zenoh_config
from tests.support import best, wait_for


# ---------------------------------------------------------------- the inbox


def test_reordered_arrivals_are_handed_over_in_arrival_order_and_the_newest_counts():
    """Jitter of up to 3 ms on a 0.5 ms pace reorders robot 1's bests: the inbox hands each
    over once it has arrived, in the order of arrival, unless a newer one was handed over
    before it (it is superseded: nothing older than a best handed out is ever handed out),
    and a round is fresh only if a best newer than any handed over before came in."""
    faults = parse_faults({"jitter": 0.003}, None, 2)
    sc = scenario.load(None, {"robots.count": 2, "graph.kind": "complete"})
    t = Timing(sc)
    inbox = Inbox(0, (1,), t, FaultModel(faults, 4))
    model = FaultModel(faults, 4)
    arrival = {}
    for g in range(10):
        inbox.offer(best(1, 0, g, g + 1), 270, t.round_time(1, 0, g))
        arrival[g] = t.round_time(1, 0, g) + round(model.decide(1, 0, g + 1, 0.0).delay_s * 1e9)
    handed, fresh, newest = [], 0, -1
    for g in range(20):
        got = [m.generation for m in inbox.take((0, g), t.round_time(0, 0, g))]
        assert all(arrival[x] <= t.round_time(0, 0, g) for x in got)
        assert got == sorted(got, key=lambda x: (arrival[x], x))
        handed += got
        fresh += bool(got) and max(got) > newest
        newest = max([newest, *got])
    by_arrival = sorted(range(10), key=lambda x: (arrival[x], x))
    records = [x for i, x in enumerate(by_arrival) if all(x > y for y in by_arrival[:i])]
    assert handed == records and handed[-1] == 9  # each newer than all before it, up to the newest
    assert len(handed) < 10  # the links reordered some: those overtaken were superseded
    assert inbox.missed == [20 - fresh]


def test_whom_a_wall_clock_round_waits_for():
    """realtime: a neighbour is waited for until its best of the round arrives or is lost;
    not when it is dead, not past generation 0 of a tick it has not shown up in, not after
    its final best of the tick, not after a timed-out wait in the tick."""
    sc = scenario.load(None, {"network.mode": "realtime"})
    inbox = Inbox(0, (1, 2), Timing(sc))
    assert inbox.waiting_for((0, 0)) == [1, 2]
    inbox.offer(best(1, 0, 0, 1), 270, 10)
    assert inbox.waiting_for((0, 0)) == [1, 2]  # it has come off the transport, but arrives at 10 ns
    inbox.deliver(10)
    assert inbox.waiting_for((0, 0)) == [2]  # robot 1's has arrived
    assert inbox.waiting_for((0, 0), alive=lambda i: i != 2) == []  # robot 2 is dead
    inbox.offer(best(1, 0, 1, 2), 270, 20)
    assert inbox.waiting_for((0, 1)) == [1] and inbox.deliver(20) is None
    assert inbox.waiting_for((0, 1)) == []  # robot 2 did not show up in tick 0: not waited for past generation 0
    inbox.offer(best(1, 0, 2, 3, final=True), 270, 30)
    inbox.deliver(30)
    assert inbox.waiting_for((0, 5)) == []  # robot 1's tick is over
    assert inbox.finals_pending(0, lambda i: True) == [2]
    inbox.timed_out(2, 0)
    assert inbox.finals_pending(0, lambda i: True) == [] and inbox.waiting_for((0, 0)) == []
    assert inbox.waiting_for((1, 0)) == [1, 2]  # a new tick, everyone again


def test_counts_are_per_link_and_zeroed_when_taken():
    sc = scenario.load(None)
    t = Timing(sc)
    inbox = Inbox(0, (1, 2), t, FaultModel(parse_faults({"drop": 1.0}, [{"from": 1, "to": 0, "drop": 0.0}], 3), 0))
    for g in range(3):
        inbox.offer(best(1, 0, g, g + 1), 270, t.round_time(1, 0, g))
        inbox.offer(best(2, 0, g, g + 1), 280, t.round_time(2, 0, g))
    counts = inbox.take_counts()
    assert counts["neighbours"].tolist() == [1, 2]
    assert (counts["received"].tolist(), counts["dropped"].tolist()) == ([3, 0], [0, 3])
    assert (counts["bytes"].tolist(), counts["bytes_received"].tolist()) == ([810, 840], [810, 0])
    assert all(v.sum() == 0 for k, v in inbox.take_counts().items() if k != "neighbours")


# ---------------------------------------------------------------- the bus, over two loopback sessions


@pytest.fixture
def two_buses():
    """Two peers on 127.0.0.1, plain TCP, connected; each with its bus. Closed after."""
    a_port, = free_ports(1)
    a = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{a_port}"))
    b = zenoh.open(zenoh_config(None, [f"tcp/127.0.0.1:{a_port}"]))
    buses = [ZenohBus(a, "t"), ZenohBus(b, "t")]
    try:
        assert wait_for(lambda: len(list(a.info.peers_zid())) >= 1, 10), "the peers never connected"
        yield buses
    finally:
        for bus in buses:
            bus.close()
        b.close()
        a.close()


def test_a_wait_wakes_at_its_deadline_when_nothing_comes(two_buses):
    receiver, _ = two_buses
    receiver.subscribe("best/1")
    t0 = time.monotonic()
    assert receiver.get(0.3, block_on="best/1") is None
    waited = time.monotonic() - t0
    assert 0.3 <= waited < 5.0  # never before the deadline; bounded after it


WAIT_S = 60.0  # a wait's deadline: one woken by what came ends before it, at any load


def test_a_wait_wakes_when_a_peer_comes(two_buses):
    receiver, sender = two_buses
    receiver.subscribe("best/1")
    receiver.watch_alive("alive/**")
    t0 = time.monotonic()
    sender.declare_alive("1")
    ev = None
    while ev is None and time.monotonic() - t0 < WAIT_S:  # blocked on best/1, woken by the token
        ev = receiver.get(WAIT_S, block_on="best/1")
    assert ev == (ALIVE, "1", True) and time.monotonic() - t0 < 10.0  # woken, long before the deadline


def test_a_wait_blocks_on_the_preferred_channel(two_buses):
    """Blocked on best/2, a sample that comes on best/1 meanwhile does not end the wait (it
    stays in its channel for the next look); blocked on best/1, it does."""
    import threading
    receiver, sender = two_buses
    receiver.subscribe("best/1")
    receiver.subscribe("best/2")
    pub = sender.session.declare_publisher(sender.prefix + "best/1")
    try:
        assert wait_for(lambda: pub.matching_status.matching, 10), "the subscriber never reached the publisher"
        threading.Timer(0.2, pub.put, args=(b"one",)).start()
        t0 = time.monotonic()
        assert receiver.get(1.0, block_on="best/2") is None and time.monotonic() - t0 >= 1.0
        assert receiver.get(0) == (MESSAGE, "best/1", b"one")  # it waited in best/1's channel
        threading.Timer(0.2, pub.put, args=(b"two",)).start()
        t0 = time.monotonic()
        assert receiver.get(WAIT_S, block_on="best/1") == (MESSAGE, "best/1", b"two")
        assert time.monotonic() - t0 < 5.0  # woken by the sample, long before the deadline
    finally:
        pub.undeclare()
