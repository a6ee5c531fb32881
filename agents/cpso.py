"""The modified cooperative PSO of the paper (section 2), one swarm per robot.

The optimiser is a few pure steps over one swarm state, each compiled and usable alone:
  initial_swarm   own warm start + neighbours' best particles + uniform rest (2.1.1)
  update_bests    personal and global bests from this generation's costs (Algorithm 1)
  move            eq. 3 (velocity, clamped) then eq. 2 (position, clipped to the bounds)
`generation` fuses evaluation against the neighbours' bests (2.1.2), update_bests and
move into one compiled call: the hot path, ~300 calls per control step of the paper
scenario. The exchange of global bests happens between calls, outside.

Algorithm 1 moves the swarm after every evaluation; the move after the last one is never
evaluated (the step ends with the global best), so it is not made: G evaluations and G - 1
moves, move l with inertia w_l falling linearly from w_1 to w_G (0.9 to 0.4; the last move
made is w_{G-1}), the r1, r2 of every generation drawn as Algorithm 1 draws them.

Swarm arrays are dimension-major, (D, P): the loops run over contiguous particles.

`generation` takes some thirty inputs, many of them arrays of the same shape (P and Q,
lo and hi): they are gathered by name, once a control step, in a `GenerationInputs`
whose fields are the kernel's parameters, name for name and in order (checked by
tests/test_cpso.py: a field out of order would hand it one array as another), and spread into the call. Passing the NamedTuple itself would cost 2 us of
unboxing a call, 8 % of a generation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from broker_free_sim.cost import coupling, keep_clear_of, swarm_cost_into
from broker_free_sim.model import rollout_swarm_into
from broker_free_sim.passing import with_ghosts


@dataclass
class SwarmState:
    """One swarm, each array (D, P): positions x, velocities v, personal bests pbest; the
    personal bests' costs (P,) and the column of the global best."""

    x: np.ndarray
    v: np.ndarray
    pbest: np.ndarray
    pbest_cost: np.ndarray
    best: int = 0

    @property
    def gbest(self) -> np.ndarray:
        return self.pbest[:, self.best].copy()

    @property
    def gbest_cost(self) -> float:
        return float(self.pbest_cost[self.best])

    def positions(self) -> np.ndarray:
        """Particles as rows, (P, D)."""
        return self.x.T


@dataclass(frozen=True)
class Bounds:
    """Per dimension of a plan: its lower and upper bound and the velocity limit."""

    lo: np.ndarray
    hi: np.ndarray
    vmax: np.ndarray

    @classmethod
    def of(cls, lo, hi, velocity_limit: float) -> "Bounds":
        """The bounds lo..hi with a velocity limit of `velocity_limit` x each range."""
        lo, hi = np.array(lo, float), np.array(hi, float)
        return cls(lo, hi, velocity_limit * (hi - lo))


def bounds(horizon: int, v_max: float, omega_max: float):
    """Lower and upper bounds (D,) of a plan [v(1..N-1), omega(1..N-1)] (eq. 7)."""
    h = horizon - 1
    hi = np.concatenate([np.full(h, v_max), np.full(h, omega_max)])
    return -hi, hi


def inertia(generation: int, generations: int, w_start: float, w_end: float) -> float:
    """Inertia w_l falling linearly from w_start at l = 1 to w_end at l = G."""
    if generations == 1:
        return w_start
    return w_start + (w_end - w_start) * (generation - 1) / (generations - 1)


def initial_swarm(seeds, lo, hi, particles: int, rng: np.random.Generator) -> SwarmState:
    """Seeds (own warm start first, then neighbours' bests), the rest uniform in the bounds.

    The same uniform draws are made whatever the number of seeds, so a robot's random
    stream does not depend on how many neighbours it has. Velocities start at zero.
    """
    d = lo.shape[0]
    x = rng.uniform(lo[:, None], hi[:, None], size=(d, particles))
    for i, s in enumerate(seeds[:particles]):
        x[:, i] = np.clip(s, lo, hi)
    return SwarmState(x, np.zeros((d, particles)), x.copy(), np.full(particles, np.inf))


@njit(cache=True)
def _update_bests(x, pbest, pbest_cost, costs, best):
    """Personal bests from this generation's costs; returns the global best's column."""
    d, n = x.shape
    for p in range(n):
        if costs[p] < pbest_cost[p]:
            pbest_cost[p] = costs[p]
            for i in range(d):
                pbest[i, p] = x[i, p]
    for p in range(n):
        if pbest_cost[p] < pbest_cost[best]:
            best = p
    return best


@njit(cache=True)
def _move(x, v, pbest, best, w, c1, c2, lo, hi, vmax, r):
    """eq. 3 then eq. 2, r1 = r[0], r2 = r[1] (each (D, P)); velocities clamped to vmax,
    positions clipped to [lo, hi]."""
    d, n = x.shape
    for i in range(d):
        low, high, limit, gb = lo[i], hi[i], vmax[i], pbest[i, best]
        for p in range(n):
            xp = x[i, p]
            vel = w * v[i, p] + c1 * r[0, i, p] * (pbest[i, p] - xp) + c2 * r[1, i, p] * (gb - xp)
            vel = min(max(vel, -limit), limit)
            v[i, p] = vel
            x[i, p] = min(max(xp + vel, low), high)


@njit(cache=True, fastmath=True)  # telemetry only: reassociation is harmless here
def _spread(x):
    """RMS distance of the particles from their mean position."""
    d, n = x.shape
    total = 0.0
    for i in range(d):
        m = 0.0
        for p in range(n):
            m += x[i, p]
        m /= n
        for p in range(n):
            total += (x[i, p] - m) ** 2
    return np.sqrt(total / n)


