"""The contract of a distributed controller, the part every one shares, and how the
runtimes drive it. Both runtimes create controllers with `create` and drive them with
`run_steps`; neither knows which controller it drives.

A distributed controller is one robot's MPC solver that talks to its graph neighbours.

- **Made** from the scenario and its robot: `Controller(scenario, robot)`.
- **Given** at each control step the plant's `State`: tick k, the robot's pose and what
  it senses of the others; the reference over the horizon and every weight come from the
  scenario.
- **Each round r = 0..R** of the step it sends its neighbours a `Best`: its plan of that
  round (r = 0: its warm start, the last plan shifted by one input), the pose the plan
  starts from and the plan's cost. It is sent back the neighbours' `Best`s that have
  arrived by then; which, and when, the exchange decides (simulated time, the link
  model, timeouts): the controller only keeps the newest plan of each neighbour. It
  exchanges every K-th round (`swarm.exchange_every`) and at its last; R is its rounds
  per step (scenario.rounds) within the compute budget, and a wall-clock budget may stop
  it earlier (`stop`).
- **Ends** the step with a `Control`: the first input of its final plan, the plan, its
  cost, and the neighbours' predicted positions the plan was made against.
- **Reports** `report(tick)`: its part of the step's `Telemetry`: the cost after each
  round, how far each round was from settled (`spread`: a swarm's spread, a best
  response's step), the rounds run, the compute time, the bests sent, the age of the
  neighbours' plans it used, and optionally particle end points to draw.

`DistributedController` does all of this but the rounds: a controller implements
`begin` (set up the step), `round` (one round: improve the plan) and `plan_now` (the plan
to send). CPSO (agents/cpso_agent.py) runs a PSO generation a round; dmpc
(agents/dmpc.py) a damped best response and the README's example (agents/gradient.py) a
projected gradient step, both on one plan (`SinglePlanController`: `begin` and
`plan_now` done, only `round` left). A new one is a file like those and a line in
broker_free_sim/controllers.py.
"""

from __future__ import annotations

import importlib
import time
from typing import Callable, Generator, Iterable, Mapping

import numpy as np

from agents import cpso
from broker_free_sim.controllers import CONTROLLERS
from broker_free_sim.messages import Best, Control, State
from broker_free_sim.model import shift_plan
from broker_free_sim.passing import ghost_params
from broker_free_sim.scenario import Scenario
from broker_free_sim.sensing import SensedTracks
from broker_free_sim.timing import Timing


def implementation(name: str):
    """The class registered for controller `name` (broker_free_sim/controllers.py)."""
    module, cls = CONTROLLERS[name].target.split(":")
    return getattr(importlib.import_module(module), cls)


def create(scenario: Scenario, robot: int) -> "DistributedController":
    """Robot `robot`'s controller of the scenario's (distributed) kind, on arrays of its own."""
    if not scenario.distributed:
        raise ValueError(f"controller {scenario.controller} plans for the whole team: it has no robot agents")
    return implementation(scenario.controller)(scenario, robot)


def load_controller_kernels(scenario: Scenario) -> None:
    """Load (or compile) the kernels robot 0's controller runs, with a tiny swarm of the
    same types and no team (and a team's, where a process holds several robots): before an
    agent joins a run, so that its first control step does not compile for seconds and
    blow every exchange timeout. numba keeps what it compiles on disk, so later processes
    only load it."""
    from dataclasses import replace  # noqa: PLC0415

    table, _, key = CONTROLLERS[scenario.controller].rounds.partition(".")  # its rounds: 2 of them
    params = {name: {**p, key: 2} if name == table else p for name, p in scenario.params.items()}
    sc = replace(scenario, swarm=replace(scenario.swarm, particles=4, generations=2, exchange_every=1),
                 params=params, network=replace(scenario.network, mode="sync", compute_budget=None))
    controller = create(sc, 0)
    run_steps({0: controller.control_step(State(0, 0, 0.0, np.asarray(sc.initial_poses[0], float)))},
              lambda bests: {0: []})
    controller.report(0)
    if scenario.network.agents_per_process > 1:  # its processes hold teams: their batched kernels too
        from agents.team import load_team_kernels  # noqa: PLC0415 -- the team module builds on this one
        load_team_kernels(scenario)


