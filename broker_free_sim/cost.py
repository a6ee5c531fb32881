"""The cost J_j of paper eq. 8, batched over a whole swarm, and the keep-clear terms.

  J_j = sum_k ||X~_j(k)||_P^2 + sum_{i in N_j} sum_k ||X~_j(k) - X~_i(k)||_Q^2 + avoidance,
  X~_j = [x_r + p_xj - x_j, y_r + p_yj - y_j, wrap(theta_r - theta_j)].

The neighbour terms depend on the particle only through X~_j, so they are expanded
once per generation into  sum_k sum_c (A_c e_c - B_kc) e_c + C  with A = P + n Q,
B = 2 Q sum_i e_i, C = sum_i sum_k Q e_i^2: three multiply-adds per predicted state.

Avoidance (broker_free_sim/safety.py, zero without bodies and obstacles): squared hinges
on the distance of each predicted position k = 1..N-1 from the other robots' predicted
positions and from the obstacles' segments, in the same pass. Each term, its value and
gradient, is written once (`separation`, `clearance`) and a robot's pass over them once
(`keep_clear_into`); every kernel of J_j, S and Phi uses them.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from broker_free_sim.model import advance, rollout_swarm_into, wrap_angle

# The particle-independent part of eq. 8: sum_k sum_c (quadratic_c e_c - linear_kc) e_c + constant.
Coupling = namedtuple("Coupling", ["quadratic", "linear", "constant"])


@njit(cache=True, inline="always")
def errors_into(states, ref, offset, out):
    """X~ (N, 3) of one robot's predicted states (N, 3) against the reference and its slot."""
    for k in range(states.shape[0]):
        out[k, 0] = ref[k, 0] + offset[0] - states[k, 0]
        out[k, 1] = ref[k, 1] + offset[1] - states[k, 1]
        out[k, 2] = wrap_angle(ref[k, 2] - states[k, 2])


@njit(cache=True)
def coupling(ref, weights_p, weights_q, nb_states, nb_offsets, nb_active):
    """The particle-independent part of eq. 8: Coupling(A (3,), B (N, 3), C) over the active neighbours."""
    n_states = ref.shape[0]
    return coupling_into(ref, weights_p, weights_q, nb_states, nb_offsets, nb_active, np.empty(3),
                         np.empty((n_states, 3)), np.empty((n_states, 3)))


@njit(cache=True)
def coupling_into(ref, weights_p, weights_q, nb_states, nb_offsets, nb_active, a, b, e):
    """coupling, its A (3,) and B (N, 3) into a and b, e (N, 3) its work space: a team's
    kernel keeps them per robot, allocated once."""
    n_states = ref.shape[0]
    b[:] = 0.0
    c = 0.0
    n = 0
    for i in range(nb_states.shape[0]):
        if not nb_active[i]:
            continue
        n += 1
        errors_into(nb_states[i], ref, nb_offsets[i], e)
        for k in range(n_states):
            for d in range(3):
                b[k, d] += 2.0 * weights_q[d] * e[k, d]
                c += weights_q[d] * e[k, d] * e[k, d]
    for d in range(3):
        a[d] = weights_p[d] + n * weights_q[d]
    return Coupling(a, b, c)


# The kernels' keep-clear weights (safety.Safety.kernel_weights, (3,)) by index: the reach of
# the separation from other robots (0: no separation term), its weight, the weight of the
# clearance from obstacles (0: no clearance term; each obstacle's row holds its reach).
SEPARATION_REACH, SEPARATION_WEIGHT, CLEARANCE_WEIGHT = 0, 1, 2

NO_OTHERS = np.zeros((0, 1, 2))
NO_KEEP_CLEAR = np.zeros(3)  # safety.Safety.kernel_weights of a run without avoidance


@njit(cache=True, inline="always")
def hinge2(dx, dy, reach):
    """max(0, reach - |(dx, dy)|)^2: the squared hinge of keeping `reach` away."""
    h = max(0.0, reach - math.sqrt(dx * dx + dy * dy))
    return h * h


@njit(cache=True, inline="always")
def hinge2_grad(dx, dy, reach, w):
    """d/d(dx, dy) of w max(0, reach - |(dx, dy)|)^2 (zero where the hinge is off or |.| = 0)."""
    d = math.sqrt(dx * dx + dy * dy)
    h = reach - d
    if h <= 0.0 or d == 0.0:
        return 0.0, 0.0
    f = -2.0 * w * h / d
    return f * dx, f * dy


@njit(cache=True, inline="always")
def segment_offset(px, py, obstacle):
    """(dx, dy) from an obstacle's segment (a kernel row: ax, ay, ex, ey, 1/|e|^2, reach) to a point."""
    dx, dy = px - obstacle[0], py - obstacle[1]
    t = min(max((dx * obstacle[2] + dy * obstacle[3]) * obstacle[4], 0.0), 1.0)
    return dx - t * obstacle[2], dy - t * obstacle[3]


