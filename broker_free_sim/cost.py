"""The cost J_j of paper eq. 8, batched over a whole swarm.

  J_j = sum_k ||X~_j(k)||_P^2 + sum_{i in N_j} sum_k ||X~_j(k) - X~_i(k)||_Q^2,
  X~_j = [x_r + p_xj - x_j, y_r + p_yj - y_j, wrap(theta_r - theta_j)].

The neighbour terms depend on the particle only through X~_j, so they are expanded
once per generation into  sum_k sum_c (A_c e_c - B_kc) e_c + C  with A = P + n Q,
B = 2 Q sum_i e_i, C = sum_i sum_k Q e_i^2: three multiply-adds per predicted state.
"""

from __future__ import annotations

import numpy as np
from numba import njit

import math

from broker_free_sim.model import advance, rollout_swarm_into, wrap_angle


@njit(cache=True, inline="always")
def errors_into(states, ref, offset, out):
    """X~ (N, 3) of one robot's predicted states (N, 3) against the reference and its slot."""
    for k in range(states.shape[0]):
        out[k, 0] = ref[k, 0] + offset[0] - states[k, 0]
        out[k, 1] = ref[k, 1] + offset[1] - states[k, 1]
        out[k, 2] = wrap_angle(ref[k, 2] - states[k, 2])


@njit(cache=True)
def coupling(ref, weights_p, weights_q, nb_states, nb_offsets, nb_active):
    """The particle-independent part of eq. 8: (A (3,), B (N, 3), C)."""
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
    return a, b, c


@njit(cache=True)
def swarm_cost_into(pose, plans, dt, ref, offset, a, b, c, out):
    """J_j of every plan in plans (D, P) into out (P,): rollout and cost in one pass.

    The loop over particles is innermost and branch-free so that it vectorises.
    """
    d, n_particles = plans.shape
    h = d // 2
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
    for k in range(h):
        rx, ry, rt = ref[k + 1, 0] + offset[0], ref[k + 1, 1] + offset[1], ref[k + 1, 2]
        bx, by, bt = b[k + 1, 0], b[k + 1, 1], b[k + 1, 2]
        v_k, w_k = plans[k], plans[h + k]
        for p in range(n_particles):
            xp, yp, tp, cp, sp = advance(x[p], y[p], th[p], cth[p], sth[p], v_k[p], w_k[p], dt)
            x[p], y[p], th[p], cth[p], sth[p] = xp, yp, tp, cp, sp
            ex, ey, et = rx - xp, ry - yp, wrap_angle(rt - tp)
            out[p] += (ax * ex - bx) * ex + (ay * ey - by) * ey + (at * et - bt) * et


def swarm_cost(pose, plans, dt, ref, offset, weights_p, weights_q, nb_states, nb_offsets):
    """J_j (P,) of plans (P, D) against the neighbours' predicted states (n, N, 3)."""
    plans_t = np.ascontiguousarray(np.asarray(plans, float).T)
    n_states = ref.shape[0]
    nb_states = np.asarray(nb_states, dtype=float).reshape(-1, n_states, 3)
    a, b, c = coupling(ref, np.asarray(weights_p, float), np.asarray(weights_q, float), nb_states,
                       np.asarray(nb_offsets, float).reshape(-1, 2), np.ones(len(nb_states), np.bool_))
    out = np.empty(plans_t.shape[1])
    swarm_cost_into(np.asarray(pose, float), plans_t, dt, ref,
                    np.asarray(offset, float), a, b, c, out)
    return out


def robot_costs(poses, plans, ref, offsets, neighbours, weights_p, weights_q, dt) -> tuple[np.ndarray, np.ndarray]:
    """Each robot's J_j (M,) when every robot follows its plan (M, D) from its pose (M, 3),
    against its neighbours' actual plans; and the predicted states (M, N, 3) of all."""
    m, d = len(plans), np.shape(plans)[1]
    nb_ptr = np.zeros(m + 1, np.int64)
    nb_ptr[1:] = np.cumsum([len(nb) for nb in neighbours])
    nb_index = np.array([i for nb in neighbours for i in nb], np.int64)
    states = np.empty((m, d // 2 + 1, 3))
    costs = np.empty(m)
    _robot_costs(np.asarray(poses, float), np.ascontiguousarray(plans, float), dt, np.asarray(ref, float),
                 np.array(offsets, float), nb_index, nb_ptr, np.asarray(weights_p, float),
                 np.asarray(weights_q, float), states, costs)
    return costs, states


@njit(cache=True)
def _robot_costs(poses, plans, dt, ref, offsets, nb_index, nb_ptr, weights_p, weights_q, states, costs):
    m, d = plans.shape
    buf = np.empty((d // 2 + 1, 3, 1))
    for j in range(m):
        rollout_swarm_into(poses[j], plans[j].copy().reshape(d, 1), dt, buf)
        states[j] = buf[:, :, 0]
    out = np.empty(1)
    for j in range(m):
        nb = nb_index[nb_ptr[j]:nb_ptr[j + 1]]
        a, b, c = coupling(ref, weights_p, weights_q, states[nb], offsets[nb], np.ones(len(nb), np.bool_))
        swarm_cost_into(poses[j], plans[j].copy().reshape(d, 1), dt, ref, offsets[j], a, b, c, out)
        costs[j] = out[0]