class StepArrays:
    """The arrays of the control steps of the robots one process holds, R of them, each
    robot's a view: its pose and reference over the horizon, its slot, and the neighbours'
    plans it holds, as one table of slots (robot r's neighbours in the scenario's order, in
    nb_ptr[r]:nb_ptr[r + 1]) that a team's compiled kernels read and its in-memory links
    write (agents/team.py). A lone controller has a table of its own (R = 1)."""

    def __init__(self, scenario: Scenario, robots):
        sc, mpc = scenario, scenario.mpc
        self.scenario = sc
        self.robots = np.array(robots, np.int64).reshape(-1)
        m, n_states, d = len(self.robots), mpc.horizon, 2 * (mpc.horizon - 1)
        counts = [len(sc.neighbours[j]) for j in self.robots]
        self.nb_ptr = np.zeros(m + 1, np.int64)
        self.nb_ptr[1:] = np.cumsum(counts)
        self.senders = np.array([i for j in self.robots for i in sc.neighbours[j]], np.int64)  # each slot's neighbour
        # writable copies: numba compiles read-only arrays 5x slower here
        self.pose = np.zeros((m, 3))  # the step's pose
        self.ref = np.zeros((m, n_states, 3))  # the reference over the horizon
        self.offset = np.asarray(sc.offsets, float)[self.robots].reshape(m, 2).copy()
        e = int(self.nb_ptr[-1])
        self.nb_offsets = np.asarray(sc.offsets, float)[self.senders].reshape(e, 2).copy()
        self.nb_poses = np.empty((e, 3))
        self.nb_plans = np.empty((e, d))
        self.nb_shifts = np.empty(e, np.int64)  # plan ages in prediction steps, -1: none usable
        self.nb_stamp = np.empty((e, 2), np.int64)  # (tick, round) of the plan held, (-1, -1): none
        # the plan held rolled out from its pose (N, 3), unshifted, and whether it is (False: to do, once)
        self.nb_rollout = np.zeros((e, mpc.horizon, 3))
        self.nb_fresh = np.zeros(e, np.bool_)
        self.seq = np.zeros(m, np.int64)  # each robot's last message's sequence number
        self.sent = np.zeros(m, np.int64)  # the bests each robot published this tick
        self.compute_s = np.zeros(m)  # each robot's compute time this tick (its share of a team's calls)
        for r in range(m):
            self.reset(r)

    def slots(self, r: int) -> slice:
        return slice(int(self.nb_ptr[r]), int(self.nb_ptr[r + 1]))

    def reset(self, r: int) -> None:
        """Robot r's neighbours as a new agent holds them: none heard from, each assumed to
        stand still at its start pose."""
        s = self.slots(r)
        self.nb_poses[s] = np.asarray(self.scenario.initial_poses, float)[self.senders[s]].reshape(-1, 3)
        self.nb_plans[s] = 0.0
        self.nb_shifts[s] = 0
        self.nb_stamp[s] = -1
        self.nb_fresh[s] = False
        self.seq[r] = 0
        self.sent[r] = 0
        self.compute_s[r] = 0.0