def update_bests(state: SwarmState, costs) -> None:
    state.best = _update_bests(state.x, state.pbest, state.pbest_cost, np.asarray(costs, float), state.best)


def move(state: SwarmState, w: float, c1: float, c2: float, b: Bounds, r: np.ndarray) -> None:
    _move(state.x, state.v, state.pbest, state.best, w, c1, c2, b.lo, b.hi, b.vmax, r)


@njit(cache=True)
def neighbour_states(poses, plans, shifts, dt, n_states):
    """Predicted states (n, N, 3) of each neighbour's plan (n, D) from its pose (n, 3).

    A plan `shift` prediction steps old is advanced by `shift` states (holding the last);
    a negative shift marks a neighbour with no usable plan (its states stay zero).
    """
    n, d = plans.shape
    out = np.zeros((n, n_states, 3))
    buf = np.empty((n_states, 3, 1))
    for i in range(n):
        if shifts[i] < 0:
            continue
        rollout_swarm_into(poses[i], plans[i].reshape(d, 1), dt, buf)
        for k in range(n_states):
            src = min(k + shifts[i], n_states - 1)
            for c in range(3):
                out[i, k, c] = buf[src, c, 0]
    return out


@njit(cache=True, inline="always")  # inlined into generation
def cost_context(pose, ref, nb_poses, nb_plans, nb_shifts, nb_offsets, sensed, sensed_nb, keep_clear_weights, passing,
                 dt, P, Q):
    """What robot j's J_j is made of besides its own plan, from the neighbours' plans held:
    (the neighbours' Coupling terms (broker_free_sim/cost.py), the positions (n, N, 2) it
    keeps clear of). Those are the neighbours' predicted positions from their usable plans,
    the robots it senses and holds no usable plan of, and the passing convention's ghosts.

    The neighbours' poses (n, 3), plans (n, D), plan ages in prediction steps (nb_shifts,
    -1: none usable) and slots (n, 2); the robots it senses (their constant-velocity tracks
    (n_s, N, 2) and which neighbour each is, sensed_nb, -1 for none); the keep-clear
    weights (safety.Safety.kernel_weights); the ghosts' parameters (broker_free_sim/passing.py
    ghost_params; zeros: none); the cost's dT, P and Q.
    """
    nb_states = neighbour_states(nb_poses, nb_plans, nb_shifts, dt, ref.shape[0])
    coupling_terms = coupling(ref, P, Q, nb_states, nb_offsets, nb_shifts >= 0)
    avoided = with_ghosts(keep_clear_of(nb_states, nb_shifts, sensed, sensed_nb, keep_clear_weights), pose, passing)
    return coupling_terms, avoided


class GenerationInputs(NamedTuple):
    """`generation`'s inputs that stay the same objects through a control step (the swarm's
    arrays and the neighbours' change in place), by name: its parameters after best, w and
    do_move, in its order."""

    x: np.ndarray  # the swarm (SwarmState), each (D, P) but the costs (P,)
    v: np.ndarray
    pbest: np.ndarray
    pbest_cost: np.ndarray
    pose: np.ndarray  # (3,) where the plans start
    ref: np.ndarray  # (N, 3) the reference over the horizon
    offset: np.ndarray  # (2,) the robot's slot
    nb_poses: np.ndarray  # the neighbours and the robots sensed: cost_context's
    nb_plans: np.ndarray
    nb_shifts: np.ndarray
    nb_offsets: np.ndarray
    sensed: np.ndarray
    sensed_nb: np.ndarray
    obstacles: np.ndarray  # safety.Safety.kernel_obstacles()
    keep_clear_weights: np.ndarray  # safety.Safety.kernel_weights()
    passing: np.ndarray
    dt: float  # the prediction step dT
    P: np.ndarray  # (3,) the diagonals of P and Q (eq. 8)
    Q: np.ndarray
    c1: float  # eq. 3's weights of the personal and the global best
    c2: float
    lo: np.ndarray  # (D,) the bounds and the velocity limit (Bounds)
    hi: np.ndarray
    vmax: np.ndarray
    r: np.ndarray  # (2, D, P) the draws r1, r2, drawn anew before each generation


@njit(cache=True, nogil=True)  # Zenoh's receive thread may run while a generation computes
def generation(best, w, do_move, x, v, pbest, pbest_cost, pose, ref, offset, nb_poses, nb_plans, nb_shifts, nb_offsets,
               sensed, sensed_nb, obstacles, keep_clear_weights, passing, dt, P, Q, c1, c2, lo, hi, vmax, r):
    """One generation l: evaluate against the neighbours' bests of l-1, update bests, move.

    best: the swarm's global best's column; w: the move's inertia; do_move: whether to move
    (not after the last generation); the rest: GenerationInputs. Returns the spread of the
    positions evaluated, the global best's cost and its column.
    """
    coupling_terms, avoided = cost_context(pose=pose, ref=ref, nb_poses=nb_poses, nb_plans=nb_plans,
                                           nb_shifts=nb_shifts, nb_offsets=nb_offsets, sensed=sensed,
                                           sensed_nb=sensed_nb, keep_clear_weights=keep_clear_weights,
                                           passing=passing, dt=dt, P=P, Q=Q)
    costs = np.empty(x.shape[1])
    swarm_cost_into(pose=pose, plans=x, dt=dt, ref=ref, offset=offset, coupling_terms=coupling_terms, avoided=avoided,
                    obstacles=obstacles, keep_clear_weights=keep_clear_weights, out=costs)
    spread = _spread(x)
    best = _update_bests(x, pbest, pbest_cost, costs, best)
    if do_move:
        _move(x=x, v=v, pbest=pbest, best=best, w=w, c1=c1, c2=c2, lo=lo, hi=hi, vmax=vmax, r=r)
    return spread, pbest_cost[best], best