@njit(cache=True, inline="always")
def separation(dx, dy, reach, weight):
    """The separation term weight max(0, reach - |(dx, dy)|)^2 of a robot at (dx, dy) from
    another, and its gradient w.r.t. (dx, dy): (value, d/ddx, d/ddy)."""
    gx, gy = hinge2_grad(dx, dy, reach, weight)
    return weight * hinge2(dx, dy, reach), gx, gy


@njit(cache=True, inline="always")
def clearance(px, py, obstacle, weight):
    """The clearance term of a robot at (px, py) from an obstacle (a kernel row, its reach
    obstacle[5]) and its gradient w.r.t. (px, py): (value, d/dpx, d/dpy)."""
    dx, dy = segment_offset(px, py, obstacle)
    return separation(dx, dy, obstacle[5], weight)


@njit(cache=True, inline="always")
def keep_clear_into(k, x, y, others, obstacles, keep_clear_weights, out, gx, gy):
    """Add the keep-clear terms of the positions (x[p], y[p]) at predicted state k into out[p]:
    the separation from each robot of `others` (n, N, 2) at k, then the clearance from each
    obstacle, each term skipped while its weights say so. With gx, gy of x's shape (not
    empty), their gradient w.r.t. x[p], y[p] is added into gx[p], gy[p]. The loops over
    positions are innermost so that they vectorise."""
    reach = keep_clear_weights[SEPARATION_REACH]
    w_sep, w_clr = keep_clear_weights[SEPARATION_WEIGHT], keep_clear_weights[CLEARANCE_WEIGHT]
    n_others = others.shape[0] if reach > 0.0 else 0
    n_obstacles = obstacles.shape[0] if w_clr > 0.0 else 0
    n = x.shape[0]
    with_grad = gx.size > 0
    for o in range(n_others):
        ox, oy = others[o, k, 0], others[o, k, 1]
        if with_grad:
            for p in range(n):
                value, fx, fy = separation(x[p] - ox, y[p] - oy, reach, w_sep)
                out[p] += value
                gx[p] += fx
                gy[p] += fy
        else:
            for p in range(n):
                out[p] += separation(x[p] - ox, y[p] - oy, reach, w_sep)[0]
    for q in range(n_obstacles):
        obstacle = obstacles[q]
        if with_grad:
            for p in range(n):
                value, fx, fy = clearance(x[p], y[p], obstacle, w_clr)
                out[p] += value
                gx[p] += fx
                gy[p] += fy
        else:
            for p in range(n):
                out[p] += clearance(x[p], y[p], obstacle, w_clr)[0]


@njit(cache=True)
def swarm_cost_into(pose, plans, dt, ref, offset, coupling_terms, avoided, obstacles, keep_clear_weights, out):
    """J_j of every plan in plans (D, P) into out (P,): rollout and cost in one pass.

    coupling_terms: the Coupling of the neighbours; avoided (n, N, 2): the predicted
    positions of the robots to keep clear of; obstacles (n, 6) and keep_clear_weights (3,):
    safety.Safety.kernel_obstacles() and kernel_weights(). The loops over particles are
    innermost and branch-free so that they vectorise.
    """
    swarm_cost_scratch(pose, plans, dt, ref, offset, coupling_terms, avoided, obstacles, keep_clear_weights, out,
                       np.empty((5, plans.shape[1])))


@njit(cache=True)
def swarm_cost_scratch(pose, plans, dt, ref, offset, coupling_terms, avoided, obstacles, keep_clear_weights, out,
                       scratch):
    """swarm_cost_into with the rollout's states (x, y, heading and its cosine and sine, each
    (P,)) in `scratch` (5, P): a team's kernel keeps one per robot, allocated once."""
    d, n_particles = plans.shape
    h = d // 2
    a, b, c = coupling_terms.quadratic, coupling_terms.linear, coupling_terms.constant
    x, y, th, cth, sth = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4]
    c0, s0 = math.cos(pose[2]), math.sin(pose[2])
    ex = ref[0, 0] + offset[0] - pose[0]
    ey = ref[0, 1] + offset[1] - pose[1]
    et = wrap_angle(ref[0, 2] - pose[2])
    j0 = c + (a[0] * ex - b[0, 0]) * ex + (a[1] * ey - b[0, 1]) * ey + (a[2] * et - b[0, 2]) * et
    for p in range(n_particles):
        x[p], y[p], th[p], cth[p], sth[p] = pose[0], pose[1], pose[2], c0, s0
        out[p] = j0
    ax, ay, at = a[0], a[1], a[2]  # locals: loads the vectoriser need not re-check for aliasing
    no_gradient = x[:0]  # an empty view (allocates nothing): keep_clear_into adds no gradient
    for k in range(h):
        rx, ry, rt = ref[k + 1, 0] + offset[0], ref[k + 1, 1] + offset[1], ref[k + 1, 2]
        bx, by, bt = b[k + 1, 0], b[k + 1, 1], b[k + 1, 2]
        v_k, w_k = plans[k], plans[h + k]
        for p in range(n_particles):
            xp, yp, tp, cp, sp = advance(x[p], y[p], th[p], cth[p], sth[p], v_k[p], w_k[p], dt)
            x[p], y[p], th[p], cth[p], sth[p] = xp, yp, tp, cp, sp
            ex, ey, et = rx - xp, ry - yp, wrap_angle(rt - tp)
            out[p] += (ax * ex - bx) * ex + (ay * ey - by) * ey + (at * et - bt) * et
        keep_clear_into(k + 1, x, y, avoided, obstacles, keep_clear_weights, out, no_gradient, no_gradient)


