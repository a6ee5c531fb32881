"""The cost J_j of paper eq. 8, batched over a whole swarm, and the keep-clear terms.

  J_j = sum_k ||X~_j(k)||_P^2 + sum_{i in N_j} sum_k ||X~_j(k) - X~_i(k)||_Q^2 + avoidance,
  X~_j = [x_r + p_xj - x_j, y_r + p_yj - y_j, wrap(theta_r - theta_j)].

The neighbour terms depend on the particle only through X~_j, so they are expanded
once per generation into  sum_k sum_c (A_c e_c - B_kc) e_c + C  with A = P + n Q,
B = 2 Q sum_i e_i, C = sum_i sum_k Q e_i^2: three multiply-adds per predicted state.

Avoidance (broker_free_sim/safety.py, zero without bodies and obstacles): squared hinges
on the distance of each predicted position k = 1..N-1 from the other robots' predicted
positions (`others`) and from the obstacles' segments, in the same pass.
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
    a = np.empty(3)
    b = np.zeros((n_states, 3))
    c = 0.0
    e = np.empty((n_states, 3))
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


NO_OTHERS = np.zeros((0, 1, 2))
NO_KEEP = np.zeros(3)  # safety.Safety.kernel_weights of a run without avoidance


@njit(cache=True, inline="always")
def hinge2(dx, dy, reach):
    """max(0, reach - |(dx, dy)|)^2: the squared hinge of keeping `reach` away."""
    h = max(0.0, reach - math.sqrt(dx * dx + dy * dy))
    return h * h


@njit(cache=True, inline="always")
def segment_offset(px, py, obstacle):
    """(dx, dy) from an obstacle's segment (a kernel row: ax, ay, ex, ey, 1/|e|^2, reach) to a point."""
    dx, dy = px - obstacle[0], py - obstacle[1]
    t = min(max((dx * obstacle[2] + dy * obstacle[3]) * obstacle[4], 0.0), 1.0)
    return dx - t * obstacle[2], dy - t * obstacle[3]


@njit(cache=True)
def swarm_cost_into(pose, plans, dt, ref, offset, terms, others, obstacles, keep, out):
    """J_j of every plan in plans (D, P) into out (P,): rollout and cost in one pass.

    terms: the Coupling of the neighbours; others (n, N, 2): the predicted positions of the robots to keep clear of; obstacles
    (n, 6) and keep (3,): safety.Safety.kernel_obstacles() and kernel_weights(). The loops
    over particles are innermost and branch-free so that they vectorise.
    """
    d, n_particles = plans.shape
    h = d // 2
    a, b, c = terms.quadratic, terms.linear, terms.constant
    x = np.full(n_particles, pose[0])
    y = np.full(n_particles, pose[1])
    th = np.full(n_particles, pose[2])
    cth = np.full(n_particles, math.cos(pose[2]))
    sth = np.full(n_particles, math.sin(pose[2]))
    ex = ref[0, 0] + offset[0] - pose[0]
    ey = ref[0, 1] + offset[1] - pose[1]
    et = wrap_angle(ref[0, 2] - pose[2])
    j0 = c + (a[0] * ex - b[0, 0]) * ex + (a[1] * ey - b[0, 1]) * ey + (a[2] * et - b[0, 2]) * et
    for p in range(n_particles):
        out[p] = j0
    ax, ay, at = a[0], a[1], a[2]  # locals: loads the vectoriser need not re-check for aliasing
    reach, w_sep, w_clr = keep[0], keep[1], keep[2]
    n_others = others.shape[0] if reach > 0.0 else 0
    n_obstacles = obstacles.shape[0] if w_clr > 0.0 else 0
    for k in range(h):
        rx, ry, rt = ref[k + 1, 0] + offset[0], ref[k + 1, 1] + offset[1], ref[k + 1, 2]
        bx, by, bt = b[k + 1, 0], b[k + 1, 1], b[k + 1, 2]
        v_k, w_k = plans[k], plans[h + k]
        for p in range(n_particles):
            xp, yp, tp, cp, sp = advance(x[p], y[p], th[p], cth[p], sth[p], v_k[p], w_k[p], dt)
            x[p], y[p], th[p], cth[p], sth[p] = xp, yp, tp, cp, sp
            ex, ey, et = rx - xp, ry - yp, wrap_angle(rt - tp)
            out[p] += (ax * ex - bx) * ex + (ay * ey - by) * ey + (at * et - bt) * et
        for o in range(n_others):
            ox, oy = others[o, k + 1, 0], others[o, k + 1, 1]
            for p in range(n_particles):
                out[p] += w_sep * hinge2(x[p] - ox, y[p] - oy, reach)
        for q in range(n_obstacles):
            obstacle = obstacles[q]
            for p in range(n_particles):
                dx, dy = segment_offset(x[p], y[p], obstacle)
                out[p] += w_clr * hinge2(dx, dy, obstacle[5])


