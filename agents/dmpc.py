"""Iterative best-response distributed MPC (the Jacobi scheme): a conventional distributed
MPC beside CPSO, on the same cost, links and exchange.

Each round r of a control step (`dmpc.iterations` of them), robot j solves its own MPC
problem exactly, its neighbours' plans fixed at the last ones it received: L-BFGS-B on
the analytic gradient of J_j (agents/solvers.py, the best response the gap meter
measures with), warm-started from its current plan. It then moves part of the way:
u <- u + relaxation (u* - u), and sends u to its neighbours, who do the same at once.

Why the default relaxation of 0.5 (measured, seed 0): simultaneous full best responses
(relaxation 1, pure Jacobi) settle a step fastest where the coupling is mild (paper_tuned:
a Nash gap of 1e-7 after 30 rounds, 1e-5 with half steps), but each robot answers the
others' last plans, which are moving as well. On swap, where the keep-clear hinges
couple the robots hard, full steps collide: in 20 s four contacts (smallest separation
0.178 m for bodies of 0.1), each robot stepping at once into the room the others' last
plans left free. Half steps keep them clear (0.249 m). By themselves they deadlock: the
robots settle in a standstill around the centre, each waiting for the others, and never
complete the swap (`safety.passing = "none"`); passing on the right, the default
(broker_free_sim/passing.py), turns them round each other, and they complete it in 4.0 s
without a contact. Both converge on paper_tuned (e_F 1.3e-6 m with half steps, 4.0e-6
with full ones, 20 s). Each round costs one L-BFGS-B solve of 2(N-1)
variables.
"""

from __future__ import annotations

from agents.controller import SinglePlanController
from agents.problem import projected_gradient_norm
from agents.solvers import solve_robot


class DMPCAgent(SinglePlanController):
    def __init__(self, scenario, robot: int):
        super().__init__(scenario, robot)
        self.relaxation = scenario.params["dmpc"]["relaxation"]

    def round(self, r: int, last: int) -> tuple[float, float]:
        """A damped best response: returns J_j of the new plan and the step's length."""
        problem = self.robot_problem()
        best, _, _ = solve_robot(problem, [self.u])
        step = self.relaxation * (best - self.u)
        self.u = self.u + step
        self.cost = problem.cost(self.u)
        return self.cost, self.step_length(step)

    def report(self, tick: int) -> dict:
        out = super().report(tick)
        problem = self.robot_problem()
        _, g = problem.cost_and_grad(self.u)
        out["grad_norm"] = projected_gradient_norm(problem, self.u, g)
        return out
