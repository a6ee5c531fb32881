"""The Zenoh floor under a distributed control step: n peer processes exchanging a
Best-sized message per round in lockstep, with no computation, through the agents' own
bus, codec and inbox; and the one-way latency between two peers (half the round trip).
Loopback only, bounded rounds. `python -m bench.lockstep` prints both;
experiments/calibrate.py uses the latency."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np


def _peer(idx, n, neighbours, endpoints, rounds, run_id, results, pingpong, credentials):
    from broker_free_sim import scenario
    from broker_free_sim.inbox import Inbox
    from broker_free_sim.messages import Best
    from broker_free_sim.timing import Timing
    from runtime import liveliness
    from runtime.node import Message, Node

    # one tick of up to 50,000 generations of 1 ns each (a telemetry of more would not fit
    # LIMITS.message_bytes): round r at r ns of simulated time
    sc = scenario.load(None, {"robots.count": n, "graph.kind": "complete", "swarm.generations": 50_000,
                              "network.generation_time": 1e-9})
    with Node(sc, run_id, endpoints[idx], endpoints[:idx], credentials) as node:
        bus = node.bus
        for i in neighbours:
            bus.subscribe(f"best/{i}")
        bus.watch_alive(liveliness.EVERY)
        bus.declare_alive(liveliness.agent(idx))
        node.wait_for_peers({liveliness.agent(i) for i in range(n)}, 30.0)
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
                ev = node.receive(1.0, block_on=f"best/{awaited[0]}")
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
