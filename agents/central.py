"""Centralised baselines of the same cost: one controller for the whole team.

`central_pso_step`: one PSO over the joint plan of all robots (agents/problem.py),
minimising S = sum_j J_j with CPSO's rollout budget. `CentralController` runs it or the
exact joint minimum (agents/solvers.py, L-BFGS-B) as the team's controller
(launch.py --controller central-pso | central-opt, in-process).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from agents import cpso
from agents.problem import JointProblem, as_plans, joint_swarm_costs, robot_costs_and_states
from agents.solvers import default_starts, minimise_joint, shift_joint
from broker_free_sim import streams
from broker_free_sim.controllers import CONTROLLERS as REGISTRY
from broker_free_sim.messages import Control, Telemetry

CENTRAL_CONTROLLERS = tuple(name for name, r in REGISTRY.items() if not r.distributed)  # central-pso, central-opt


@dataclass
class CentralPSOResult:
    """Best joint plan (M, D) of one centralised PSO step, its cost, the best cost after each generation."""

    plans: np.ndarray
    cost: float
    history: np.ndarray  # (G,)
    rollouts: int  # single-robot rollouts performed: M * P * G


def central_pso_step(problem: JointProblem, previous, seed: int, tick: int, swarm=None,
                     potential: bool = False) -> CentralPSOResult:
    """One control step of a PSO over the joint plan (dimension M*D) minimising S (or Phi).

    Same steps and parameters as CPSO (agents/cpso.py, `swarm` a scenario.Swarm, paper
    defaults) and the same budget: P particles x G generations, each joint particle M
    single-robot rollouts, as M CPSO swarms of P particles cost. Warm start: `previous`
    (M, D) shifted by one input per robot, or standstill when None (the first step). Its
    draws are the run's streams of the team's swarm (broker_free_sim/streams.py: robot
    TEAM), at this tick.
    """
    if swarm is None:
        from broker_free_sim.scenario import Swarm  # noqa: PLC0415

        swarm = Swarm()
    pr = problem
    shape = (pr.robots, pr.plan_size)
    warm = np.zeros(shape) if previous is None else shift_joint(previous)
    box = cpso.Bounds.of(pr.lo, pr.hi, swarm.velocity_limit)
    state = cpso.initial_swarm([warm.ravel()], pr.lo, pr.hi, swarm.particles,
                               streams.key(seed, streams.SWARM_INIT, streams.TEAM, tick))
    history = np.empty(swarm.generations)
    rollouts = 0
    for g in range(1, swarm.generations + 1):
        costs = joint_swarm_costs(pr, state.x, potential)
        rollouts += pr.robots * state.x.shape[1]
        cpso.update_bests(state, costs)
        history[g - 1] = state.gbest_cost
        if g < swarm.generations:
            w = cpso.inertia(g, swarm.generations, swarm.inertia_start, swarm.inertia_end)
            cpso.move(state, w, swarm.c1, swarm.c2, box, streams.key(seed, streams.SWARM_MOVE, streams.TEAM, tick, g))
    return CentralPSOResult(state.gbest.reshape(shape), state.gbest_cost, history, rollouts)


class CentralController:
    """A centralised baseline run as the team's controller: one joint plan per control step.

    central-opt: `minimise_joint` of S from the shifted previous solution, standstill and
    two seeded random points (the best kept), drawn from the controller's own seeded
    generator. central-pso: `central_pso_step`, CPSO's rollout budget, on the run's keyed
    streams.
    """

    def __init__(self, scenario, kind: str):
        if kind not in CENTRAL_CONTROLLERS:
            raise ValueError(f"controller {kind!r}: not one of {', '.join(CENTRAL_CONTROLLERS)}")
        self.scenario, self.kind = scenario, kind
        self.rng = np.random.default_rng(np.random.SeedSequence(scenario.seed, spawn_key=(2**31 + 1,)))
        self.previous: np.ndarray | None = None

    def team_step(self, tick: int, poses, speeds=None) -> list:
        """The step's messages for the robots' true poses (and speeds) at `tick`: a Control
        per robot (its part of the joint plan) and the solver's Telemetry (best_cost per
        iteration or generation, iterations, grad_norm, compute_s), as each robot's agent
        would send them."""
        t0 = time.perf_counter()
        pr = JointProblem.from_scenario(self.scenario, tick, poses, speeds)
        if self.kind == "central-opt":
            sol = minimise_joint(pr, default_starts(pr, self.previous, self.rng))
            plans, best_cost, iterations, grad_norm = sol.plans, np.array([sol.cost]), sol.total_iterations, sol.grad_norm
        else:
            res = central_pso_step(pr, self.previous, self.scenario.seed, tick, self.scenario.swarm)
            plans, best_cost, iterations, grad_norm = res.plans, res.history, len(res.history), math.nan
        self.previous = plans
        compute_s = time.perf_counter() - t0
        plans = as_plans(pr, plans)
        costs, states = robot_costs_and_states(pr, plans)
        h = pr.plan_size // 2
        out = []
        for j, nb in enumerate(pr.neighbours):
            predictions = states[list(nb), :, :2].reshape(len(nb), pr.horizon, 2)
            out.append(Control(j, tick, float(plans[j, 0]), float(plans[j, h]), plans[j].copy(), float(costs[j]),
                               predictions))
            out.append(Telemetry(j, tick, best_cost, np.full(len(best_cost), np.nan), compute_s,
                                 iterations=iterations, grad_norm=grad_norm))
        return out
