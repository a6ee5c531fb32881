"""The joint problem of one control step: every robot's plan at once, its cost and gradient.

The distributed CPSO (agents/cpso.py) lets each robot j minimise its own cost J_j
(paper eq. 8, with the keep-clear terms of broker_free_sim/safety.py) against its
neighbours' plans. To judge it, and to solve it centrally, the same step is posed as one
problem over all M plans, each u_j of D = 2(N-1) inputs [v(1..N-1), omega(1..N-1)]
(eq. 7), rolled out by the unicycle model (eq. 4):

  team cost   S   = sum_j J_j                      (each coupling pair counted twice)
  potential   Phi = sum_j own_j + sum_{edges {i,j}} pair_ij   (each pair once)

own_j is j's tracking term, its clearance from the obstacles and its separation from the
robots it senses but does not share plans with (their constant-velocity tracks); pair_ij
is the coupling ||e_j - e_i||_Q^2 and the separation of two neighbours. Phi is the game's
exact potential when the graph is symmetric (J_j = Phi + terms without u_j), so its local
minima are Nash equilibria; S is what the team pays.

The kernels are compiled (numba) and batched over particles: arrays (M, N, c, P) with P
joint plans (P = 1 for one plan with its gradient). `_error_cost` is the weighted sum of
errors, `_keep_clear_cost` the hinges, both for S and Phi through (own weights, pairs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from agents import cpso
from broker_free_sim import cost
from broker_free_sim.cost import CLEARANCE_WEIGHT, SEPARATION_REACH, SEPARATION_WEIGHT, clearance, separation
from broker_free_sim.model import advance, wrap_angle
from broker_free_sim.safety import Safety, sensing_tracks


@dataclass(frozen=True, eq=False)
class JointProblem:
    """One control step of the whole team: poses, reference over the horizon, weights, bounds,
    and what the robots keep clear of.

    ref[k] is the reference pose at t + k dT, k = 0..N-1 (as agents/controller.py builds it);
    neighbours[j] are the robots in N_j of eq. 8. tracks (T, N, 2): the constant-velocity
    positions of sensed robots that are no neighbour of track_owner (T,).
    """

    poses: np.ndarray  # (M, 3) true poses X_j(1)
    ref: np.ndarray  # (N, 3)
    offsets: np.ndarray  # (M, 2) formation slots p_j
    neighbours: tuple[tuple[int, ...], ...]
    P: np.ndarray  # (3,) diagonal of P
    Q: np.ndarray  # (3,) diagonal of Q
    dt: float  # prediction step dT
    v_max: float
    omega_max: float
    safety: Safety = field(default_factory=Safety)
    tracks: np.ndarray | None = None
    track_owner: np.ndarray | None = None
    # derived in __post_init__
    lo: np.ndarray = field(init=False, repr=False)  # (M*D,) lower bounds of the flat joint plan
    hi: np.ndarray = field(init=False, repr=False)
    obstacles: np.ndarray = field(init=False, repr=False)  # safety.kernel_obstacles()
    keep_clear_weights: np.ndarray = field(init=False, repr=False)  # safety.kernel_weights()
    _terms: dict = field(init=False, repr=False)

    def __post_init__(self):
        # Writable contiguous float64 copies: numba compiles read-only arrays as another type.
        for name, shape in (("poses", (-1, 3)), ("ref", (-1, 3)), ("offsets", (-1, 2)), ("P", (3,)), ("Q", (3,))):
            object.__setattr__(self, name, np.array(getattr(self, name), dtype=float).reshape(shape))
        m, n = self.poses.shape[0], self.ref.shape[0]
        if self.offsets.shape[0] != m or len(self.neighbours) != m or n < 2:
            raise ValueError("poses, offsets and neighbours need one row per robot, ref at least 2 states")
        nbs = tuple(tuple(int(i) for i in nb) for nb in self.neighbours)
        object.__setattr__(self, "neighbours", nbs)
        object.__setattr__(self, "dt", float(self.dt))
        lo, hi = cpso.bounds(n, self.v_max, self.omega_max)
        object.__setattr__(self, "lo", np.tile(lo, m))
        object.__setattr__(self, "hi", np.tile(hi, m))
        tracks = np.zeros((0, n, 2)) if self.tracks is None else np.array(self.tracks, float).reshape(-1, n, 2)
        owner = np.zeros(0, np.int64) if self.track_owner is None else np.array(self.track_owner, np.int64)
        object.__setattr__(self, "tracks", tracks)
        object.__setattr__(self, "track_owner", owner)
        object.__setattr__(self, "obstacles", self.safety.kernel_obstacles())
        object.__setattr__(self, "keep_clear_weights", self.safety.kernel_weights())
        directed = [(j, i) for j in range(m) for i in nbs[j]]
        undirected = sorted({(min(a, b), max(a, b)) for a, b in directed})
        ones = np.ones(m)
        object.__setattr__(self, "_terms", {
            False: (ones, _pairs(directed)),  # S: every directed pair (j, i), i in N_j
            True: (ones, _pairs(undirected)),  # Phi: each edge once
        })

    @classmethod
    def from_scenario(cls, scenario, tick: int, poses, speeds=None) -> "JointProblem":
        """The problem of control step `tick` from the robots' poses (and speeds, for the
        robots they sense), exactly as agents/controller.py builds it."""
        mpc = scenario.mpc
        ref = scenario.reference.poses(tick * scenario.dt + np.arange(mpc.horizon) * mpc.prediction_dt)
        tracks, owner = sensing_tracks(poses, speeds, scenario.neighbours, scenario.safety, mpc.horizon,
                                       mpc.prediction_dt)
        return cls(poses=poses, ref=ref, offsets=scenario.offsets, neighbours=scenario.neighbours,
                   P=mpc.P, Q=mpc.Q, dt=mpc.prediction_dt, v_max=mpc.v_max, omega_max=mpc.omega_max,
                   safety=scenario.safety, tracks=tracks, track_owner=owner)

    @property
    def robots(self) -> int:
        return self.poses.shape[0]

    @property
    def horizon(self) -> int:
        """N, predicted states per robot (the first is the current pose)."""
        return self.ref.shape[0]

    @property
    def plan_size(self) -> int:
        """D = 2(N-1) inputs per robot (eq. 7)."""
        return 2 * (self.ref.shape[0] - 1)

    def terms(self, potential: bool):
        """(own weights (M,), pairs (E, 2) int64) of S (potential=False) or Phi (True)."""
        return self._terms[bool(potential)]

    def check_bounds(self, plans) -> np.ndarray:
        """plans as (M, D), or ValueError if any input is outside the bounds (beyond rounding)."""
        x = np.asarray(plans, float).reshape(self.robots, self.plan_size)
        slack = 1e-12 * np.maximum(1.0, self.hi)
        if np.any(x.ravel() < self.lo - slack) or np.any(x.ravel() > self.hi + slack):
            raise ValueError("plans outside the bounds |v| <= v_max, |omega| <= omega_max")
        return x

    def clip(self, x) -> np.ndarray:
        """A joint plan (any shape of M*D entries) clipped to the bounds, flat (M*D,)."""
        return np.clip(np.asarray(x, float).ravel(), self.lo, self.hi)

    def kernel_args(self, potential: bool) -> tuple:
        """What the compiled cost kernels take after the plans: the problem's data and the
        own weights and pairs of S or Phi."""
        own_w, pairs = self.terms(potential)
        return (self.poses, self.dt, self.ref, self.offsets, own_w, pairs, self.P, self.Q, self.tracks,
                self.track_owner, self.obstacles, self.keep_clear_weights)


def _pairs(pairs) -> np.ndarray:
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


# --------------------------------------------------------------------------- compiled kernels


@njit(cache=True)
def _error_cost(err, own_w, pairs, wp, wq, out, grad):
    """out[p] += sum_j own_w[j] ||e_j||_P^2 + sum_pairs ||e_a - e_b||_Q^2 for each joint
    plan p of err (M, N, 3, P); with a grad of err's shape (not an empty one), its gradient
    w.r.t. err is added into it."""
    m, n, _, n_p = err.shape
    with_grad = grad.size > 0
    for j in range(m):
        w = own_w[j]
        if w == 0.0:
            continue
        for k in range(n):
            for c in range(3):
                wc = w * wp[c]
                for p in range(n_p):
                    e = err[j, k, c, p]
                    out[p] += wc * e * e
                if with_grad:
                    for p in range(n_p):
                        grad[j, k, c, p] += 2.0 * wc * err[j, k, c, p]
    for q in range(pairs.shape[0]):
        a, b = pairs[q, 0], pairs[q, 1]
        for k in range(n):
            for c in range(3):
                wc = wq[c]
                for p in range(n_p):
                    dlt = err[a, k, c, p] - err[b, k, c, p]
                    out[p] += wc * dlt * dlt
                if with_grad:
                    for p in range(n_p):
                        dlt = err[a, k, c, p] - err[b, k, c, p]
                        grad[a, k, c, p] += 2.0 * wc * dlt
                        grad[b, k, c, p] -= 2.0 * wc * dlt


@njit(cache=True)
def _keep_clear_cost(pos, own_w, pairs, tracks, track_owner, obstacles, keep_clear_weights, out, grad):
    """out[p] += the keep-clear terms (broker_free_sim/cost.py separation, clearance) of each
    joint plan p of pos (M, N, 2, P), the predicted positions, over states k = 1..N-1:
    separation of every pair (both robots' plans) and of each robot from its tracks,
    clearance of each robot from every obstacle; the own terms weighted by own_w. With a
    grad of pos's shape, its gradient w.r.t. pos is added. A single robot's pass
    (cost.keep_clear_into) would sum the same terms in another order: pairs first here."""
    reach = keep_clear_weights[SEPARATION_REACH]
    w_sep, w_clr = keep_clear_weights[SEPARATION_WEIGHT], keep_clear_weights[CLEARANCE_WEIGHT]
    if reach <= 0.0 and w_clr <= 0.0:  # no term keeps anything clear
        return
    m, n, _, n_p = pos.shape
    with_grad = grad.size > 0
    if reach > 0.0:
        for q in range(pairs.shape[0]):
            a, b = pairs[q, 0], pairs[q, 1]
            for k in range(1, n):
                for p in range(n_p):
                    dx, dy = pos[a, k, 0, p] - pos[b, k, 0, p], pos[a, k, 1, p] - pos[b, k, 1, p]
                    value, gx, gy = separation(dx, dy, reach, w_sep)
                    out[p] += value
                    if with_grad:
                        grad[a, k, 0, p] += gx
                        grad[a, k, 1, p] += gy
                        grad[b, k, 0, p] -= gx
                        grad[b, k, 1, p] -= gy
        for t in range(tracks.shape[0]):
            j = track_owner[t]
            w = own_w[j] * w_sep
            if w == 0.0:
                continue
            for k in range(1, n):
                for p in range(n_p):
                    dx, dy = pos[j, k, 0, p] - tracks[t, k, 0], pos[j, k, 1, p] - tracks[t, k, 1]
                    value, gx, gy = separation(dx, dy, reach, w)
                    out[p] += value
                    if with_grad:
                        grad[j, k, 0, p] += gx
                        grad[j, k, 1, p] += gy
    if w_clr > 0.0:
        for j in range(m):
            w = own_w[j] * w_clr
            if w == 0.0:
                continue
            for o in range(obstacles.shape[0]):
                obstacle = obstacles[o]
                for k in range(1, n):
                    for p in range(n_p):
                        value, gx, gy = clearance(pos[j, k, 0, p], pos[j, k, 1, p], obstacle, w)
                        out[p] += value
                        if with_grad:
                            grad[j, k, 0, p] += gx
                            grad[j, k, 1, p] += gy


@njit(cache=True)
def _rollout_errors(poses, xs, dt, ref, offsets, err, pos, cs):
    """Roll out (eq. 4) every robot's plan of each joint plan p of xs (M*D, P), dimension-
    major: errors e_j(k) into err (M, N, 3, P), positions into pos (M, N, 2, P), the
    heading's (cos, sin) into cs (M, N, 2, P), carried as in broker_free_sim.model."""
    md, n_p = xs.shape
    m = poses.shape[0]
    d = md // m
    h = d // 2
    x = np.empty(n_p)
    y = np.empty(n_p)
    th = np.empty(n_p)
    ct = np.empty(n_p)
    st = np.empty(n_p)
    for j in range(m):
        c0, s0 = math.cos(poses[j, 2]), math.sin(poses[j, 2])
        for p in range(n_p):
            x[p], y[p], th[p], ct[p], st[p] = poses[j, 0], poses[j, 1], poses[j, 2], c0, s0
        for k in range(h + 1):
            if k > 0:
                vr, wr = xs[j * d + k - 1], xs[j * d + h + k - 1]
                for p in range(n_p):
                    x[p], y[p], th[p], ct[p], st[p] = advance(x[p], y[p], th[p], ct[p], st[p], vr[p], wr[p], dt)
            rx, ry, rt = ref[k, 0] + offsets[j, 0], ref[k, 1] + offsets[j, 1], ref[k, 2]
            for p in range(n_p):
                err[j, k, 0, p] = rx - x[p]
                err[j, k, 1, p] = ry - y[p]
                err[j, k, 2, p] = wrap_angle(rt - th[p])
                pos[j, k, 0, p] = x[p]
                pos[j, k, 1, p] = y[p]
                cs[j, k, 0, p] = ct[p]
                cs[j, k, 1, p] = st[p]


@njit(cache=True)
def _joint_costs(xs, poses, dt, ref, offsets, own_w, pairs, wp, wq, tracks, track_owner, obstacles, keep_clear_weights,
                 out):
    """The cost of every joint plan of xs (M*D, P) into out (P,): M single-robot rollouts each."""
    md, n_p = xs.shape
    m = poses.shape[0]
    n = md // m // 2 + 1
    err = np.empty((m, n, 3, n_p))
    pos = np.empty((m, n, 2, n_p))
    cs = np.empty((m, n, 2, n_p))
    _rollout_errors(poses, xs, dt, ref, offsets, err, pos, cs)
    out[:] = 0.0
    none = np.zeros((0, 0, 0, 0))  # no gradient
    _error_cost(err, own_w, pairs, wp, wq, out, none)
    _keep_clear_cost(pos, own_w, pairs, tracks, track_owner, obstacles, keep_clear_weights, out, none)


@njit(cache=True)
def _cost_grad(plans, poses, dt, ref, offsets, own_w, pairs, wp, wq, tracks, track_owner, obstacles, keep_clear_weights,
               grad):
    """Cost of the joint plan (M, D) and its exact gradient, into grad.

    Reverse mode through eq. 4: the adjoints of x and y are the sums of the later
    states' cost gradients (de/dx = de/dy = de/dtheta = -1 for the errors; the hinges'
    own for the positions); theta's picks up dT v (-lx sin + ly cos) at each step.
    """
    m, d = plans.shape
    h = d // 2
    n = h + 1
    err = np.empty((m, n, 3, 1))
    pos = np.empty((m, n, 2, 1))
    cs = np.empty((m, n, 2, 1))
    _rollout_errors(poses, plans.copy().reshape(m * d, 1), dt, ref, offsets, err, pos, cs)
    total = np.zeros(1)
    g = np.zeros((m, n, 3, 1))
    gp = np.zeros((m, n, 2, 1))
    _error_cost(err, own_w, pairs, wp, wq, total, g)
    _keep_clear_cost(pos, own_w, pairs, tracks, track_owner, obstacles, keep_clear_weights, total, gp)
    grad[:] = 0.0
    for j in range(m):
        lx = 0.0
        ly = 0.0
        lt = 0.0
        for k in range(h, 0, -1):  # state k = f(state k-1, v_{k-1}, omega_{k-1})
            lx += gp[j, k, 0, 0] - g[j, k, 0, 0]
            ly += gp[j, k, 1, 0] - g[j, k, 1, 0]
            lt -= g[j, k, 2, 0]
            c, s = cs[j, k - 1, 0, 0], cs[j, k - 1, 1, 0]
            grad[j, k - 1] = dt * (lx * c + ly * s)
            grad[j, h + k - 1] = dt * lt
            lt += dt * plans[j, k - 1] * (ly * c - lx * s)
    return total[0]


# --------------------------------------------------------------------------- costs


def as_plans(problem: JointProblem, x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, float).reshape(problem.robots, problem.plan_size))


