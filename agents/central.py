"""Centralised baselines for the formation MPC: the joint problem solved by one solver.

The distributed CPSO (agents/cpso.py) lets each robot j minimise its own cost J_j
(paper eq. 8) against its neighbours' plans. To judge it, this module poses the
same step as one joint problem over all M plans, each u_j of D = 2(N-1) inputs
[v(1..N-1), omega(1..N-1)] (eq. 7), rolled out by the unicycle model (eq. 4):

  team cost   S   = sum_j J_j                      (each coupling pair counted twice)
  potential   Phi = sum_j sum_k ||e_j||_P^2 + sum_{edges {i,j}} sum_k ||e_j - e_i||_Q^2

Phi is the game's exact potential when the graph is symmetric (J_j = Phi + terms
without u_j), so its local minima are Nash equilibria; S is what the team pays.

Solvers: `minimise_joint` (multi-start L-BFGS-B with the exact reverse-mode gradient),
`best_response` (robot j alone, others fixed), `central_pso_step` (one PSO over the
joint plan with CPSO's rollout budget). Gaps: `optimality_gap`, `nash_gap`.

`CentralController` runs either solver as the team's controller (launch.py --controller),
`GapMeter` measures a team's gaps online (--gap-every). Hot paths are compiled (numba).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numba import njit

from agents import cpso
from broker_free_sim import cost
from broker_free_sim.model import advance, shift_plan, wrap_angle

# --------------------------------------------------------------------------- problem


@dataclass(frozen=True, eq=False)
class JointProblem:
    """One control step of the whole team: poses, reference over the horizon, weights, bounds.

    ref[k] is the reference pose at t + k dT, k = 0..N-1 (as agents/agent.py builds it);
    neighbours[j] are the robots in N_j of eq. 8.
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
    # derived in __post_init__
    lo: np.ndarray = field(init=False, repr=False)  # (M*D,) lower bounds of the flat joint plan
    hi: np.ndarray = field(init=False, repr=False)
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
        directed = [(j, i) for j in range(m) for i in nbs[j]]
        undirected = sorted({(min(a, b), max(a, b)) for a, b in directed})
        ones = np.ones(m)
        object.__setattr__(self, "_terms", {
            False: (ones, _pairs(directed)),  # S: every directed pair (j, i), i in N_j
            True: (ones, _pairs(undirected)),  # Phi: each edge once
        })

    @classmethod
    def from_scenario(cls, scenario, tick: int, poses) -> "JointProblem":
        """The problem of control step `tick` from the robots' poses, exactly as agents/agent.py builds it."""
        mpc = scenario.mpc
        ref = scenario.reference.poses(tick * scenario.dt + np.arange(mpc.horizon) * mpc.prediction_dt)
        return cls(poses=poses, ref=ref, offsets=scenario.offsets, neighbours=scenario.neighbours,
                   P=mpc.P, Q=mpc.Q, dt=mpc.prediction_dt, v_max=mpc.v_max, omega_max=mpc.omega_max)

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


def _pairs(pairs) -> np.ndarray:
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


# --------------------------------------------------------------------------- compiled kernels


@njit(cache=True)
def _forward(poses, plans, dt, ref, offsets, err, cs):
    """Rollout (eq. 4) of every robot's plan (M, D): errors e_j(k) into err (M, N, 3) and
    the heading's (cos, sin) at each state into cs (M, N, 2), carried as in broker_free_sim.model."""
    m, d = plans.shape
    h = d // 2
    for j in range(m):
        x, y, th = poses[j, 0], poses[j, 1], poses[j, 2]
        c, s = math.cos(th), math.sin(th)
        for k in range(h + 1):
            if k > 0:
                x, y, th, c, s = advance(x, y, th, c, s, plans[j, k - 1], plans[j, h + k - 1], dt)
            err[j, k, 0] = ref[k, 0] + offsets[j, 0] - x
            err[j, k, 1] = ref[k, 1] + offsets[j, 1] - y
            err[j, k, 2] = wrap_angle(ref[k, 2] - th)
            cs[j, k, 0] = c
            cs[j, k, 1] = s


