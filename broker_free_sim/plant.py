"""The plant: integrates every robot's control over delta t and reports the tick's record.

`Plant` is a plain object with a step function, `advance`; the in-process runtime calls
it directly and the plant process wraps it in a transport.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from broker_free_sim.messages import Control, Metrics, State
from broker_free_sim.metrics import formation_metrics
from broker_free_sim.model import step as model_step
from broker_free_sim.scenario import Scenario


class Plant:
    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.poses = np.array(scenario.initial_poses, dtype=float)
        self.tick = 0
        m = scenario.robots
        self.last_plan: list[tuple[int, np.ndarray] | None] = [None] * m  # (tick, plan) per robot
        self.fallback_ticks = np.zeros(m, np.int64)

    @property
    def t(self) -> float:
        return self.tick * self.scenario.dt

    @property
    def done(self) -> bool:
        return self.tick >= self.scenario.ticks

    def states(self) -> list[State]:
        return [State(j, self.tick, self.t, self.poses[j].copy()) for j in range(self.scenario.robots)]

    def fallback_input(self, robot: int) -> tuple[float, float]:
        """The next input of the robot's last plan, or standstill once it is used up."""
        held = self.last_plan[robot]
        if held is None:
            return 0.0, 0.0
        k0, plan = held
        h = plan.shape[0] // 2
        i = self.tick - k0
        return (float(plan[i]), float(plan[h + i])) if i < h else (0.0, 0.0)

    def advance(self, controls: Mapping[int, Control]) -> Metrics:
        """Apply tick k's controls (a missing or stale one gets the fallback) and step to k + 1.

        Returns the record of tick k: its errors and poses, the inputs applied over
        [k, k + 1), and which of them were the fallback.
        """
        sc, m = self.scenario, self.scenario.robots
        ref = sc.reference.poses(self.t)
        e_t, e_f, slots = formation_metrics(self.poses, sc.offsets, ref, sc.neighbours)
        poses = self.poses.copy()
        inputs = np.zeros((m, 2))
        fell_back = np.zeros(m, np.int64)
        for j in range(m):
            c = controls.get(j)
            if c is not None and c.tick == self.tick:
                inputs[j] = (c.v, c.omega)
                self.last_plan[j] = (self.tick, c.plan)
            else:
                inputs[j] = self.fallback_input(j)
                fell_back[j] = 1
            self.poses[j] = model_step(self.poses[j], inputs[j, 0], inputs[j, 1], sc.dt)
        record = Metrics(self.tick, self.t, e_t, e_f, slots, ref, poses, inputs, fell_back)
        self.fallback_ticks += fell_back
        self.tick += 1
        return record