def robot_costs(problem: JointProblem, plans) -> np.ndarray:
    """J_j of eq. 8 for every robot (M,), plans (M, D): each robot against its neighbours' plans."""
    return robot_costs_and_states(problem, plans)[0]


def robot_costs_and_states(problem: JointProblem, plans) -> tuple[np.ndarray, np.ndarray]:
    """J_j (M,) and every robot's predicted states (M, N, 3)."""
    pr = problem
    return cost.costs_of_followed_plans(pr.poses, as_plans(pr, plans), pr.ref, pr.offsets, pr.neighbours, pr.P, pr.Q,
                                        pr.dt, pr.safety, pr.tracks, pr.track_owner)


def team_cost_and_grad(problem: JointProblem, x, potential: bool = False) -> tuple[float, np.ndarray]:
    """S = sum_j J_j (or the potential Phi) of the flat joint plan x (M*D,) and its exact gradient (M*D,)."""
    plans = as_plans(problem, x)
    grad = np.empty_like(plans)
    return _cost_grad(plans, *problem.kernel_args(potential), grad), grad.ravel()


def team_cost(problem: JointProblem, x, potential: bool = False) -> float:
    """S (or Phi) of a joint plan, without the gradient."""
    out = np.empty(1)
    _joint_costs(np.ascontiguousarray(as_plans(problem, x).reshape(-1, 1)), *problem.kernel_args(potential), out)
    return float(out[0])


def joint_swarm_costs(problem: JointProblem, xs, potential: bool = False) -> np.ndarray:
    """S (or Phi) of a whole swarm of joint plans xs (M*D, P), dimension-major: one batched call,
    M single-robot rollouts per particle."""
    xs = np.ascontiguousarray(xs, dtype=float)
    out = np.empty(xs.shape[1])
    _joint_costs(xs, *problem.kernel_args(potential), out)
    return out


def projected_gradient_norm(problem: JointProblem, x, g) -> float:
    """max_i |x_i - clip(x_i - g_i)|: zero exactly at a KKT point of the box-constrained problem."""
    x = np.asarray(x, float).ravel()
    return float(np.max(np.abs(x - np.clip(x - np.asarray(g).ravel(), problem.lo, problem.hi))))