class DistributedController:
    """What every distributed controller shares (see the module docstring): the
    neighbours' plans and their ages, what the robot senses, the round loop with its
    exchanges and budget, the messages, the report.

    Its arrays are robot `index`'s views of `arrays` (StepArrays: a team's, whose kernels
    and in-memory links read and write them in place), or of a table of its own."""

    Arrays = StepArrays  # what a team of this controller holds (a subclass may add its own arrays)

    def __init__(self, scenario: Scenario, robot: int, arrays: StepArrays | None = None, index: int = 0):
        sc, mpc = scenario, scenario.mpc
        self.scenario, self.robot = sc, robot
        self.neighbours = sc.neighbours[robot]
        if arrays is None:
            arrays = type(self).Arrays(sc, [robot])
        arrays.reset(index)
        self.arrays, self.index = arrays, index
        self.bounds = cpso.Bounds.of(*cpso.bounds(mpc.horizon, mpc.v_max, mpc.omega_max), sc.swarm.velocity_limit)
        self.offset = arrays.offset[index]
        self.P, self.Q = np.array(mpc.P, float), np.array(mpc.Q, float)
        self.plan = np.zeros(2 * (mpc.horizon - 1))  # standstill before the first step
        self.horizon_times = np.arange(mpc.horizon) * mpc.prediction_dt
        # keeping clear (broker_free_sim/safety.py): obstacles, weights, the robots sensed this tick
        self.obstacles, self.keep_clear_weights = sc.safety.kernel_obstacles(), sc.safety.kernel_weights()
        self.sensed = np.zeros((0, mpc.horizon, 2))  # their constant-velocity tracks
        self.sensed_nb = np.zeros(0, np.int64)  # the neighbour index of each, -1 for none
        self.tracks = SensedTracks(sc.safety.sensed_track == "observed", sc.dt, mpc.horizon, mpc.prediction_dt)
        self.passing = ghost_params(sc.safety, mpc)  # the ghosts that make robots pass on the right (zeros: none)
        self.nb_index = {i: k for k, i in enumerate(self.neighbours)}
        s = arrays.slots(index)  # the neighbours' plans held: views of the team's table
        self.nb_offsets, self.nb_poses, self.nb_plans = arrays.nb_offsets[s], arrays.nb_poses[s], arrays.nb_plans[s]
        self.nb_shifts, self.nb_stamp, self.nb_fresh = arrays.nb_shifts[s], arrays.nb_stamp[s], arrays.nb_fresh[s]
        self.shift_of_age = shift_table(sc.dt / mpc.prediction_dt, mpc.horizon)
        self.rounds = Timing(sc).rounds[robot]  # the rounds that fit the compute budget
        self.tick = 0
        self.last_costs = np.zeros(0)
        self.last_spreads = np.zeros(0)
        self._pose = arrays.pose[index]  # the step's pose and reference over the horizon (N, 3)
        self._ref = arrays.ref[index]
        self._sent_pose = self._pose.copy()
        self._warm = self.plan

    @property
    def seq(self) -> int:
        """The sequence number of the last best sent (the fault model's draws key on it)."""
        return int(self.arrays.seq[self.index])

    @property
    def sent(self) -> int:
        """The bests sent this tick."""
        return int(self.arrays.sent[self.index])

    @property
    def compute_s(self) -> float:
        """The step's compute time so far (in a team: its share of each call for them all)."""
        return float(self.arrays.compute_s[self.index])

    @compute_s.setter
    def compute_s(self, seconds: float) -> None:
        self.arrays.compute_s[self.index] = seconds

    # -- what a controller implements ------------------------------------------------
    def begin(self, tick: int, warm: np.ndarray) -> None:
        """Set up the step from the warm start; the step's pose and reference over the
        horizon (N, 3) are set already (`cost_context_inputs`), and the neighbours' first
        plans of the step are in."""
        raise NotImplementedError

    def round(self, r: int, last: int) -> tuple[float, float]:
        """Round r of `last`: improve the plan against the neighbours' plans held; return
        its cost and how far it was from settled (spread or step)."""
        raise NotImplementedError

    def plan_now(self) -> tuple[np.ndarray, float]:
        """The plan to send after the last round, and its cost."""
        raise NotImplementedError

    def endpoints(self) -> np.ndarray:
        """Points (n, 2) to draw at the horizon's end, e.g. a swarm's (default: none)."""
        return np.zeros((0, 2))

    # -- the neighbours ----------------------------------------------------------------
    def receive(self, messages: Iterable[Best]) -> None:
        """Keep, per neighbour, the newest plan received."""
        stamp = self.nb_stamp
        for m in messages:
            k = self.nb_index.get(m.robot)
            if k is not None and (m.tick, m.generation) > (stamp[k, 0], stamp[k, 1]):
                stamp[k] = m.tick, m.generation
                self.nb_poses[k] = m.pose
                self.nb_plans[k] = m.plan
                self.nb_fresh[k] = False  # its rollout (a team's kernel keeps one) is to be done again
                self.nb_shifts[k] = 0 if m.tick == self.tick else self.shift_of_age(self.tick - m.tick)

    def neighbour_ages(self) -> np.ndarray:
        """Age in ticks of the plan held for each neighbour (-1: none received yet)."""
        held = self.nb_stamp[:, 0]
        return np.where(held < 0, -1, self.tick - held)

    def age_plans(self) -> None:
        """Advance every plan held to this tick; drop a neighbour whose plan is older than
        the horizon. A neighbour never heard from is assumed to stand still at its start
        pose, a plan as old as the run: it ages out like any other, leaving the robot to
        track alone."""
        ages = self.tick - np.maximum(self.nb_stamp[:, 0], 0)
        self.nb_shifts[:] = [self.shift_of_age(int(a)) for a in ages]

    def reference_of(self, tick: int) -> np.ndarray:
        """The reference over the horizon (N, 3) of a step at `tick`: the same for every robot."""
        sc = self.scenario
        return sc.reference.poses(tick * sc.dt + self.horizon_times)

    def neighbour_states(self) -> np.ndarray:
        """The neighbours' predicted states (n, N, 3) from the plans held (zeros where none is usable)."""
        mpc = self.scenario.mpc
        return cpso.neighbour_states(self.nb_poses, self.nb_plans, self.nb_shifts, mpc.prediction_dt, mpc.horizon)

    def cost_context_inputs(self) -> dict:
        """agents/cpso.py cost_context's inputs, by name, for this step: its pose and
        reference, the neighbours' plans held (the same arrays all the step: they are
        updated in place), what the robot senses, the weights."""
        return dict(pose=self._pose, ref=self._ref, nb_poses=self.nb_poses, nb_plans=self.nb_plans,
                    nb_shifts=self.nb_shifts, nb_offsets=self.nb_offsets, sensed=self.sensed, sensed_nb=self.sensed_nb,
                    keep_clear_weights=self.keep_clear_weights, passing=self.passing,
                    dt=self.scenario.mpc.prediction_dt, P=self.P, Q=self.Q)

    def cost_context(self):
        """What J_j is made of besides the own plan, from the plans held now (cpso.cost_context):
        (the neighbours' Coupling terms, the positions (n, N, 2) to keep clear of)."""
        return cpso.cost_context(**self.cost_context_inputs())

    def robot_problem(self):
        """Robot j's own MPC problem (agents/solvers.py RobotProblem: J_j with its exact
        gradient) against the neighbours' plans held now, the rest of the step fixed."""
        from agents.solvers import RobotProblem  # noqa: PLC0415 -- only the controllers that solve load it
        coupling_terms, avoided = self.cost_context()
        b = self.bounds
        return RobotProblem(pose=self._pose, ref=self._ref, offset=self.offset, coupling_terms=coupling_terms,
                            avoided=avoided, obstacles=self.obstacles, keep_clear_weights=self.keep_clear_weights,
                            dt=self.scenario.mpc.prediction_dt, lo=b.lo, hi=b.hi)

    def predictions(self) -> np.ndarray:
        """The neighbours' predicted positions (n, N, 2) the last round was made against;
        NaN for a neighbour no longer predicted (its plan aged out)."""
        states = self.neighbour_states()[:, :, :2]
        states[self.nb_shifts < 0] = np.nan
        return states

    def sense(self, state: State) -> None:
        """The robots the plant says this one senses, as tracks at constant velocity
        (broker_free_sim/sensing.py)."""
        if not len(state.sensed_ids) and not self.tracks.seen:  # none sensed, none remembered: no tracks
            if len(self.sensed):
                self.sensed, self.sensed_nb = self.sensed[:0], self.sensed_nb[:0]
            return
        self.sensed = self.tracks.predict(state.tick, state.sensed_ids, state.sensed)
        self.sensed_nb = np.array([self.nb_index.get(int(i), -1) for i in state.sensed_ids], np.int64)

    # -- one control step, in phases (the generator below, and a team's batched rounds) --
    def open_step(self, state: State, ref: np.ndarray | None = None) -> None:
        """Tick state.tick from state.pose: the step's pose, reference, sensing and plans
        held set up, and its round-0 plan, the warm start (the last plan shifted by one input).
        ref: the reference over the horizon (`reference_of`), where a team has it for all."""
        t0 = time.perf_counter()
        tick = self.tick = state.tick
        self.arrays.sent[self.index] = 0
        self.age_plans()
        self.sense(state)
        self._pose[:] = state.pose
        self._sent_pose = self._pose.copy()  # what the step's bests carry: the view is the next step's
        self._ref[:] = self.reference_of(tick) if ref is None else ref
        self._warm = shift_plan(self.plan) if tick > 0 else self.plan.copy()
        self.compute_s = time.perf_counter() - t0

    def close_step(self, plan: np.ndarray, cost: float, costs: np.ndarray, spreads: np.ndarray) -> Control:
        """The step's Control: the final plan's first input, the plan, its cost, what it was
        made against; costs and spreads of the rounds run, for the report."""
        self.plan = plan
        self.last_costs, self.last_spreads = costs, spreads
        h = plan.shape[0] // 2
        return Control(self.robot, self.tick, float(plan[0]), float(plan[h]), plan, cost, self.predictions())

    def control_step(self, state: State, stop: Callable[[], bool] | None = None
                     ) -> Generator[Best, Iterable[Best], Control]:
        """Tick state.tick from state.pose: yields each exchange's best, is sent back the
        neighbours' bests, returns the Control. stop(): an anytime stop (realtime mode)."""
        self.open_step(state)
        self.receive((yield self._best(0, self._warm, np.nan)))
        t0 = time.perf_counter()
        self.begin(self.tick, self._warm)
        last, every = self.rounds, self.scenario.swarm.exchange_every
        costs, spreads = np.empty(last), np.empty(last)
        for r in range(1, last + 1):
            costs[r - 1], spreads[r - 1] = self.round(r, last)
            final = r == last or (stop is not None and stop())
            if not final and r % every:
                continue  # no exchange this round: go on against the plans held
            plan, cost = self.plan_now()
            self.compute_s += time.perf_counter() - t0
            received = yield self._best(r, plan, cost, final)
            t0 = time.perf_counter()
            if final:
                break
            self.receive(received)
        control = self.close_step(plan, cost, costs[:r], spreads[:r])
        self.compute_s += time.perf_counter() - t0
        return control

    def _best(self, generation, plan, cost, final=False) -> Best:
        self.arrays.seq[self.index] += 1
        self.arrays.sent[self.index] += 1
        return Best(self.robot, self.tick, generation, self._sent_pose, plan, cost, final, self.seq)

    def report(self, tick: int) -> dict:
        """What this robot tells of its last control step: Telemetry's fields that are its own."""
        every = self.scenario.recording.particles_every
        endpoints = self.endpoints() if every and tick % every == 0 else np.zeros((0, 2))
        return {"robot": self.robot, "tick": tick, "best_cost": self.last_costs, "spread": self.last_spreads,
                "compute_s": self.compute_s, "sent": self.sent, "iterations": len(self.last_costs),
                "age": np.asarray(self.neighbour_ages(), np.int64), "endpoints": np.ascontiguousarray(endpoints)}


