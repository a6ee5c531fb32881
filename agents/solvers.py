"""Exact solvers of the joint problem (agents/problem.py): L-BFGS-B (scipy) on the analytic
gradient, for the whole team (`minimise_joint`) or one robot with the others fixed
(`best_response`), and the starts they are run from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agents.problem import JointProblem, _cost_grad, _pairs, as_plans, cost_and_grad, projected_gradient_norm, \
    team_cost_and_grad
from broker_free_sim.model import shift_plan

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
    mask = np.ones(pr.robots, np.bool_)
    shape = (pr.robots, pr.plan_size)

    def fun(x):
        grad = np.empty(shape)
        f = _cost_grad(x.reshape(shape), *args, mask, grad)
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


def best_response(problem: JointProblem, j: int, plans, start=None, maxiter: int = 500,
                  ftol: float = FTOL, gtol: float = GTOL) -> tuple[np.ndarray, float]:
    """Robot j's best response: min over u_j of J_j (eq. 8) with the other plans fixed.

    Multi-start L-BFGS-B (the given plan, and `start`, standstill if None); the result is
    never worse than the given plan. Returns (plan_j (D,), J_j at it).
    """
    pr = problem
    work = as_plans(pr, plans).copy()
    d = pr.plan_size
    own_w = np.zeros(pr.robots)
    own_w[j] = 1.0
    pairs = _pairs([(j, i) for i in pr.neighbours[j]])
    mask = np.zeros(pr.robots, np.bool_)
    mask[j] = True
    lo, hi = pr.lo[j * d:(j + 1) * d], pr.hi[j * d:(j + 1) * d]

    def fun(u):
        work[j] = u
        f, grad = cost_and_grad(pr, work, mask=mask, own_w=own_w, pairs=pairs)
        return f, grad[j].copy()

    given = np.clip(work[j], lo, hi)
    best_u, best_f = given, fun(given)[0]
    starts = [given, np.zeros(d) if start is None else np.clip(np.asarray(start, float), lo, hi)]
    for s in starts:
        res = _lbfgsb(fun, s, lo, hi, maxiter, ftol, gtol)
        u = np.clip(res.x, lo, hi)
        f = fun(u)[0]
        if f < best_f:
            best_u, best_f = u, f
    return best_u.copy(), float(best_f)
