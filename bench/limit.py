"""The machine's limit for CPSO's rollout: the fewest nanoseconds a particle-step can take.

  python -m bench.limit                      the paper's swarm, 96 robots, 1 thread and every core
  python -m bench.limit --robots 24 --separation

A minimal compiled loop of exactly the arithmetic a generation of the real kernel does
(agents/cpso.py): for each of G generations and each of R robots (generation by
generation, as the exchange between generations makes the real kernel go), eq. 8's
formation terms of two neighbours from their predicted states (a ring), 100 particles
rolled out over the horizon's N - 1 unicycle steps (broker_free_sim/model.py advance: the
same polynomial sine and cosine), each step's tracking and formation terms in eq. 8's
quadratic form (broker_free_sim/cost.py: what the neighbours' terms reduce to), optionally
a separation hinge from two neighbours' predicted positions (with --separation: the cost
of a run with bodies), the personal and global bests, and the move (eq. 3, eq. 2) with r1
and r2 drawn inside the loop from the same keyed SplitMix64 stream (broker_free_sim/
streams.py), and the new global best rolled out once, for the neighbours' next generation
(each robot's plan rolled out once a generation: the least the formation terms need). It
has none of the real kernel's other work: no allocation, no spread, no Python between
generations, no exchange. No fastmath, as the
real kernel: the same operations in the same order, so no implementation of this
arithmetic can beat it on this machine by much.

It prints ns per particle-step (a particle advanced one horizon step) on one thread and on
every core numba sees, and L: the real-time factor of R robots x 10 ticks a second x G
generations at that speed, the bound the benchmarks compare each runtime against
(bench/scale.py, docs/scale.md).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
from numba import njit, prange

from broker_free_sim.model import advance, wrap_angle
from broker_free_sim.streams import SWARM_MOVE, absorb, stream_key, uniform_pair


@njit(cache=True, nogil=True)
def _generation(r, g, generations, x, v, pbest, pbest_cost, best, scratch, pose, ref, quad, lin, others, reach, weight,
                lo, hi, vmax, dt, seed, states, offsets, q):
    """Generation g of robot r: its neighbours' formation terms from their predicted states,
    then evaluate, update the bests, move (not after the last); last, its own new global
    best rolled out once, for its neighbours' next generation."""
    d, n = x.shape[1], x.shape[2]
    h = d // 2
    robots = x.shape[0]
    lin = lin[r]
    lin[:] = 0.0
    for nb in ((r + robots - 1) % robots, (r + 1) % robots):  # two neighbours on a ring: eq. 8's coupling terms
        for k in range(h + 1):
            for c in range(3):
                err = ref[r, k, c] + offsets[nb, c] - states[nb, k, c] if c < 2 else wrap_angle(
                    ref[r, k, c] - states[nb, k, c])
                lin[k, c] += 2.0 * q[c] * err
    xr, vr, pb, pc = x[r], v[r], pbest[r], pbest_cost[r]
    px, py, pt, pcs, psn, cost = scratch[r, 0], scratch[r, 1], scratch[r, 2], scratch[r, 3], scratch[r, 4], scratch[r, 5]
    c0, s0 = math.cos(pose[r, 2]), math.sin(pose[r, 2])
    for p in range(n):
        px[p], py[p], pt[p], pcs[p], psn[p], cost[p] = pose[r, 0], pose[r, 1], pose[r, 2], c0, s0, 0.0
    for k in range(h):
        rx, ry, rt = ref[r, k + 1, 0], ref[r, k + 1, 1], ref[r, k + 1, 2]
        for p in range(n):
            a, b, c, e, f = advance(px[p], py[p], pt[p], pcs[p], psn[p], xr[k, p], xr[h + k, p], dt)
            px[p], py[p], pt[p], pcs[p], psn[p] = a, b, c, e, f
            ex, ey, et = rx - a, ry - b, wrap_angle(rt - c)
            cost[p] += ((quad[0] * ex - lin[k, 0]) * ex + (quad[1] * ey - lin[k, 1]) * ey
                        + (quad[2] * et - lin[k, 2]) * et)
        if reach > 0.0:
            for o in range(others.shape[1]):
                ox, oy = others[r, o, k + 1, 0], others[r, o, k + 1, 1]
                for p in range(n):
                    dx, dy = px[p] - ox, py[p] - oy
                    hinge = max(0.0, reach - math.sqrt(dx * dx + dy * dy))
                    cost[p] += weight * hinge * hinge
    for p in range(n):
        if cost[p] < pc[p]:
            pc[p] = cost[p]
            for i in range(d):
                pb[i, p] = xr[i, p]
    for p in range(n):
        if pc[p] < pc[best[r]]:
            best[r] = p
    bx, by, bt, bc, bs = pose[r, 0], pose[r, 1], pose[r, 2], c0, s0  # the new global best's predicted states
    for k in range(h):
        bx, by, bt, bc, bs = advance(bx, by, bt, bc, bs, pb[k, best[r]], pb[h + k, best[r]], dt)
        states[r, k + 1, 0], states[r, k + 1, 1], states[r, k + 1, 2] = bx, by, bt
    if g == generations:
        return
    key = stream_key(seed, np.uint64(SWARM_MOVE), np.uint64(r), np.uint64(0), np.uint64(g))
    w, bb = 0.9 - 0.5 * (g - 1) / (generations - 1), best[r]
    for i in range(d):
        low, high, limit, gb = lo[i], hi[i], vmax[i], pb[i, bb]
        for p in range(n):
            r1, r2 = uniform_pair(absorb(key, i * n + p))
            xp = xr[i, p]
            vel = w * vr[i, p] + 2.0 * r1 * (pb[i, p] - xp) + 2.0 * r2 * (gb - xp)
            vel = min(max(vel, -limit), limit)
            vr[i, p] = vel
            xr[i, p] = min(max(xp + vel, low), high)


