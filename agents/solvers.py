"""Exact solvers: L-BFGS-B (scipy) on the analytic gradient, for the whole team's joint
problem (agents/problem.py, `minimise_joint`) or for one robot's own problem with
everything else fixed (`RobotProblem`, `best_response`): the best response that the gap
meter measures with and that dmpc (agents/dmpc.py) iterates. And the starts they are
run from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agents.problem import JointProblem, _cost_grad, as_plans, projected_gradient_norm, team_cost_and_grad
from broker_free_sim.cost import Coupling, coupling, keep_clear_of, plan_cost_grad
from broker_free_sim.model import rollout, shift_plan

FTOL, GTOL = 1e-11, 1e-8  # L-BFGS-B's stops; 100x tighter moved a 2e-4 gap in its 5th digit only
GAP_FTOL, GAP_GTOL = 1e-10, 1e-7  # for the online gaps: within 0.3 % of the tightest stops' gaps, twice as fast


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


def minimise_joint(problem: JointProblem, starts: Sequence, potential: bool = False, maxiter: int = 500,
                   ftol: float = FTOL, gtol: float = GTOL) -> JointSolution:
    """Minimise S (or Phi) over the joint plan by L-BFGS-B from each start (clipped), keeping the best.

    The cost is non-convex (eq. 4 is nonlinear in the heading; the keep-clear hinges), hence
    several starts; see `default_starts`. ftol is relative to the cost, small because S is
    tiny near the formation.
    """
    pr = problem
    args = pr.kernel_args(potential)
    shape = (pr.robots, pr.plan_size)

    def fun(x):
        grad = np.empty(shape)
        f = _cost_grad(x.reshape(shape), *args, grad)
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


@dataclass(frozen=True, eq=False)
class RobotProblem:
    """Robot j's own MPC problem, its neighbours' plans and the robots it keeps clear of
    fixed: min over u_j in [lo, hi] of J_j (broker_free_sim/cost.py plan_cost_grad)."""

    pose: np.ndarray  # (3,)
    ref: np.ndarray  # (N, 3)
    offset: np.ndarray  # (2,) its slot
    coupling_terms: Coupling  # the neighbours' part of eq. 8
    avoided: np.ndarray  # (n, N, 2) positions to keep clear of
    obstacles: np.ndarray  # safety.Safety.kernel_obstacles()
    keep_clear_weights: np.ndarray  # safety.Safety.kernel_weights()
    dt: float
    lo: np.ndarray  # (D,)
    hi: np.ndarray

    @classmethod
    def of_team(cls, problem: JointProblem, j: int, plans) -> "RobotProblem":
        """Robot j's problem within the joint one, the others following `plans` (M, D)."""
        pr = problem
        plans = as_plans(pr, plans)
        nb = list(pr.neighbours[j])
        nb_states = np.array([rollout(pr.poses[i], plans[i], pr.dt) for i in nb]).reshape(len(nb), pr.horizon, 3)
        coupling_terms = coupling(pr.ref, pr.P, pr.Q, nb_states, pr.offsets[nb].reshape(-1, 2),
                                  np.ones(len(nb), np.bool_))
        own = pr.tracks[pr.track_owner == j]  # every neighbour's plan is the one it follows; j's own tracks
        avoided = keep_clear_of(nb_states, np.zeros(len(nb), np.int64), own, np.full(len(own), -1, np.int64),
                                pr.keep_clear_weights)
        d = pr.plan_size
        return cls(pose=pr.poses[j], ref=pr.ref, offset=pr.offsets[j], coupling_terms=coupling_terms, avoided=avoided,
                   obstacles=pr.obstacles, keep_clear_weights=pr.keep_clear_weights, dt=pr.dt,
                   lo=pr.lo[j * d:(j + 1) * d], hi=pr.hi[j * d:(j + 1) * d])

    def cost_and_grad(self, u) -> tuple[float, np.ndarray]:
        grad = np.empty(len(u))
        f = plan_cost_grad(self.pose, np.ascontiguousarray(u, float), self.dt, self.ref, self.offset,
                           self.coupling_terms, self.avoided, self.obstacles, self.keep_clear_weights, grad)
        return f, grad

    def cost(self, u) -> float:
        return self.cost_and_grad(u)[0]


def solve_robot(problem: RobotProblem, starts, maxiter: int = 500, ftol: float = FTOL,
                gtol: float = GTOL) -> tuple[np.ndarray, float, int]:
    """Robot j's best response: L-BFGS-B from each start (clipped), the best kept, never
    worse than the first start. Returns (plan (D,), J_j at it, iterations over all starts)."""
    lo, hi = problem.lo, problem.hi
    best_u = np.clip(np.asarray(starts[0], float), lo, hi)
    best_f, iterations = problem.cost(best_u), 0
    for s in starts:
        res = _lbfgsb(problem.cost_and_grad, np.clip(np.asarray(s, float), lo, hi), lo, hi, maxiter, ftol, gtol)
        iterations += int(res.nit)
        u = np.clip(res.x, lo, hi)
        f = problem.cost(u)
        if f < best_f:
            best_u, best_f = u, f
    return best_u.copy(), float(best_f), iterations


def best_response(problem: JointProblem, j: int, plans, start=None, maxiter: int = 500,
                  ftol: float = FTOL, gtol: float = GTOL) -> tuple[np.ndarray, float]:
    """Robot j's best response within the team: min over u_j of J_j (eq. 8) with the other
    plans fixed, from the given plan and `start` (standstill if None); never worse than the
    given plan. Returns (plan_j (D,), J_j at it)."""
    plans = as_plans(problem, plans)
    d = problem.plan_size
    robot = RobotProblem.of_team(problem, j, plans)
    u, f, _ = solve_robot(robot, [plans[j], np.zeros(d) if start is None else start], maxiter, ftol, gtol)
    return u, f