@njit(cache=True)
def _quadratic(err, own_w, pairs, wp, wq, g):
    """sum_j own_w[j] ||e_j||_P^2 + sum_pairs ||e_a - e_b||_Q^2, and its gradient w.r.t. e into g."""
    m, n, _ = err.shape
    total = 0.0
    g[:] = 0.0
    for j in range(m):
        w = own_w[j]
        if w == 0.0:
            continue
        for k in range(n):
            for c in range(3):
                e = err[j, k, c]
                total += w * wp[c] * e * e
                g[j, k, c] += 2.0 * w * wp[c] * e
    for q in range(pairs.shape[0]):
        a, b = pairs[q, 0], pairs[q, 1]
        for k in range(n):
            for c in range(3):
                dlt = err[a, k, c] - err[b, k, c]
                total += wq[c] * dlt * dlt
                g[a, k, c] += 2.0 * wq[c] * dlt
                g[b, k, c] -= 2.0 * wq[c] * dlt
    return total


@njit(cache=True)
def _cost_grad(poses, plans, dt, ref, offsets, own_w, pairs, wp, wq, mask, grad):
    """Cost of the joint plan (M, D) and its exact gradient for the robots in mask, into grad.

    Reverse mode through eq. 4: the adjoints of x and y are the sums of the later
    states' error gradients (de/dx = de/dy = de/dtheta = -1); theta's picks up
    dT v (-lx sin + ly cos) at each step.
    """
    m, d = plans.shape
    h = d // 2
    n = h + 1
    err = np.empty((m, n, 3))
    cs = np.empty((m, n, 2))
    g = np.empty((m, n, 3))
    _forward(poses, plans, dt, ref, offsets, err, cs)
    total = _quadratic(err, own_w, pairs, wp, wq, g)
    grad[:] = 0.0
    for j in range(m):
        if not mask[j]:
            continue
        lx = 0.0
        ly = 0.0
        lt = 0.0
        for k in range(h, 0, -1):  # state k = f(state k-1, v_{k-1}, omega_{k-1})
            lx -= g[j, k, 0]
            ly -= g[j, k, 1]
            lt -= g[j, k, 2]
            c, s = cs[j, k - 1, 0], cs[j, k - 1, 1]
            grad[j, k - 1] = dt * (lx * c + ly * s)
            grad[j, h + k - 1] = dt * lt
            lt += dt * plans[j, k - 1] * (ly * c - lx * s)
    return total


@njit(cache=True)
def _swarm_costs(poses, xs, dt, ref, offsets, own_w, pairs, wp, wq, out):
    """Cost of every joint particle, xs (M*D, P) dimension-major, into out (P,).

    Each particle costs M single-robot rollouts; the loops over particles are innermost.
    """
    md, n_p = xs.shape
    m = poses.shape[0]
    d = md // m
    h = d // 2
    n = h + 1
    err = np.empty((m, n, 3, n_p))
    x = np.empty(n_p)
    y = np.empty(n_p)
    th = np.empty(n_p)
    ct = np.empty(n_p)
    st = np.empty(n_p)
    for j in range(m):
        c0, s0 = math.cos(poses[j, 2]), math.sin(poses[j, 2])
        e0x = ref[0, 0] + offsets[j, 0] - poses[j, 0]
        e0y = ref[0, 1] + offsets[j, 1] - poses[j, 1]
        e0t = wrap_angle(ref[0, 2] - poses[j, 2])
        for p in range(n_p):
            x[p], y[p], th[p], ct[p], st[p] = poses[j, 0], poses[j, 1], poses[j, 2], c0, s0
            err[j, 0, 0, p], err[j, 0, 1, p], err[j, 0, 2, p] = e0x, e0y, e0t
        for k in range(h):
            vr, wr = xs[j * d + k], xs[j * d + h + k]
            rx, ry, rt = ref[k + 1, 0] + offsets[j, 0], ref[k + 1, 1] + offsets[j, 1], ref[k + 1, 2]
            for p in range(n_p):
                xp, yp, tp, cp, sp = advance(x[p], y[p], th[p], ct[p], st[p], vr[p], wr[p], dt)
                x[p], y[p], th[p], ct[p], st[p] = xp, yp, tp, cp, sp
                err[j, k + 1, 0, p] = rx - xp
                err[j, k + 1, 1, p] = ry - yp
                err[j, k + 1, 2, p] = wrap_angle(rt - tp)
    out[:] = 0.0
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
    for q in range(pairs.shape[0]):
        a, b = pairs[q, 0], pairs[q, 1]
        for k in range(n):
            for c in range(3):
                wc = wq[c]
                for p in range(n_p):
                    dlt = err[a, k, c, p] - err[b, k, c, p]
                    out[p] += wc * dlt * dlt