@njit(cache=True)
def keep_clear_of(nb_states, nb_shifts, sensed, sensed_nb, keep_clear_weights):
    """The predicted positions (n, N, 2) a robot keeps clear of: each neighbour's from its
    usable plan, and each sensed robot's constant-velocity track (n_s, N, 2) unless it is a
    neighbour with a usable plan (sensed_nb: its neighbour index, -1 for none). None (an
    empty array) while the cost keeps robots apart in no way (the separation's reach is 0)."""
    n_states = nb_states.shape[1]
    if keep_clear_weights[SEPARATION_REACH] <= 0.0:
        return np.zeros((0, n_states, 2))
    count = 0
    for i in range(nb_shifts.shape[0]):
        count += nb_shifts[i] >= 0
    for s in range(sensed.shape[0]):
        count += sensed_nb[s] < 0 or nb_shifts[sensed_nb[s]] < 0
    out = np.empty((count, n_states, 2))
    n = 0
    for i in range(nb_shifts.shape[0]):
        if nb_shifts[i] >= 0:
            out[n] = nb_states[i, :, :2]
            n += 1
    for s in range(sensed.shape[0]):
        if sensed_nb[s] < 0 or nb_shifts[sensed_nb[s]] < 0:
            out[n] = sensed[s]
            n += 1
    return out


def swarm_cost(pose, plans, dt, ref, offset, weights_p, weights_q, nb_states, nb_offsets, safety=None,
               others=None):
    """J_j (P,) of plans (P, D) against the neighbours' predicted states (n, N, 3); with a
    safety.Safety, keeping clear of the positions `others` (n, N, 2) and its obstacles."""
    plans_t = np.ascontiguousarray(np.asarray(plans, float).T)
    n_states = ref.shape[0]
    nb_states = np.asarray(nb_states, dtype=float).reshape(-1, n_states, 3)
    terms = coupling(ref, np.asarray(weights_p, float), np.asarray(weights_q, float), nb_states,
                     np.asarray(nb_offsets, float).reshape(-1, 2), np.ones(len(nb_states), np.bool_))
    out = np.empty(plans_t.shape[1])
    others = NO_OTHERS if others is None else np.ascontiguousarray(others, float).reshape(-1, n_states, 2)
    obstacles, keep_clear_weights = _kernel_safety(safety)
    swarm_cost_into(np.asarray(pose, float), plans_t, dt, ref, np.asarray(offset, float), terms, others,
                    obstacles, keep_clear_weights, out)
    return out


def _kernel_safety(safety) -> tuple[np.ndarray, np.ndarray]:
    if safety is None or not safety.active:  # the kernels skip every term; building the arrays costs 10 us
        return np.zeros((0, 6)), NO_KEEP_CLEAR
    return safety.kernel_obstacles(), safety.kernel_weights()