@njit(cache=True, parallel=True, nogil=True)
def parallel_loop(robots, generations, *args):
    """Each generation of every robot, the robots over numba's threads: generation by
    generation, as an exchange between them makes the real kernel go."""
    for g in range(1, generations + 1):
        for r in prange(robots):
            _generation(r, g, generations, *args)


@njit(cache=True, nogil=True)
def serial_loop(robots, generations, *args):
    """parallel_loop in the calling thread."""
    for g in range(1, generations + 1):
        for r in range(robots):
            _generation(r, g, generations, *args)


def measure(robots: int, generations: int, particles: int, horizon: int, separation: bool, threads: int,
            repeats: int = 5) -> float:
    """The fastest of `repeats` runs, in ns per particle-step."""
    import numba  # noqa: PLC0415
    rng = np.random.default_rng(0)
    d = 2 * (horizon - 1)
    lo, hi = -np.r_[np.full(horizon - 1, 0.5), np.full(horizon - 1, 1.5)], np.r_[np.full(horizon - 1, 0.5),
                                                                                  np.full(horizon - 1, 1.5)]
    vmax = 0.2 * (hi - lo)
    pose = rng.uniform(-1, 1, (robots, 3))
    ref = rng.uniform(-1, 1, (robots, horizon, 3))
    quad, lin = np.array([1.0, 1.0, 0.5]), np.zeros((robots, horizon, 3))
    others = rng.uniform(-1, 1, (robots, 2, horizon, 2))
    x = rng.uniform(lo[:, None], hi[:, None], (robots, d, particles))
    state = dict(x=x, v=np.zeros_like(x), pbest=x.copy(), pbest_cost=np.full((robots, particles), np.inf),
                 best=np.zeros(robots, np.int64), scratch=np.zeros((robots, 6, particles)),
                 states=rng.uniform(-1, 1, (robots, horizon, 3)))
    offsets, q = rng.uniform(-0.1, 0.1, (robots, 2)), np.array([0.5, 0.5, 0.25])
    loop = parallel_loop if threads > 1 else serial_loop
    before = numba.get_num_threads()
    numba.set_num_threads(threads if threads > 1 else before)
    try:
        args = lambda: (robots, generations, state["x"], state["v"], state["pbest"], state["pbest_cost"],  # noqa: E731
                        state["best"], state["scratch"], pose, ref, quad, lin, others, 0.25 if separation else 0.0,
                        1000.0, lo, hi, vmax, 0.1, np.uint64(7), state["states"], offsets, q)
        loop(*args())  # compile or load
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            loop(*args())
            best = min(best, time.perf_counter() - t0)
    finally:
        numba.set_num_threads(before)
    return best / (robots * generations * particles * (horizon - 1)) * 1e9


def limit_rtf(ns: float, robots: int, generations: int, particles: int, horizon: int, dt: float = 0.1) -> float:
    """The real-time factor at `ns` per particle-step: simulated seconds per wall second."""
    per_second = robots * generations * particles * (horizon - 1) / dt  # particle-steps per simulated second
    return 1e9 / (ns * per_second)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=96)
    p.add_argument("--generations", type=int, default=100)
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--separation", action="store_true", help="add the separation hinge from two neighbours")
    a = p.parse_args(argv)
    import numba  # noqa: PLC0415
    cores = numba.config.NUMBA_NUM_THREADS
    print(f"minimal loop: {a.robots} robots x {a.generations} generations x {a.particles} particles, horizon "
          f"{a.horizon}{', separation hinge' if a.separation else ''}")
    for threads in sorted({1, cores}):
        ns = measure(a.robots, a.generations, a.particles, a.horizon, a.separation, threads)
        rtf = limit_rtf(ns, a.robots, a.generations, a.particles, a.horizon)
        print(f"  {threads} thread{'s' if threads > 1 else ''}: {ns:.2f} ns per particle-step, L = {rtf:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