# --------------------------------------------------------------------------- costs


def _as_plans(problem: JointProblem, x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, float).reshape(problem.robots, problem.plan_size))


def robot_costs(problem: JointProblem, plans) -> np.ndarray:
    """J_j of eq. 8 for every robot (M,), plans (M, D): each robot against its neighbours' plans."""
    pr = problem
    return cost.robot_costs(pr.poses, _as_plans(pr, plans), pr.ref, pr.offsets, pr.neighbours, pr.P, pr.Q, pr.dt)[0]


def team_cost_and_grad(problem: JointProblem, x, potential: bool = False) -> tuple[float, np.ndarray]:
    """S = sum_j J_j (or the potential Phi) of the flat joint plan x (M*D,) and its exact gradient (M*D,)."""
    pr = problem
    plans = _as_plans(pr, x)
    own_w, pairs = pr.terms(potential)
    grad = np.empty_like(plans)
    f = _cost_grad(pr.poses, plans, pr.dt, pr.ref, pr.offsets, own_w, pairs, pr.P, pr.Q,
                   np.ones(pr.robots, np.bool_), grad)
    return f, grad.ravel()


def team_cost(problem: JointProblem, x, potential: bool = False) -> float:
    """S (or Phi) of a joint plan, without the gradient."""
    return team_cost_and_grad(problem, x, potential)[0]


def joint_swarm_costs(problem: JointProblem, xs, potential: bool = False) -> np.ndarray:
    """S (or Phi) of a whole swarm of joint plans xs (M*D, P), dimension-major: one batched call,
    M single-robot rollouts per particle."""
    pr = problem
    own_w, pairs = pr.terms(potential)
    xs = np.ascontiguousarray(xs, dtype=float)
    out = np.empty(xs.shape[1])
    _swarm_costs(pr.poses, xs, pr.dt, pr.ref, pr.offsets, own_w, pairs, pr.P, pr.Q, out)
    return out


def projected_gradient_norm(problem: JointProblem, x, g) -> float:
    """max_i |x_i - clip(x_i - g_i)|: zero exactly at a KKT point of the box-constrained problem."""
    x = np.asarray(x, float).ravel()
    return float(np.max(np.abs(x - np.clip(x - np.asarray(g).ravel(), problem.lo, problem.hi))))


# --------------------------------------------------------------------------- joint optimum


@dataclass
class JointSolution:
    """Best of a multi-start L-BFGS-B: plans (M, D), its cost S (or Phi), and how it got there."""

    plans: np.ndarray
    cost: float
    iterations: int  # L-BFGS-B iterations of the kept start
    grad_norm: float  # projected gradient (inf-)norm at the kept point
    starts_tried: int
    converged: bool  # the kept start stopped on a tolerance, not on maxiter
    total_iterations: int = 0  # over all starts
    best_start: int = 0  # index of the start that gave the kept point


def _lbfgsb(fun, x0, lo, hi, maxiter, ftol, gtol):
    from scipy.optimize import minimize  # noqa: PLC0415 -- scipy only for the gradient solvers

    return minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=np.column_stack([lo, hi]),
                    options={"maxiter": maxiter, "ftol": ftol, "gtol": gtol})


FTOL, GTOL = 1e-11, 1e-8  # L-BFGS-B's stops; 100x tighter moved a 2e-4 gap in its 5th digit only
GAP_FTOL, GAP_GTOL = 1e-10, 1e-7  # for the online gaps: within 0.3 % of the tightest stops' gaps, twice as fast


