"""Passing on the right: the convention that breaks the symmetric deadlock of robots that
keep clear of each other by best responses, and keeps robots that only sense each other
from dodging into each other.

Robots that meet, each keeping clear of the others by the separation hinge
(broker_free_sim/cost.py), have mirror-image ways past. A robot that answers the others'
last plans (dmpc, CPSO) or their tracks (sensing) may pick the mirror image of another's
choice, and four that meet at once on swap, each yielding to the others, stop round the
centre for good: a symmetric deadlock, a force equilibrium of the hinges and the pull to
the slots (Grover, Liu and Sycara 2020; Chen, Guo and Li 2024), at which every way on
costs each robot more over its short horizon than standing. Road traffic's convention
removes the choice and the equilibrium: every robot passes the others on the right (the
right-hand rule of Zhou et al. 2017's buffered Voronoi cells). It is put in the cost the
way the hybrid reciprocal velocity obstacle (Snape et al. 2011) widens a velocity
obstacle on one side: robot j keeps clear of each robot i near it and of a ghost of i, i's
predicted track moved `SIDE` x the safety distance to i's own right (j's left, across
the line from j to i) and `NEAR` x the safety distance towards j. The ghost is where i
would be if it kept to the convention. Passing i on j's left costs the ghost's hinge as
well; and near i, where a deadlock stands, the ghost's hinge pushes j back and to its
right, so that the robots of a standstill turn round each other like a roundabout.

The ghosts are data, not terms: the same separation hinge over more positions, so every
kernel that keeps clear (CPSO's swarm cost, the best response's gradient) takes them
unchanged, and with no separation (no bodies: the paper's scenarios) there are none. The
plant's closed-loop cost and the gaps are of the game without them: what the team pays.
Measured on swap (docs/completion.md): dmpc, which stood deadlocked from 1.7 s on,
completes in 4.0 s; the SIDE and NEAR tried and why these are there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SIDE, NEAR = 0.5, 0.5  # the ghost's offset from the robot, to its right and towards the other, x the safety distance


def ghost_params(safety, mpc) -> np.ndarray:
    """(side, near, engage) in metres for `with_ghosts`; zeros (no ghosts) without
    separation or with safety.passing = "none". engage: the centre distance beyond which
    no ghost can reach a robot within the horizon (both move at most v_max)."""
    if not safety.separating or safety.passing == "none":
        return np.zeros(3)
    d = safety.min_separation
    return np.array([SIDE * d, NEAR * d, d * (1.0 + math.hypot(SIDE, NEAR)) + 2.0 * mpc.horizon_travel])


@njit(cache=True)
def with_ghosts(others, pose, params):
    """others (n, N, 2), the positions robot j at `pose` keeps clear of, and after them a
    ghost of each one within params[2] (engage) of j at k = 0: its track moved params[0]
    to j's left of the line from j to it and params[1] towards j. `others` itself where
    params[0] is 0 or none is that near."""
    n = others.shape[0]
    side, near, engage = params[0], params[1], params[2]
    if side <= 0.0 or n == 0:
        return others
    close = np.zeros(n, np.bool_)
    count = 0
    for o in range(n):
        dx, dy = others[o, 0, 0] - pose[0], others[o, 0, 1] - pose[1]
        d = math.sqrt(dx * dx + dy * dy)
        close[o] = 0.0 < d <= engage
        count += close[o]
    if count == 0:
        return others
    n_states = others.shape[1]
    out = np.empty((n + count, n_states, 2))
    out[:n] = others
    m = n
    for o in range(n):
        if not close[o]:
            continue
        dx, dy = others[o, 0, 0] - pose[0], others[o, 0, 1] - pose[1]
        d = math.sqrt(dx * dx + dy * dy)
        ux, uy = dx / d, dy / d  # from j to the other
        gx, gy = -uy * side - ux * near, ux * side - uy * near  # a quarter turn left, and back towards j
        for k in range(n_states):
            out[m, k, 0] = others[o, k, 0] + gx
            out[m, k, 1] = others[o, k, 1] + gy
        m += 1
    return out
