"""Unicycle kinematics (paper eq. 4) and its rollout over plans (eq. 7 layout).

A plan u has 2(N-1) entries: [v(1..N-1), omega(1..N-1)]. Its rollout from the current
pose X(1) gives the N predicted states X(1..N).

Swarms are stored dimension-major, plans (D, P) with the particles contiguous, so that
the compiled loops run over particles and vectorise. The heading's cosine and sine are
carried by the angle-addition formulas with a polynomial sin/cos of the increment
omega*dT, which is accurate to ~1e-16 for |omega dT| <= pi (the scenario checks it)
and, unlike libm calls, vectorises: the swarm's cost is ~4x faster than with math.cos/sin.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def wrap_angle(a):
    """Wrap an angle to (-pi, pi]."""
    return a - TWO_PI * math.ceil((a - math.pi) / TWO_PI)


@njit(cache=True)
def step(pose, v, omega, dt):
    """One step of eq. 4 from pose (3,): the plant's integrator."""
    out = np.empty(3)
    out[0] = pose[0] + dt * math.cos(pose[2]) * v
    out[1] = pose[1] + dt * math.sin(pose[2]) * v
    out[2] = pose[2] + dt * omega
    return out


@njit(cache=True, inline="always")
def sincos_increment(a):
    """(sin a, cos a) for |a| <= pi: Taylor polynomials to a^29 / a^28 in Horner form.

    Exact to ~1e-16 over that range (the scenario keeps |omega dT| <= pi) and branch-free,
    so the loop over particles that calls it vectorises. Coefficients: (-1)^k/(2k+1)!, (-1)^k/(2k)!.
    """
    a2 = a * a
    s = 1.1309962886447716e-31
    s = s * a2 + -9.183689863795546e-29
    s = s * a2 + 6.446950284384474e-26
    s = s * a2 + -3.868170170630684e-23
    s = s * a2 + 1.9572941063391263e-20
    s = s * a2 + -8.22063524662433e-18
    s = s * a2 + 2.8114572543455206e-15
    s = s * a2 + -7.647163731819816e-13
    s = s * a2 + 1.6059043836821613e-10
    s = s * a2 + -2.505210838544172e-08
    s = s * a2 + 2.7557319223985893e-06
    s = s * a2 + -0.0001984126984126984
    s = s * a2 + 0.008333333333333333
    s = s * a2 + -0.16666666666666666
    s = s * a2 + 1.0
    c = 3.279889237069838e-30
    c = c * a2 + -2.4795962632247976e-27
    c = c * a2 + 1.6117375710961184e-24
    c = c * a2 + -8.896791392450574e-22
    c = c * a2 + 4.110317623312165e-19
    c = c * a2 + -1.5619206968586225e-16
    c = c * a2 + 4.779477332387385e-14
    c = c * a2 + -1.1470745597729725e-11
    c = c * a2 + 2.08767569878681e-09
    c = c * a2 + -2.755731922398589e-07
    c = c * a2 + 2.48015873015873e-05
    c = c * a2 + -0.001388888888888889
    c = c * a2 + 0.041666666666666664
    c = c * a2 + -0.5
    c = c * a2 + 1.0
    return a * s, c


@njit(cache=True, inline="always")
def advance(x, y, th, cth, sth, v, omega, dt):
    """eq. 4 for one step, carrying (cos, sin) of the heading by angle addition."""
    inc = dt * omega
    s, c = sincos_increment(inc)
    return (x + cth * (dt * v), y + sth * (dt * v), th + inc,
            cth * c - sth * s, sth * c + cth * s)


@njit(cache=True)
def rollout_swarm_into(pose, plans, dt, out):
    """States of every plan in plans (D, P) from one pose into out (N, 3, P)."""
    d, n_particles = plans.shape
    h = d // 2
    c0, s0 = math.cos(pose[2]), math.sin(pose[2])
    for p in range(n_particles):
        x, y, th, cth, sth = pose[0], pose[1], pose[2], c0, s0
        out[0, 0, p], out[0, 1, p], out[0, 2, p] = x, y, th
        for k in range(h):
            x, y, th, cth, sth = advance(x, y, th, cth, sth, plans[k, p], plans[h + k, p], dt)
            out[k + 1, 0, p], out[k + 1, 1, p], out[k + 1, 2, p] = x, y, th


def rollout(pose, plans, dt) -> np.ndarray:
    """States (P, N, 3) of plans (P, 2(N-1)), or (N, 3) of a single plan (2(N-1),)."""
    plans = np.asarray(plans, dtype=float)
    single = plans.ndim == 1
    p = np.ascontiguousarray(np.atleast_2d(plans).T)
    out = np.empty((p.shape[0] // 2 + 1, 3, p.shape[1]))
    rollout_swarm_into(np.asarray(pose, float), p, dt, out)
    states = out.transpose(2, 0, 1)
    return states[0] if single else states


def shift_plan(plan: np.ndarray, steps: int = 1) -> np.ndarray:
    """Warm start: drop the first `steps` inputs of each channel and repeat the last one."""
    out = np.empty(plan.shape[0])
    shift_plan_into(np.asarray(plan, float), steps, out)
    return out


@njit(cache=True)
def shift_plan_into(plan, steps, out):
    """shift_plan into out (D,): compiled, for the kernels that seed a team's swarms."""
    h = plan.shape[0] // 2
    n = min(steps, h - 1)
    for c in range(2):
        for k in range(h):
            out[c * h + k] = plan[c * h + min(k + n, h - 1)]