def minimise_joint(problem: JointProblem, starts: Sequence, potential: bool = False, maxiter: int = 500,
                   ftol: float = FTOL, gtol: float = GTOL) -> JointSolution:
    """Minimise S (or Phi) over the joint plan by L-BFGS-B from each start (clipped), keeping the best.

    The cost is non-convex (eq. 4 is nonlinear in the heading), hence several starts; see
    `default_starts`. ftol is relative to the cost, small because S is tiny near the formation.
    """
    pr = problem
    own_w, pairs = pr.terms(potential)
    mask = np.ones(pr.robots, np.bool_)
    shape = (pr.robots, pr.plan_size)
    args = (pr.poses, pr.dt, pr.ref, pr.offsets, own_w, pairs, pr.P, pr.Q, mask)

    def fun(x):
        grad = np.empty(shape)
        f = _cost_grad(args[0], x.reshape(shape), *args[1:], grad)
        return f, grad.reshape(-1)

    best, best_i, total, tried = None, 0, 0, 0
    for i, s in enumerate(starts):
        res = _lbfgsb(fun, pr.clip(s), pr.lo, pr.hi, maxiter, ftol, gtol)
        tried += 1
        total += int(res.nit)
        if best is None or res.fun < best.fun:
            best, best_i = res, i
    if best is None:
        raise ValueError("minimise_joint needs at least one start")
    x = np.clip(best.x, pr.lo, pr.hi)
    f, g = team_cost_and_grad(pr, x, potential)
    return JointSolution(plans=x.reshape(shape), cost=f, iterations=int(best.nit),
                         grad_norm=projected_gradient_norm(pr, x, g), starts_tried=tried,
                         converged=bool(best.success), total_iterations=total, best_start=best_i)


def shift_joint(plans) -> np.ndarray:
    """Warm start for the next step: every robot's plan shifted by one input (model.shift_plan)."""
    return np.stack([shift_plan(np.asarray(p, float)) for p in np.asarray(plans, float)])


def default_starts(problem: JointProblem, previous, rng: np.random.Generator, n_random: int = 2,
                   scale: float = 0.1) -> list[np.ndarray]:
    """Starts for `minimise_joint`: the previous solution shifted (if any), standstill, and
    n_random uniform draws in `scale` times the bounds (the full box makes wild, slow starts)."""
    shape = (problem.robots, problem.plan_size)
    starts = [] if previous is None else [shift_joint(previous)]
    starts.append(np.zeros(shape))
    for _ in range(n_random):
        starts.append(rng.uniform(scale * problem.lo, scale * problem.hi).reshape(shape))
    return starts


# --------------------------------------------------------------------------- one robot's best response


def best_response(problem: JointProblem, j: int, plans, start=None, maxiter: int = 500,
                  ftol: float = FTOL, gtol: float = GTOL) -> tuple[np.ndarray, float]:
    """Robot j's best response: min over u_j of J_j (eq. 8) with the other plans fixed.

    Multi-start L-BFGS-B (the given plan, and `start`, standstill if None); the result is
    never worse than the given plan. Returns (plan_j (D,), J_j at it).
    """
    pr = problem
    plans = _as_plans(pr, plans).copy()
    d = pr.plan_size
    own_w = np.zeros(pr.robots)
    own_w[j] = 1.0
    pairs = _pairs([(j, i) for i in pr.neighbours[j]])
    mask = np.zeros(pr.robots, np.bool_)
    mask[j] = True
    lo, hi = pr.lo[j * d:(j + 1) * d], pr.hi[j * d:(j + 1) * d]
    work = plans.copy()
    grad = np.empty_like(work)

    def fun(u):
        work[j] = u
        f = _cost_grad(pr.poses, work, pr.dt, pr.ref, pr.offsets, own_w, pairs, pr.P, pr.Q, mask, grad)
        return f, grad[j].copy()

    given = np.clip(plans[j], lo, hi)
    best_u, best_f = given, fun(given)[0]
    starts = [given, np.zeros(d) if start is None else np.clip(np.asarray(start, float), lo, hi)]
    for s in starts:
        res = _lbfgsb(fun, s, lo, hi, maxiter, ftol, gtol)
        u = np.clip(res.x, lo, hi)
        f = fun(u)[0]
        if f < best_f:
            best_u, best_f = u, f
    return best_u.copy(), float(best_f)


