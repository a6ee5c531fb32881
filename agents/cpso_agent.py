"""The paper's controller: robot j's step of the modified cooperative PSO (section 2).

Each round is one PSO generation (agents/cpso.py): the swarm is evaluated against the
neighbours' bests held (2.1.2), its personal and global bests updated, and it moves; the
global best goes to the neighbours. The swarm starts from the robot's warm start, the
neighbours' bests (2.1.1, `swarm.neighbour_seeds`) and uniform particles.
"""

from __future__ import annotations

import numpy as np

from agents import cpso
from agents.controller import DistributedController
from broker_free_sim.model import rollout, shift_plan


class CPSOAgent(DistributedController):
    def __init__(self, scenario, robot: int):
        super().__init__(scenario, robot)
        sw = scenario.swarm
        # an anytime swarm does not plan for a budget stop: its inertia falls as over all G generations
        self.inertia = [cpso.inertia(g, sw.generations, sw.inertia_start, sw.inertia_end)
                        for g in range(1, sw.generations + 1)]  # floats: a numpy scalar costs more to pass
        self.swarm: cpso.SwarmState | None = None
        self._r = np.empty(0)

    def begin(self, tick, warm) -> None:
        b = self.bounds
        if tick == 0 and self.scenario.swarm.first_step == "random":
            seeds = []  # every particle drawn: no plan of before to seed with
        else:
            seeds = [warm] + self.neighbour_seeds(tick)
        self.swarm = cpso.initial_swarm(seeds, b.lo, b.hi, self.scenario.swarm.particles, self.rng)
        self._r = np.empty((2,) + self.swarm.x.shape)
        s, sw = self.swarm, self.scenario.swarm
        # the kernel's inputs that stay the same objects through the step, gathered once by name
        self._inputs = cpso.GenerationInputs(x=s.x, v=s.v, pbest=s.pbest, pbest_cost=s.pbest_cost, offset=self.offset,
                                             obstacles=self.obstacles, c1=sw.c1, c2=sw.c2, lo=b.lo, hi=b.hi,
                                             vmax=b.vmax, r=self._r, **self.cost_context_inputs())

    def round(self, g: int, last: int) -> tuple[float, float]:
        """Generation g: evaluate, update the bests, move (not after the last)."""
        s = self.swarm
        self.rng.random(out=self._r)  # r1, r2 per particle and dimension (eq. 3)
        spread, cost, s.best = cpso.generation(s.best, self.inertia[g - 1], g < last, *self._inputs)
        return cost, spread

    def plan_now(self) -> tuple[np.ndarray, float]:
        return self.swarm.gbest, self.swarm.gbest_cost

    def endpoints(self) -> np.ndarray:
        """Where the swarm's particles end the horizon (the recording draws them)."""
        if self.swarm is None:
            return np.zeros((0, 2))
        return rollout(self._pose, self.swarm.positions(), self.scenario.mpc.prediction_dt)[:, -1, :2]

    def neighbour_seeds(self, tick: int) -> list[np.ndarray]:
        """The neighbours' bests that join the own warm start in the first swarm of the tick
        (paper 2.1.1, swarm.neighbour_seeds): "newest", each neighbour's newest best advanced
        to this tick as a warm start is (in lockstep, its warm start of this tick); "current",
        only those of this tick; "none"."""
        rule = self.scenario.swarm.neighbour_seeds
        held = [(k, t) for k, (t, _) in enumerate(self.nb_stamp) if t >= 0 and self.nb_shifts[k] >= 0]
        if rule == "newest":
            return [shift_plan(self.nb_plans[k], int(self.nb_shifts[k])) for k, _ in held]
        return [self.nb_plans[k] for k, t in held if t == tick] if rule == "current" else []