@njit(cache=True)
def keep_clear_of(nb_states, nb_shifts, sensed, sensed_nb, keep):
    """The predicted positions (n, N, 2) a robot keeps clear of: each neighbour's from its
    usable plan, and each sensed robot's constant-velocity track (n_s, N, 2) unless it is a
    neighbour with a usable plan (sensed_nb: its neighbour index, -1 for none). None (an
    empty array) while the cost keeps robots apart in no way (keep[0], the separation's
    reach, is 0)."""
    n_states = nb_states.shape[1]
    if keep[0] <= 0.0:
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
    obstacles, keep = _kernel_safety(safety)
    swarm_cost_into(np.asarray(pose, float), plans_t, dt, ref, np.asarray(offset, float), terms, others,
                    obstacles, keep, out)
    return out


def _kernel_safety(safety) -> tuple[np.ndarray, np.ndarray]:
    if safety is None or not safety.active:  # the kernels skip every term; building the arrays costs 10 us
        return np.zeros((0, 6)), NO_KEEP
    return safety.kernel_obstacles(), safety.kernel_weights()


def robot_costs(poses, plans, ref, offsets, neighbours, weights_p, weights_q, dt, safety=None, tracks=None,
                track_owner=None) -> tuple[np.ndarray, np.ndarray]:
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
    obstacles, keep = _kernel_safety(safety)
    if tracks is None or len(tracks) == 0:
        tracks, track_owner = np.zeros((0, n_states, 2)), np.zeros(0, np.int64)
    _robot_costs(np.asarray(poses, float), np.ascontiguousarray(plans, float), dt, np.asarray(ref, float),
                 np.array(offsets, float), nb_index, nb_ptr, np.asarray(weights_p, float),
                 np.asarray(weights_q, float), np.ascontiguousarray(tracks, float),
                 np.asarray(track_owner, np.int64), obstacles, keep, states, costs)
    return costs, states


@njit(cache=True)
def _robot_costs(poses, plans, dt, ref, offsets, nb_index, nb_ptr, weights_p, weights_q, tracks, track_owner,
                 obstacles, keep, states, costs):
    m, d = plans.shape
    n_states = d // 2 + 1
    buf = np.empty((n_states, 3, 1))
    for j in range(m):
        rollout_swarm_into(poses[j], plans[j].copy().reshape(d, 1), dt, buf)
        states[j] = buf[:, :, 0]
    out = np.empty(1)
    for j in range(m):
        nb = nb_index[nb_ptr[j]:nb_ptr[j + 1]]
        terms = coupling(ref, weights_p, weights_q, states[nb], offsets[nb], np.ones(len(nb), np.bool_))
        own = np.flatnonzero(track_owner == j)  # every neighbour's plan is the one it follows; its own tracks
        others = keep_clear_of(states[nb], np.zeros(len(nb), np.int64), tracks[own], np.full(len(own), -1, np.int64),
                               keep)
        swarm_cost_into(poses[j], plans[j].copy().reshape(d, 1), dt, ref, offsets[j], terms, others, obstacles,
                        keep, out)
        costs[j] = out[0]


@njit(cache=True)
def plan_cost_grad(pose, plan, dt, ref, offset, terms, others, obstacles, keep, grad):
    """J_j of one plan (D,) and its exact gradient into grad (D,): the cost swarm_cost_into
    gives (eq. 8 through the neighbours' Coupling terms, the keep-clear hinges), by reverse
    mode through eq. 4. What a robot's gradient solver (a best response) minimises."""
    d = plan.shape[0]
    h = d // 2
    n = h + 1
    a, b, c = terms.quadratic, terms.linear, terms.constant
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
    reach, w_sep, w_clr = keep[0], keep[1], keep[2]
    n_others = others.shape[0] if reach > 0.0 else 0
    n_obstacles = obstacles.shape[0] if w_clr > 0.0 else 0
    for k in range(1, n):
        for o in range(n_others):
            dx, dy = xs[k] - others[o, k, 0], ys[k] - others[o, k, 1]
            total += w_sep * hinge2(dx, dy, reach)
            fx, fy = hinge2_grad(dx, dy, reach, w_sep)
            gx[k] += fx
            gy[k] += fy
        for q in range(n_obstacles):
            dx, dy = segment_offset(xs[k], ys[k], obstacles[q])
            total += w_clr * hinge2(dx, dy, obstacles[q, 5])
            fx, fy = hinge2_grad(dx, dy, obstacles[q, 5], w_clr)
            gx[k] += fx
            gy[k] += fy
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


@njit(cache=True, inline="always")
def hinge2_grad(dx, dy, reach, w):
    """d/d(dx, dy) of w max(0, reach - |(dx, dy)|)^2 (zero where the hinge is off or |.| = 0)."""
    d = math.sqrt(dx * dx + dy * dy)
    h = reach - d
    if h <= 0.0 or d == 0.0:
        return 0.0, 0.0
    f = -2.0 * w * h / d
    return f * dx, f * dy