# --------------------------------------------------------------------------- gaps


def optimality_gap(problem: JointProblem, plans, solution: JointSolution | None = None) -> float:
    """(S(plans) - S*) / S*: how much more the team pays with `plans` than at the joint optimum.

    S* is the better of `solution` and a minimisation started from `plans` itself (run only
    when `solution` is missing or worse than `plans`, i.e. it found another local minimum),
    so S* <= S(plans) and the gap is never negative. The plans must lie within the bounds.
    """
    problem.check_bounds(plans)
    s_plans = team_cost(problem, plans)
    s_star = math.inf if solution is None else solution.cost
    if s_star > s_plans:
        starts = [plans] + ([] if solution is None else [solution.plans])
        s_star = min(minimise_joint(problem, starts).cost, s_plans)
    return (s_plans - s_star) / s_star if s_star > 0 else (0.0 if s_plans == s_star else math.inf)


def nash_gap(problem: JointProblem, plans, alternatives=None) -> float:
    """max_j (J_j(plans) - min_{u_j} J_j) / J_j(plans): what the most tempted robot gains by deviating alone.

    Zero exactly at a Nash equilibrium (e.g. a minimum of the potential Phi); never negative
    because each best response starts from the given plan (which must lie within the bounds).
    alternatives (M, D): a second start per robot (default standstill).
    """
    problem.check_bounds(plans)
    costs = robot_costs(problem, plans)
    gap = 0.0
    for j in range(problem.robots):
        _, jmin = best_response(problem, j, plans, None if alternatives is None else alternatives[j])
        if costs[j] > 0:
            gap = max(gap, (costs[j] - jmin) / costs[j])
    return gap


# --------------------------------------------------------------------------- centralised PSO


@dataclass
class CentralPSOResult:
    """Best joint plan (M, D) of one centralised PSO step, its cost, the best cost after each generation."""

    plans: np.ndarray
    cost: float
    history: np.ndarray  # (G,)
    rollouts: int  # single-robot rollouts performed: M * P * G


def central_pso_step(problem: JointProblem, previous, rng: np.random.Generator, swarm=None,
                     potential: bool = False) -> CentralPSOResult:
    """One control step of a PSO over the joint plan (dimension M*D) minimising S (or Phi).

    Same steps and parameters as CPSO (agents/cpso.py, `swarm` a scenario.Swarm, paper
    defaults) and the same budget: P particles x G generations, each joint particle M
    single-robot rollouts, as M CPSO swarms of P particles cost. Warm start: `previous`
    (M, D) shifted by one input per robot, or standstill when None (the first step).
    """
    if swarm is None:
        from broker_free_sim.scenario import Swarm  # noqa: PLC0415

        swarm = Swarm()
    pr = problem
    shape = (pr.robots, pr.plan_size)
    warm = np.zeros(shape) if previous is None else shift_joint(previous)
    box = cpso.make_box(pr.lo, pr.hi, swarm.velocity_limit)
    state = cpso.initial_swarm([warm.ravel()], pr.lo, pr.hi, swarm.particles, rng)
    r = np.empty((2,) + state.x.shape)
    history = np.empty(swarm.generations)
    rollouts = 0
    for g in range(1, swarm.generations + 1):
        costs = joint_swarm_costs(pr, state.x, potential)
        rollouts += pr.robots * state.x.shape[1]
        cpso.update_bests(state, costs)
        history[g - 1] = state.gbest_cost
        if g < swarm.generations:
            rng.random(out=r)  # r1, r2 per particle and dimension (eq. 3)
            w = cpso.inertia(g, swarm.generations, swarm.inertia_start, swarm.inertia_end)
            cpso.move(state, w, swarm.c1, swarm.c2, box, r)
    return CentralPSOResult(state.gbest.reshape(shape), state.gbest_cost, history, rollouts)


# --------------------------------------------------------------------------- as a controller, and as a meter


