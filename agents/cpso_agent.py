"""The paper's controller: robot j's step of the modified cooperative PSO (section 2).

Each round is one PSO generation (agents/cpso.py): the swarm is evaluated against the
neighbours' bests held (2.1.2), its personal and global bests updated, and it moves; the
global best goes to the neighbours. The swarm starts from the robot's warm start, the
neighbours' bests (2.1.1, `swarm.neighbour_seeds`) and uniform particles.

A robot's swarm lives in its row of a team's `CPSOArrays`, so that a process holding many
robots runs one generation of all of them in one compiled call (agents/team.py
CPSOTeam); alone (a replayed life, a test) it has arrays of its own and runs its rounds
one call each, through the same kernel.
"""

from __future__ import annotations

import numpy as np

from agents import cpso
from agents.controller import DistributedController, StepArrays
from broker_free_sim.model import rollout


class CPSOArrays(StepArrays):
    """A team's arrays (StepArrays) and its robots' swarms, stacked: robot r's swarm is
    x[r], v[r], pbest[r] (D, P), pbest_cost[r] (P,) and best[r]; its generations' costs
    and spreads are costs[r], spreads[r] (G,); the robots it senses this step, gathered
    from every robot's own (`gather_sensed`), sensed[sensed_ptr[r]:sensed_ptr[r + 1]]."""

    def __init__(self, scenario, robots):
        super().__init__(scenario, robots)
        sc, m = scenario, len(self.robots)
        d, p, g = self.nb_plans.shape[1], sc.swarm.particles, max(sc.rounds, 1)
        self.x, self.v, self.pbest = np.zeros((m, d, p)), np.zeros((m, d, p)), np.zeros((m, d, p))
        self.pbest_cost = np.full((m, p), np.inf)
        self.best = np.zeros(m, np.int64)
        self.costs, self.spreads = np.zeros((m, g)), np.zeros((m, g))
        self.scratch = np.zeros((m, 6, p))  # the kernel's work space: each robot's rollout states and costs
        self.nb_states = np.zeros((len(self.senders), sc.mpc.horizon, 3))  # its neighbours' predicted states,
        self.work = np.zeros((m, 2 * sc.mpc.horizon + 1, 3))  # its coupling terms A and B and their errors
        self.rollout = np.zeros((m, sc.mpc.horizon, 3, 1))  # and one neighbour's plan rolled out
        self.roll = np.zeros(m, np.bool_)  # a team's: which robots' generation rolls out its global best,
        self.best_rollout = np.zeros((m, sc.mpc.horizon, 3))  # and where
        self.sensed_ptr = np.zeros(m + 1, np.int64)
        self.sensed = np.zeros((0, sc.mpc.horizon, 2))
        self.sensed_nb = np.zeros(0, np.int64)
        self.inertia = np.array([cpso.inertia(k, sc.swarm.generations, sc.swarm.inertia_start, sc.swarm.inertia_end)
                                 for k in range(1, sc.rounds + 1)])
        self.warm = np.zeros((m, d))  # each robot's warm start of the step
        mpc = sc.mpc
        self.lo, self.hi = cpso.bounds(mpc.horizon, mpc.v_max, mpc.omega_max)

    def gather_sensed(self, controllers) -> None:
        """The table of sensed robots' tracks from each robot's own (DistributedController.sense)."""
        tracks = [c.sensed for c in controllers]
        self.sensed_ptr[1:] = np.cumsum([len(t) for t in tracks])
        if self.sensed_ptr[-1] or len(self.sensed):
            self.sensed = np.ascontiguousarray(np.concatenate(tracks)) if tracks else self.sensed[:0]
            self.sensed_nb = np.concatenate([c.sensed_nb for c in controllers]).astype(np.int64)

    def inputs(self, controller: "CPSOAgent", tick: int) -> cpso.TeamInputs:
        """The kernel's inputs for this step (the arrays themselves, changed in place), with
        the parameters every robot of the team shares, taken from `controller`."""
        c, b, sw = controller, controller.bounds, self.scenario.swarm
        return cpso.TeamInputs(
            seed=np.uint64(self.scenario.seed), tick=tick, robots=self.robots, best=self.best, x=self.x, v=self.v,
            pbest=self.pbest, pbest_cost=self.pbest_cost, pose=self.pose, ref=self.ref, offset=self.offset,
            nb_ptr=self.nb_ptr, nb_poses=self.nb_poses, nb_plans=self.nb_plans, nb_shifts=self.nb_shifts,
            nb_offsets=self.nb_offsets, sensed_ptr=self.sensed_ptr, sensed=self.sensed, sensed_nb=self.sensed_nb,
            obstacles=c.obstacles, keep_clear_weights=c.keep_clear_weights, passing=c.passing,
            dt=self.scenario.mpc.prediction_dt, P=c.P, Q=c.Q, c1=sw.c1, c2=sw.c2, lo=b.lo, hi=b.hi, vmax=b.vmax,
            costs=self.costs, spreads=self.spreads, scratch=self.scratch, nb_states=self.nb_states, work=self.work,
            rollout=self.rollout, nb_rollout=self.nb_rollout, nb_fresh=self.nb_fresh, roll=self.roll,
            best_rollout=self.best_rollout)

    def seed_swarms(self, which: np.ndarray, tick: int) -> None:
        """The tick's first swarm of each robot in `which`, in one call (agents/cpso.py
        initial_swarms_into): seeded with its warm start (`warm`, set by each robot's begin)
        and the neighbours' bests by swarm.neighbour_seeds, but at the first step with
        first_step = "random" (no plan of before to seed with: every particle drawn)."""
        sw = self.scenario.swarm
        seeded = not (tick == 0 and sw.first_step == "random")
        cpso.initial_swarms_into(which, np.uint64(self.scenario.seed), tick, self.robots, self.x, self.v, self.pbest,
                                 self.pbest_cost, self.best, self.lo, self.hi, self.warm, self.nb_ptr, self.nb_plans,
                                 self.nb_stamp, self.nb_shifts, cpso.NEIGHBOUR_SEED_RULES.index(sw.neighbour_seeds),
                                 seeded)

    def gbest(self, r: int) -> np.ndarray:
        return self.pbest[r, :, self.best[r]].copy()

    def gbest_cost(self, r: int) -> float:
        return float(self.pbest_cost[r, self.best[r]])


