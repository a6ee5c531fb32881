"""The modified cooperative PSO of the paper (section 2), one swarm per robot.

The optimiser is a few pure steps over one swarm state, each compiled and usable alone:
  initial_swarm   own warm start + neighbours' best particles + uniform rest (2.1.1)
  update_bests    personal and global bests from this generation's costs (Algorithm 1)
  move            eq. 3 (velocity, clamped) then eq. 2 (position, clipped to the bounds)
`team_generation` fuses evaluation against the neighbours' bests held (2.1.2),
update_bests and move into one compiled call for every robot a process holds: the hot
path, one call per generation whether the process holds one robot (an agent process) or
the whole team (the in-process runtime), its robots spread over the machine's cores. The
exchange of global bests happens between calls, outside (agents/team.py).

Every draw is made inside the compiled steps from the run's keyed streams
(broker_free_sim/streams.py, numerics version 2): the uniform particles of robot j's
swarm at tick k from the stream (seed, SWARM_INIT, j, k), the r1 and r2 of its move after
generation g from (seed, SWARM_MOVE, j, k, g), one draw per particle and dimension giving
both. So a robot's swarm is the same whichever process, thread or order computes it.

Algorithm 1 moves the swarm after every evaluation; the move after the last one is never
evaluated (the step ends with the global best), so it is not made: G evaluations and G - 1
moves, move l with inertia w_l falling linearly from w_1 to w_G (0.9 to 0.4; the last move
made is w_{G-1}).

Swarm arrays are dimension-major, (D, P): the loops run over contiguous particles. A
team's arrays stack its robots' on a first axis, (R, D, P), and its neighbours' plans
held as one table of slots with robot r's in nb_ptr[r]:nb_ptr[r + 1] (agents/team.py
StepArrays): each robot's slice is exactly the arrays a lone robot would have, so a robot
computes the same bits alone or in a team.

`team_generation` takes some thirty inputs, many of them arrays of the same shape (P and
Q, lo and hi): they are gathered by name in a `TeamInputs` whose fields are the kernel's
parameters, name for name and in order (checked by tests/test_cpso.py: a field out of
order would hand it one array as another), and spread into the call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from broker_free_sim.cost import coupling_into, keep_clear_of, swarm_cost_scratch
from broker_free_sim.model import rollout_swarm_into, shift_plan_into
from broker_free_sim.passing import with_ghosts
from broker_free_sim.streams import SWARM_INIT, SWARM_MOVE, absorb, stream_key, uniform53, uniform_pair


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


@njit(cache=True)
def uniform_positions_into(x, lo, hi, key):
    """x (D, P) uniform in [lo, hi] per dimension, particle p of dimension i from draw
    i P + p of the stream `key` (53-bit uniforms: lo + (hi - lo) u)."""
    d, n = x.shape
    for i in range(d):
        low, span = lo[i], hi[i] - lo[i]
        for p in range(n):
            x[i, p] = low + span * uniform53(absorb(key, i * n + p))


def initial_swarm_into(state: SwarmState, seeds, lo, hi, key) -> None:
    """Seeds (own warm start first, then neighbours' bests), the rest uniform in the bounds,
    into the swarm's own arrays; velocities zero, personal bests not yet evaluated.

    Every particle's uniform draw is made whatever the number of seeds (a seed then takes
    its place), so a robot's swarm does not depend on how many neighbours it has."""
    x = state.x
    uniform_positions_into(x, lo, hi, key)
    for i, s in enumerate(seeds[:x.shape[1]]):
        x[:, i] = np.clip(s, lo, hi)
    state.v[:] = 0.0
    state.pbest[:] = x
    state.pbest_cost[:] = np.inf
    state.best = 0


NEIGHBOUR_SEED_RULES = ("newest", "current", "none")  # swarm.neighbour_seeds, as the kernel takes it (its index)


