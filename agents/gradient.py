"""The README's example of a distributed controller: a fixed number of projected gradient
steps on each robot's own cost J_j, its neighbours' plans fixed at the last ones it
received, exchanged after every step like CPSO's bests.

    u <- clip(u - step_size * grad J_j(u), lower bounds, upper bounds)

`gradient.steps` rounds a control step (its rounds), `gradient.step_size` the step. Not a
good controller (a fixed step on a cost whose curvature varies by orders of magnitude),
but a complete one in forty lines: it gets the exchange, the fault model, simulated
time, the metrics and the recording from the runtimes, like any other.
"""

from __future__ import annotations

import numpy as np

from agents.controller import SinglePlanController


class GradientAgent(SinglePlanController):
    """Starts each step from the warm start and sends its plan u after every step
    (SinglePlanController's begin and plan_now)."""

    def __init__(self, scenario, robot: int):
        super().__init__(scenario, robot)
        self.step_size = scenario.params["gradient"]["step_size"]

    def round(self, r: int, last: int) -> tuple[float, float]:
        """One projected gradient step against the neighbours' plans held now; returns the
        cost before the step and the step's length."""
        self.cost, grad = self.robot_problem().cost_and_grad(self.u)
        moved = np.clip(self.u - self.step_size * grad, self.bounds.lo, self.bounds.hi)
        step, self.u = moved - self.u, moved
        return self.cost, self.step_length(step)
