"""How far a team's plans are from the best the cost allows, at the same true state: the
optimality gap (team cost), the potential gap and the Nash gap, and the GapMeter the plant
runs every `gap_every` ticks (--gap-every)."""

from __future__ import annotations

import math

import numpy as np

from agents.problem import JointProblem, robot_costs, team_cost
from agents.solvers import GAP_FTOL, GAP_GTOL, JointSolution, best_response, minimise_joint, shift_joint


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

    def measure(self, tick: int, poses, plans, speeds=None) -> tuple[float, float, float]:
        pr = JointProblem.from_scenario(self.scenario, tick, poses, speeds)
        plans = pr.clip(plans).reshape(pr.robots, pr.plan_size)
        starts = [plans] + ([] if self.previous is None else [shift_joint(self.previous)])
        joint = minimise_joint(pr, starts, ftol=GAP_FTOL, gtol=GAP_GTOL)
        self.previous = joint.plans
        potential = minimise_joint(pr, [joint.plans], potential=True, ftol=GAP_FTOL, gtol=GAP_GTOL)
        return (_relative_excess(team_cost(pr, plans), joint.cost),
                _relative_excess(team_cost(pr, plans, True), potential.cost), nash_gap(pr, plans, joint.plans))


def gap_meter(scenario) -> GapMeter | None:
    """The plant's gap meter when the scenario measures gaps (gap_every > 0)."""
    return GapMeter(scenario) if scenario.gap_every else None


def _relative_excess(value: float, best: float) -> float:
    """(value - min(best, value)) / min(best, value): never negative."""
    best = min(best, value)
    return (value - best) / best if best > 0 else 0.0