@njit(cache=True)
def initial_swarms_into(which, seed, tick, robots, x, v, pbest, pbest_cost, best, lo, hi, warm, nb_ptr, nb_plans,
                        nb_stamp, nb_shifts, rule, seeded):
    """The first swarm of the tick of each robot in `which` (team indices), into the team's
    arrays (initial_swarm_into's, in one call): its uniform particles from the stream
    (seed, SWARM_INIT, robot, tick), then, if `seeded`, its warm start warm[r] and the
    neighbours' bests held by the rule NEIGHBOUR_SEED_RULES[rule] (paper 2.1.1,
    swarm.neighbour_seeds): "newest", each usable one advanced to the tick as a warm start
    is (in lockstep, its warm start of this tick); "current", only those of this tick."""
    d = x.shape[1]
    n = x.shape[2]
    shifted = np.empty(d)
    for t in range(which.shape[0]):
        r = which[t]
        xr = x[r]
        uniform_positions_into(xr, lo, hi, stream_key(seed, np.uint64(SWARM_INIT), np.uint64(robots[r]),
                                                      np.uint64(tick), np.uint64(0)))
        if seeded:
            column = 0
            for e in range(nb_ptr[r] - 1, nb_ptr[r + 1]):  # e = nb_ptr[r] - 1: the own warm start first
                if column >= n:
                    break
                if e < nb_ptr[r]:
                    source = warm[r]
                else:
                    if rule == 2 or nb_stamp[e, 0] < 0 or nb_shifts[e] < 0 or (rule == 1 and nb_stamp[e, 0] != tick):
                        continue
                    if rule == 0:
                        shift_plan_into(nb_plans[e], nb_shifts[e], shifted)
                        source = shifted
                    else:
                        source = nb_plans[e]
                for i in range(d):
                    xr[i, column] = min(max(source[i], lo[i]), hi[i])
                column += 1
        v[r] = 0.0
        pbest[r] = xr
        pbest_cost[r] = np.inf
        best[r] = 0


def initial_swarm(seeds, lo, hi, particles: int, key) -> SwarmState:
    """A new swarm of `particles` (initial_swarm_into), its uniform particles from the stream `key`."""
    d = lo.shape[0]
    state = SwarmState(np.empty((d, particles)), np.zeros((d, particles)), np.empty((d, particles)),
                       np.full(particles, np.inf))
    initial_swarm_into(state, seeds, lo, hi, key)
    return state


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
def _move(x, v, pbest, best, w, c1, c2, lo, hi, vmax, key):
    """eq. 3 then eq. 2, r1 and r2 of particle p in dimension i the two halves of draw
    i P + p of the stream `key`; velocities clamped to vmax, positions clipped to [lo, hi]."""
    d, n = x.shape
    for i in range(d):
        low, high, limit, gb = lo[i], hi[i], vmax[i], pbest[i, best]
        for p in range(n):
            r1, r2 = uniform_pair(absorb(key, i * n + p))
            xp = x[i, p]
            vel = w * v[i, p] + c1 * r1 * (pbest[i, p] - xp) + c2 * r2 * (gb - xp)
            vel = min(max(vel, -limit), limit)
            v[i, p] = vel
            x[i, p] = min(max(xp + vel, low), high)


@njit(cache=True, fastmath=True)  # telemetry only: reassociation is harmless here
def _spread(x):
    """RMS distance of the particles from their mean position, in one pass: each
    dimension's sum and sum of squares about its first particle (a shift that keeps a
    converged swarm's tiny spread clear of cancellation)."""
    d, n = x.shape
    total = 0.0
    for i in range(d):
        x0 = x[i, 0]
        s = 0.0
        q = 0.0
        for p in range(n):
            u = x[i, p] - x0
            s += u
            q += u * u
        total += q - s * s / n
    return np.sqrt(max(total, 0.0) / n)


def update_bests(state: SwarmState, costs) -> None:
    state.best = _update_bests(state.x, state.pbest, state.pbest_cost, np.asarray(costs, float), state.best)


def move(state: SwarmState, w: float, c1: float, c2: float, b: Bounds, key) -> None:
    """The move (eq. 3, eq. 2) with r1, r2 from the stream `key` (streams.key(seed, SWARM_MOVE, ...))."""
    _move(state.x, state.v, state.pbest, state.best, w, c1, c2, b.lo, b.hi, b.vmax, np.uint64(key))


@njit(cache=True)
def neighbour_states(poses, plans, shifts, dt, n_states):
    """Predicted states (n, N, 3) of each neighbour's plan (n, D) from its pose (n, 3).

    A plan `shift` prediction steps old is advanced by `shift` states (holding the last);
    a negative shift marks a neighbour with no usable plan (its states stay zero).
    """
    out = np.empty((plans.shape[0], n_states, 3))
    neighbour_states_into(poses, plans, shifts, dt, out, np.empty((n_states, 3, 1)))
    return out