CONTROLLERS = ("central-pso", "central-opt")


class CentralController:
    """A centralised baseline run as the team's controller: one joint plan per control step.

    central-opt: `minimise_joint` of S from the shifted previous solution, standstill and
    two seeded random points (the best kept). central-pso: `central_pso_step`, CPSO's
    rollout budget. Draws come from the controller's own seeded generator.
    """

    def __init__(self, scenario, kind: str):
        if kind not in CONTROLLERS:
            raise ValueError(f"controller {kind!r}: not one of {', '.join(CONTROLLERS)}")
        self.scenario, self.kind = scenario, kind
        self.rng = np.random.default_rng(np.random.SeedSequence(scenario.seed, spawn_key=(2**31 + 1,)))
        self.previous: np.ndarray | None = None

    def control_step(self, tick: int, poses) -> tuple[np.ndarray, dict]:
        """The joint plan (M, D) for the robots' true poses at `tick`, and what the solver
        reports of it (Telemetry's fields: best_cost per iteration or generation,
        iterations, grad_norm, compute_s)."""
        t0 = time.perf_counter()
        pr = JointProblem.from_scenario(self.scenario, tick, poses)
        if self.kind == "central-opt":
            sol = minimise_joint(pr, default_starts(pr, self.previous, self.rng))
            plans, report = sol.plans, {"best_cost": np.array([sol.cost]), "iterations": sol.total_iterations,
                                        "grad_norm": sol.grad_norm}
        else:
            res = central_pso_step(pr, self.previous, self.rng, self.scenario.swarm)
            plans, report = res.plans, {"best_cost": res.history, "iterations": len(res.history),
                                        "grad_norm": math.nan}
        self.previous = plans
        report["compute_s"] = time.perf_counter() - t0
        return plans, report


class GapMeter:
    """How far a team's plans are, at the true state of a tick, from the best the cost allows.

    optimality gap: (S(plans) - S*) / S*, S the team cost sum_j J_j; potential gap: the
    same for the potential Phi, whose minima are the game's Nash equilibria; Nash gap:
    max_j (J_j - min over u_j of J_j) / J_j, what the most tempted robot gains by deviating
    alone. Each optimum is the better of L-BFGS-B from the plans themselves and from the
    previous tick's optimum shifted, and never worse than the plans: no gap is negative.
    """

    def __init__(self, scenario):
        self.scenario = scenario
        self.previous: np.ndarray | None = None

    def measure(self, tick: int, poses, plans) -> tuple[float, float, float]:
        pr = JointProblem.from_scenario(self.scenario, tick, poses)
        plans = pr.clip(plans).reshape(pr.robots, pr.plan_size)
        starts = [plans] + ([] if self.previous is None else [shift_joint(self.previous)])
        joint = minimise_joint(pr, starts, ftol=GAP_FTOL, gtol=GAP_GTOL)
        self.previous = joint.plans
        potential = minimise_joint(pr, [joint.plans], potential=True, ftol=GAP_FTOL, gtol=GAP_GTOL)
        return (_relative_excess(team_cost(pr, plans), joint.cost),
                _relative_excess(team_cost(pr, plans, True), potential.cost), nash_gap(pr, plans, joint.plans))


def _relative_excess(value: float, best: float) -> float:
    """(value - min(best, value)) / min(best, value): never negative."""
    best = min(best, value)
    return (value - best) / best if best > 0 else 0.0


def controls(problem: JointProblem, plans) -> list[tuple[float, float, np.ndarray, float, np.ndarray]]:
    """Per robot: (v, omega, plan, J_j, neighbours' predicted positions (n, N, 2)) of a joint plan."""
    plans = _as_plans(problem, plans)
    costs, states = cost.robot_costs(problem.poses, plans, problem.ref, problem.offsets, problem.neighbours,
                                     problem.P, problem.Q, problem.dt)
    h = problem.plan_size // 2
    return [(float(plans[j, 0]), float(plans[j, h]), plans[j].copy(), float(costs[j]),
             states[list(nb), :, :2].reshape(len(nb), problem.horizon, 2)) for j, nb in enumerate(problem.neighbours)]