def costs_of_followed_plans(poses, plans, ref, offsets, neighbours, weights_p, weights_q, dt, safety=None,
                            tracks=None, track_owner=None) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's J_j (M,) when every robot follows its plan (M, D) from its pose (M, 3),
    against its neighbours' actual plans; and the predicted states (M, N, 3) of all. With a
    safety.Safety, J_j keeps clear of its neighbours' predicted positions, of the tracks
    (T, N, 2) whose track_owner (T,) is j (the robots it senses, at constant velocity),
    and of the obstacles."""
    m, d = len(plans), np.shape(plans)[1]
    n_states = d // 2 + 1
    nb_ptr = np.zeros(m + 1, np.int64)
    nb_ptr[1:] = np.cumsum([len(nb) for nb in neighbours])
    nb_index = np.array([i for nb in neighbours for i in nb], np.int64)
    states = np.empty((m, n_states, 3))
    costs = np.empty(m)
    obstacles, keep_clear_weights = _kernel_safety(safety)
    if tracks is None or len(tracks) == 0:
        tracks, track_owner = np.zeros((0, n_states, 2)), np.zeros(0, np.int64)
    _costs_of_followed_plans(np.asarray(poses, float), np.ascontiguousarray(plans, float), dt, np.asarray(ref, float),
                             np.array(offsets, float), nb_index, nb_ptr, np.asarray(weights_p, float),
                             np.asarray(weights_q, float), np.ascontiguousarray(tracks, float),
                             np.asarray(track_owner, np.int64), obstacles, keep_clear_weights, states, costs)
    return costs, states


@njit(cache=True)
def _costs_of_followed_plans(poses, plans, dt, ref, offsets, nb_index, nb_ptr, weights_p, weights_q, tracks,
                             track_owner, obstacles, keep_clear_weights, states, costs):
    m, d = plans.shape
    n_states = d // 2 + 1
    buf = np.empty((n_states, 3, 1))
    for j in range(m):
        rollout_swarm_into(poses[j], plans[j].copy().reshape(d, 1), dt, buf)
        states[j] = buf[:, :, 0]
    out = np.empty(1)
    for j in range(m):
        nb = nb_index[nb_ptr[j]:nb_ptr[j + 1]]
        coupling_terms = coupling(ref, weights_p, weights_q, states[nb], offsets[nb], np.ones(len(nb), np.bool_))
        own = np.flatnonzero(track_owner == j)  # every neighbour's plan is the one it follows; its own tracks
        avoided = keep_clear_of(states[nb], np.zeros(len(nb), np.int64), tracks[own], np.full(len(own), -1, np.int64),
                                keep_clear_weights)
        swarm_cost_into(poses[j], plans[j].copy().reshape(d, 1), dt, ref, offsets[j], coupling_terms, avoided,
                        obstacles, keep_clear_weights, out)
        costs[j] = out[0]


@njit(cache=True)
def plan_cost_grad(pose, plan, dt, ref, offset, coupling_terms, avoided, obstacles, keep_clear_weights, grad):
    """J_j of one plan (D,) and its exact gradient into grad (D,): the cost swarm_cost_into
    gives (eq. 8 through the neighbours' Coupling terms, the keep-clear hinges), by reverse
    mode through eq. 4. What a robot's gradient solver (a best response) minimises."""
    d = plan.shape[0]
    h = d // 2
    n = h + 1
    a, b, c = coupling_terms.quadratic, coupling_terms.linear, coupling_terms.constant
    xs, ys, ths = np.empty(n), np.empty(n), np.empty(n)
    cs, ss = np.empty(n), np.empty(n)
    x, y, th = pose[0], pose[1], pose[2]
    co, si = math.cos(th), math.sin(th)
    xs[0], ys[0], ths[0], cs[0], ss[0] = x, y, th, co, si
    for k in range(h):
        x, y, th, co, si = advance(x, y, th, co, si, plan[k], plan[h + k], dt)
        xs[k + 1], ys[k + 1], ths[k + 1], cs[k + 1], ss[k + 1] = x, y, th, co, si
    total = c
    gx, gy, gt = np.zeros(n), np.zeros(n), np.zeros(n)  # dJ/dx, dJ/dy, dJ/dtheta of each state
    for k in range(n):
        ex = ref[k, 0] + offset[0] - xs[k]
        ey = ref[k, 1] + offset[1] - ys[k]
        et = wrap_angle(ref[k, 2] - ths[k])
        total += (a[0] * ex - b[k, 0]) * ex + (a[1] * ey - b[k, 1]) * ey + (a[2] * et - b[k, 2]) * et
        gx[k] -= 2.0 * a[0] * ex - b[k, 0]  # de/dx = -1
        gy[k] -= 2.0 * a[1] * ey - b[k, 1]
        gt[k] -= 2.0 * a[2] * et - b[k, 2]
    acc = np.empty(1)  # the keep-clear pass adds into an array of positions' costs: one here
    acc[0] = total
    for k in range(1, n):
        keep_clear_into(k, xs[k:k + 1], ys[k:k + 1], avoided, obstacles, keep_clear_weights, acc, gx[k:k + 1],
                        gy[k:k + 1])
    total = acc[0]
    lx = ly = lt = 0.0
    for k in range(h, 0, -1):  # state k = f(state k-1, v_{k-1}, omega_{k-1})
        lx += gx[k]
        ly += gy[k]
        lt += gt[k]
        co, si = cs[k - 1], ss[k - 1]
        grad[k - 1] = dt * (lx * co + ly * si)
        grad[h + k - 1] = dt * lt
        lt += dt * plan[k - 1] * (ly * co - lx * si)
    return total