@njit(cache=True)
def neighbour_states_into(poses, plans, shifts, dt, out, buf):
    """neighbour_states into out (n, N, 3), rolled out in buf (N, 3, 1)."""
    n, d = plans.shape
    n_states = out.shape[1]
    for i in range(n):
        if shifts[i] < 0:
            out[i] = 0.0
            continue
        rollout_swarm_into(poses[i], plans[i].reshape(d, 1), dt, buf)
        for k in range(n_states):
            src = min(k + shifts[i], n_states - 1)
            for c in range(3):
                out[i, k, c] = buf[src, c, 0]


@njit(cache=True, inline="always")
def plan_rollout_into(pose, plan, dt, out, buf):
    """One plan's predicted states (N, 3) into out, rolled out in buf (N, 3, 1): what
    neighbour_states does for each neighbour, for a held plan rolled out once."""
    rollout_swarm_into(pose, plan.reshape(plan.shape[0], 1), dt, buf)
    for k in range(out.shape[0]):
        for c in range(3):
            out[k, c] = buf[k, c, 0]


@njit(cache=True, inline="always")
def held_states_into(poses, plans, shifts, rollouts, fresh, dt, out, buf):
    """neighbour_states into out (n, N, 3) from each plan's rollout kept in rollouts (n, N, 3),
    rolled out again only where `fresh` says it is not (the same bits either way)."""
    n_states = out.shape[1]
    for i in range(plans.shape[0]):
        if shifts[i] < 0:
            out[i] = 0.0
            continue
        if not fresh[i]:
            plan_rollout_into(poses[i], plans[i], dt, rollouts[i], buf)
            fresh[i] = True
        for k in range(n_states):
            src = min(k + shifts[i], n_states - 1)
            for c in range(3):
                out[i, k, c] = rollouts[i, src, c]


@njit(cache=True, inline="always")  # inlined into team_generation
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
    n = ref.shape[0]
    nb_states = neighbour_states(nb_poses, nb_plans, nb_shifts, dt, n)
    return cost_context_of(nb_states, pose, ref, nb_shifts, nb_offsets, sensed, sensed_nb, keep_clear_weights,
                           passing, P, Q, np.empty(3), np.empty((n, 3)), np.empty((n, 3)))


@njit(cache=True, inline="always")
def cost_context_of(nb_states, pose, ref, nb_shifts, nb_offsets, sensed, sensed_nb, keep_clear_weights, passing, P, Q,
                    a, b, e):
    """cost_context from the neighbours' predicted states (n, N, 3) already rolled out, the
    Coupling terms' arrays in a (3,) and b (N, 3), e (N, 3) their work space."""
    coupling_terms = coupling_into(ref, P, Q, nb_states, nb_offsets, nb_shifts >= 0, a, b, e)
    avoided = with_ghosts(keep_clear_of(nb_states, nb_shifts, sensed, sensed_nb, keep_clear_weights), pose, passing)
    return coupling_terms, avoided


class TeamInputs(NamedTuple):
    """`team_generation`'s inputs that stay the same objects through a control step (the
    swarms' arrays and the neighbours' change in place), by name: its parameters after
    which, generation, w and do_move, in its order. Arrays of the team's R robots stack
    on a first axis; the neighbours' slots and the sensed robots' tracks are tables with
    robot r's rows in ptr[r]:ptr[r + 1]."""

    seed: np.uint64  # the run's seed: the draws' streams (broker_free_sim/streams.py)
    tick: int  # the control step
    robots: np.ndarray  # (R,) each robot's id
    best: np.ndarray  # (R,) each swarm's global best's column
    x: np.ndarray  # (R, D, P) the swarms (SwarmState), each (D, P) but the costs (R, P)
    v: np.ndarray
    pbest: np.ndarray
    pbest_cost: np.ndarray
    pose: np.ndarray  # (R, 3) where the plans start
    ref: np.ndarray  # (R, N, 3) the reference over the horizon
    offset: np.ndarray  # (R, 2) the robots' slots
    nb_ptr: np.ndarray  # (R + 1,) the neighbours' slots of robot r: nb_ptr[r]:nb_ptr[r + 1]
    nb_poses: np.ndarray  # the neighbours held, by slot: cost_context's
    nb_plans: np.ndarray
    nb_shifts: np.ndarray
    nb_offsets: np.ndarray
    sensed_ptr: np.ndarray  # (R + 1,) the robots robot r senses: sensed_ptr[r]:sensed_ptr[r + 1]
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
    costs: np.ndarray  # (R, G) out: the global best's cost after each generation
    spreads: np.ndarray  # (R, G) out: the spread of the positions each generation evaluated
    scratch: np.ndarray  # (R, 6, P) each robot's rollout states and costs,
    nb_states: np.ndarray  # (E, N, 3) its neighbours' predicted states,
    work: np.ndarray  # (R, 2N + 1, 3) its coupling terms A, B and their errors, and
    rollout: np.ndarray  # (R, N, 3, 1) a neighbour's plan rolled out: a generation's work space
    nb_rollout: np.ndarray  # (E, N, 3) each held plan rolled out once (StepArrays), and
    nb_fresh: np.ndarray  # (E,) whether it is
    roll: np.ndarray  # (R,) whether a robot's generation rolls its new global best out (for its publication)
    best_rollout: np.ndarray  # (R, N, 3) out: where