def shift_table(steps_per_tick: float, horizon: int) -> Callable[[int], int]:
    """A plan's shift in prediction steps for its age in ticks (its tick to this one's),
    -1 once it reaches beyond the horizon: no longer usable."""
    shifts = []
    while True:
        shift = int(round(len(shifts) * steps_per_tick))
        if shift >= horizon:
            break
        shifts.append(shift)

    def of_age(age: int) -> int:
        return shifts[age] if 0 <= age < len(shifts) else -1
    return of_age


class SinglePlanController(DistributedController):
    """A distributed controller that improves one plan u round by round (dmpc, gradient):
    each step starts from the warm start, each exchange sends u and its cost; a subclass
    implements `round`, which updates u and cost."""

    def __init__(self, scenario: Scenario, robot: int):
        super().__init__(scenario, robot)
        self.u = self.plan.copy()  # the plan being improved
        self.cost = 0.0  # J_j of u, as the last round found it

    def begin(self, tick, warm) -> None:
        """Start the step from the warm start: the last plan shifted by one input."""
        self.u = np.clip(warm, self.bounds.lo, self.bounds.hi)

    def plan_now(self) -> tuple[np.ndarray, float]:
        return self.u.copy(), self.cost

    @staticmethod
    def step_length(step: np.ndarray) -> float:
        """How far a round moved u (RMS over the plan's inputs): the round's `spread`."""
        return float(np.sqrt(np.mean(step ** 2)))


