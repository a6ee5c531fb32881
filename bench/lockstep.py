#!/usr/bin/env python3
"""Zenoh lockstep exchange with no computation: the floor under a distributed control step.

Each of n peer processes publishes a Best-sized message per round on its own key and waits
for its neighbours' message of the same round (one subscriber per neighbour key), exactly
as the agents do, through the same bus, codec and inbox code. Also measures the one-way
latency (half the round trip) between two peers. Loopback only, bounded rounds.

  python3 -m bench.lockstep [--peers 4] [--rounds 1000] [--graph complete|ring] [--insecure]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time

import numpy as np



def _peer(idx, n, neighbours, endpoints, rounds, run_id, results, pingpong, credentials):
    from broker_free_sim import scenario
    from broker_free_sim.inbox import Inbox
    from broker_free_sim.messages import Best
    from broker_free_sim.timing import Timing
    from runtime.node import Message, Node

    # one tick of up to 50,000 generations of 1 ns each (a telemetry of more would not fit
    # LIMITS.message_bytes): round r at r ns of simulated time
    sc = scenario.load(None, {"robots.count": n, "graph.kind": "complete", "swarm.generations": 50_000,
                              "network.generation_time": 1e-9})
    with Node(sc, run_id, endpoints[idx], endpoints[:idx], credentials) as node:
        bus = node.bus
        for i in neighbours:
            bus.subscribe(f"best/{i}")
        bus.watch_alive("alive/**")
        bus.declare_alive(str(idx))
        node.wait_for_peers({str(i) for i in range(n)}, 30.0)
        time.sleep(0.2)  # let every peer's subscriptions settle
        timing = Timing(sc)
        inbox = Inbox(idx, neighbours, timing)
        plan = np.zeros(2 * (sc.mpc.horizon - 1))
        pose = np.zeros(3)

        def take_in(ev):
            if isinstance(ev, Message) and isinstance(ev.msg, Best):
                m = ev.msg
                inbox.offer(m, ev.size, timing.round_time(m.robot, m.tick, m.generation))

        def receive(r):  # as an agent's sync round; bounded: a peer that died ends the benchmark
            now, deadline = timing.round_time(idx, 0, r), time.monotonic() + 30.0
            while awaited := inbox.due(0, now):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"peer {idx}: round {r} not complete within 30 s")
                ev = node.receive(1.0, expect=f"best/{awaited[0]}")
                if ev is not None:
                    take_in(ev)
            inbox.take((0, r), now)

        def one_round(r):
            node.publish(Best(idx, 0, r, pose, plan, 0.0, False, r + 1))
            receive(r)

        if pingpong:  # peers 0 and 1 only: 0 sends, 1 echoes
            times = []
            for r in range(rounds):
                t0 = time.perf_counter()
                if idx == 0:
                    one_round(r)
                    times.append(time.perf_counter() - t0)
                else:
                    receive(r)
                    node.publish(Best(idx, 0, r, pose, plan, 0.0, False, r + 1))
            results.put((idx, np.median(times) / 2 if times else None))
        else:
            for r in range(20):  # warm-up rounds
                one_round(r)
            t0 = time.perf_counter()
            for r in range(20, 20 + rounds):
                one_round(r)
            results.put((idx, (time.perf_counter() - t0) / rounds))
        time.sleep(0.3)  # keep the session until the others are done with it


def measure(peers: int, rounds: int, graph: str = "complete", pingpong: bool = False, insecure: bool = False) -> float:
    """Seconds per lockstep round (mean over peers), or the one-way latency with pingpong;
    authenticated as a run is (mutual TLS, access control) unless `insecure`."""
    from runtime import certificates
    from broker_free_sim.formation import graph_neighbours
    from runtime.launcher import free_ports
    from runtime.transport import configure_zenoh_runtime

    configure_zenoh_runtime()  # the same thread pools as a run's peers

    n = 2 if pingpong else peers
    nbrs = graph_neighbours(graph, n)
    endpoints = [f"{'tcp' if insecure else 'tls'}/127.0.0.1:{p}" for p in free_ports(n)]
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    run_id = f"lockstep{time.monotonic_ns() % 10**8}"
    creds = {} if insecure else certificates.make(run_id, [f"agent:{i}" for i in range(n)])
    procs = [ctx.Process(target=_peer, args=(i, n, nbrs[i], endpoints, rounds, run_id, results, pingpong,
                                             creds.get(f"agent:{i}")))
             for i in range(n)]
    for p in procs:
        p.start()
    try:
        got = dict(results.get(timeout=120) for _ in procs)
    finally:
        for p in procs:
            p.join(10)
            if p.exitcode is None:
                p.kill()
                p.join()
    vals = [v for v in got.values() if v is not None]
    return float(np.mean(vals))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--peers", type=int, default=4)
    p.add_argument("--rounds", type=int, default=1000)
    p.add_argument("--graph", default="complete", choices=("complete", "ring"))
    p.add_argument("--insecure", action="store_true", help="plain TCP, no access control (as launch.py --insecure)")
    a = p.parse_args(argv)
    if a.peers < 2 or not 1 <= a.rounds <= 49_000:
        p.error("--peers >= 2 and 1 <= --rounds <= 49000 (one tick of 50,000 generations, the warm-up included)")
    one_way = measure(2, a.rounds, pingpong=True, insecure=a.insecure)
    round_s = measure(a.peers, a.rounds, a.graph, insecure=a.insecure)
    print(f"one-way latency (half round trip, median): {one_way * 1e6:.0f} us")
    print(f"lockstep round, {a.peers} peers, {a.graph}: {round_s * 1e3:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