@njit(cache=True, nogil=True)
def robot_generation(r, g, w, do_move, seed, tick, robots, best, x, v, pbest, pbest_cost, pose, ref, offset, nb_ptr,
                     nb_poses, nb_plans, nb_shifts, nb_offsets, sensed_ptr, sensed, sensed_nb, obstacles,
                     keep_clear_weights, passing, dt, P, Q, c1, c2, lo, hi, vmax, costs, spreads, scratch, nb_states,
                     work, rollout, nb_rollout, nb_fresh, roll, best_rollout):
    """Generation g of robot r (the team's index): evaluate its swarm against the
    neighbours' bests it holds, update its bests and, if do_move, move it; if roll[r], roll
    its global best out (the states its neighbours in the team will predict of it)."""
    a, b = nb_ptr[r], nb_ptr[r + 1]
    s, e = sensed_ptr[r], sensed_ptr[r + 1]
    n = ref.shape[1]
    space, terms = scratch[r], work[r]
    states = nb_states[a:b]
    held_states_into(nb_poses[a:b], nb_plans[a:b], nb_shifts[a:b], nb_rollout[a:b], nb_fresh[a:b], dt, states,
                     rollout[r])
    coupling_terms, avoided = cost_context_of(states, pose[r], ref[r], nb_shifts[a:b], nb_offsets[a:b], sensed[s:e],
                                              sensed_nb[s:e], keep_clear_weights, passing, P, Q, terms[0],
                                              terms[1:n + 1], terms[n + 1:])
    xr = x[r]
    evaluated = space[5]
    swarm_cost_scratch(pose[r], xr, dt, ref[r], offset[r], coupling_terms, avoided, obstacles, keep_clear_weights,
                       evaluated, space[:5])
    spreads[r, g - 1] = _spread(xr)
    best[r] = _update_bests(xr, pbest[r], pbest_cost[r], evaluated, best[r])
    costs[r, g - 1] = pbest_cost[r, best[r]]
    if roll[r]:
        column = best[r]
        rollout_swarm_into(pose[r], pbest[r][:, column:column + 1], dt, rollout[r])
        for k in range(n):
            for c in range(3):
                best_rollout[r, k, c] = rollout[r, k, c, 0]
    if do_move:
        _move(xr, v[r], pbest[r], best[r], w, c1, c2, lo, hi, vmax,
              stream_key(seed, np.uint64(SWARM_MOVE), np.uint64(robots[r]), np.uint64(tick), np.uint64(g)))


@njit(cache=True, nogil=True, parallel=True)
def team_generation(which, generation, w, do_move, *inputs):
    """One generation of each robot in `which` (team indices), over the machine's threads:
    robot which[t] runs generation[t] with inertia w[t], moving if do_move[t]. inputs:
    TeamInputs."""
    for t in prange(which.shape[0]):
        robot_generation(which[t], generation[t], w[t], do_move[t], *inputs)


@njit(cache=True, nogil=True)
def robot_generations(which, generation, w, do_move, *inputs):
    """team_generation in the calling thread: for one robot, or a process that leaves the
    other cores to other processes. Each robot's arithmetic is the same in both (no
    fastmath: nothing is reassociated), so a robot gives the same bits whichever runs it
    (tests/test_team.py)."""
    for t in range(which.shape[0]):
        robot_generation(which[t], generation[t], w[t], do_move[t], *inputs)