Step = Generator[Best, "Iterable[Best] | None", Control]


def answered(best: Best) -> bool:
    """Whether the neighbours' bests are handed back for this best: for every round's but
    the step's last (`final`), which is published for the neighbours' next rounds, answered
    with nothing, and then the step returns its Control. An exchange hands over (and takes
    from its inbox) only for the bests answered."""
    return not best.final


def run_steps(steps: Mapping[int, Step], exchange: Callable[[dict[int, Best]], dict],
              when: Callable[[Best], int] | None = None) -> dict[int, Control]:
    """Drive control steps until each returns its Control, round by round in time order.

    Each round takes the pending bests of the earliest round time, when(best) (default: all
    at once, lockstep); exchange({robot: best}) publishes them and returns, per robot whose
    best is `answered`, the neighbours' bests it is sent back. Robots whose rounds fall at
    the same time publish before any of them takes.
    """
    pending = {j: next(step) for j, step in steps.items()}
    controls: dict[int, Control] = {}
    while pending:
        if when is None or len(pending) == 1:
            due = pending
        else:
            times = {j: when(b) for j, b in pending.items()}
            now = min(times.values())
            due = {j: b for j, b in pending.items() if times[j] == now}
        received = exchange(due)
        for j, best in list(due.items()):
            try:
                pending[j] = steps[j].send(received[j] if answered(best) else None)
            except StopIteration as done:
                controls[j] = done.value
                del pending[j]
    return controls