class CPSOAgent(DistributedController):
    Arrays = CPSOArrays

    def __init__(self, scenario, robot: int, arrays: CPSOArrays | None = None, index: int = 0):
        super().__init__(scenario, robot, arrays, index)
        r = index
        self.swarm = cpso.SwarmState(self.arrays.x[r], self.arrays.v[r], self.arrays.pbest[r],
                                     self.arrays.pbest_cost[r])  # views; its best is arrays.best[r]
        self._which = np.array([r], np.int64)  # a lone robot's rounds: the kernel called for it alone
        self._inputs: cpso.TeamInputs | None = None

    def begin(self, tick, warm) -> None:
        """The tick's first swarm: its warm start (set as the arrays' warm[r]), the
        neighbours' bests and uniform particles (CPSOArrays.seed_swarms)."""
        self.arrays.warm[self.index] = warm
        self.arrays.seed_swarms(self._which, tick)

    def round(self, g: int, last: int) -> tuple[float, float]:
        """Generation g alone: evaluate, update the bests, move (not after the last)."""
        a, r = self.arrays, self.index
        if g == 1 or self._inputs is None or self._inputs.tick != self.tick:
            a.gather_sensed([self])
            self._inputs = a.inputs(self, self.tick)
        cpso.robot_generations(self._which, np.array([g]), a.inertia[g - 1:g], np.array([g < last]), *self._inputs)
        return a.costs[r, g - 1], a.spreads[r, g - 1]

    def plan_now(self) -> tuple[np.ndarray, float]:
        return self.arrays.gbest(self.index), self.arrays.gbest_cost(self.index)

    def predictions(self) -> np.ndarray:
        """The neighbours' predicted positions (n, N, 2) the last generation was evaluated
        against (the kernel rolled them out into the arrays' nb_states); NaN for a neighbour
        no longer predicted."""
        states = self.arrays.nb_states[self.arrays.slots(self.index), :, :2].copy()
        states[self.nb_shifts < 0] = np.nan
        return states

    def endpoints(self) -> np.ndarray:
        """Where the swarm's particles end the horizon (the recording draws them)."""
        return rollout(self._pose, self.swarm.positions(), self.scenario.mpc.prediction_dt)[:, -1, :2]
