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


def robot_rng(seed: int, robot: int) -> np.random.Generator:
    """Robot j's own generator: its draws do not depend on the other robots."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot,)))


def implementation(name: str):
    """The class registered for controller `name` (broker_free_sim/controllers.py)."""
    module, cls = CONTROLLERS[name].target.split(":")
    return getattr(importlib.import_module(module), cls)


def create(scenario: Scenario, robot: int) -> "DistributedController":
    """Robot `robot`'s controller of the scenario's (distributed) kind."""
    if not scenario.distributed:
        raise ValueError(f"controller {scenario.controller} plans for the whole team: it has no robot agents")
    return implementation(scenario.controller)(scenario, robot)


def load_controller_kernels(scenario: Scenario) -> None:
    """Load (or compile) the kernels robot 0's controller runs, with a tiny swarm of the
    same types and no team: before an agent joins a run, so that its first control step
    does not compile for seconds and blow every exchange timeout. numba keeps what it
    compiles on disk, so later processes only load it."""
    from dataclasses import replace  # noqa: PLC0415

    table, _, key = CONTROLLERS[scenario.controller].rounds.partition(".")  # its rounds: 2 of them
    params = {name: {**p, key: 2} if name == table else p for name, p in scenario.params.items()}
    sc = replace(scenario, swarm=replace(scenario.swarm, particles=4, generations=2, exchange_every=1),
                 params=params, network=replace(scenario.network, mode="sync", compute_budget=None))
    controller = create(sc, 0)
    run_steps({0: controller.control_step(State(0, 0, 0.0, np.asarray(sc.initial_poses[0], float)))},
              lambda bests: {0: []})
    controller.report(0)


class DistributedController:
    """What every distributed controller shares (see the module docstring): the
    neighbours' plans and their ages, what the robot senses, the round loop with its
    exchanges and budget, the messages, the report."""

    def __init__(self, scenario: Scenario, robot: int):
        sc, mpc = scenario, scenario.mpc
        self.scenario, self.robot = sc, robot
        self.neighbours = sc.neighbours[robot]
        self.rng = robot_rng(sc.seed, robot)
        self.bounds = cpso.Bounds.of(*cpso.bounds(mpc.horizon, mpc.v_max, mpc.omega_max), sc.swarm.velocity_limit)
        # writable copies: numba compiles read-only arrays 5x slower here
        self.offset = np.array(sc.offsets[robot], float)
        self.P, self.Q = np.array(mpc.P, float), np.array(mpc.Q, float)
        self.plan = np.zeros(2 * (mpc.horizon - 1))  # standstill before the first step
        self.horizon_times = np.arange(mpc.horizon) * mpc.prediction_dt
        # keeping clear (broker_free_sim/safety.py): obstacles, weights, the robots sensed this tick
        self.obstacles, self.keep_clear_weights = sc.safety.kernel_obstacles(), sc.safety.kernel_weights()
        self.sensed = np.zeros((0, mpc.horizon, 2))  # their constant-velocity tracks
        self.sensed_nb = np.zeros(0, np.int64)  # the neighbour index of each, -1 for none
        self.tracks = SensedTracks(sc.safety.sensed_track == "observed", sc.dt, mpc.horizon, mpc.prediction_dt)
        self.passing = ghost_params(sc.safety, mpc)  # the ghosts that make robots pass on the right (zeros: none)
        n = len(self.neighbours)
        self.nb_index = {i: k for k, i in enumerate(self.neighbours)}
        self.nb_offsets = np.asarray(sc.offsets, float)[list(self.neighbours)].reshape(n, 2)
        # Before a neighbour's first plan arrives, assume it stands still at its start.
        self.nb_poses = np.asarray(sc.initial_poses, float)[list(self.neighbours)].reshape(n, 3)
        self.nb_plans = np.zeros((n, self.plan.shape[0]))
        self.nb_stamp = [(-1, -1)] * n  # (tick, round) of the plan held, per neighbour
        self.nb_shifts = np.zeros(n, np.int64)
        self.steps_per_tick = sc.dt / mpc.prediction_dt
        self.rounds = Timing(sc).rounds[robot]  # the rounds that fit the compute budget
        self.tick = 0
        self.seq = 0  # per-sender message sequence number (the fault model's draws key on it)
        self.sent = 0  # bests published this tick
        self.last_costs = np.zeros(0)
        self.last_spreads = np.zeros(0)
        self.compute_s = 0.0
        self._pose = np.zeros(3)  # the step's pose and reference over the horizon (N, 3)
        self._ref = np.zeros((0, 3))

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
        for m in messages:
            k = self.nb_index.get(m.robot)
            if k is not None and (m.tick, m.generation) > self.nb_stamp[k]:
                self.nb_stamp[k] = (m.tick, m.generation)
                self.nb_poses[k] = m.pose
                self.nb_plans[k] = m.plan
                if m.tick == self.tick:
                    self.nb_shifts[k] = 0
                else:
                    self._set_shift(k)

    def neighbour_ages(self) -> list[int]:
        """Age in ticks of the plan held for each neighbour (-1: none received yet)."""
        return [-1 if t < 0 else self.tick - t for t, _ in self.nb_stamp]

    def _set_shift(self, k: int) -> None:
        """Advance an old plan to this tick; drop a neighbour whose plan is older than the horizon.

        A neighbour never heard from is assumed to stand still at its start pose, a plan
        as old as the run: it ages out like any other, leaving the robot to track alone.
        """
        held = max(self.nb_stamp[k][0], 0)
        shift = int(round((self.tick - held) * self.steps_per_tick))
        self.nb_shifts[k] = shift if shift < self.scenario.mpc.horizon else -1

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
        self.sensed = self.tracks.predict(state.tick, state.sensed_ids, state.sensed)
        self.sensed_nb = np.array([self.nb_index.get(int(i), -1) for i in state.sensed_ids], np.int64)

    # -- one control step --------------------------------------------------------------
    def control_step(self, state: State, stop: Callable[[], bool] | None = None
                     ) -> Generator[Best, Iterable[Best], Control]:
        """Tick state.tick from state.pose: yields each exchange's best, is sent back the
        neighbours' bests, returns the Control. stop(): an anytime stop (realtime mode)."""
        t0 = time.perf_counter()
        sc = self.scenario
        tick = self.tick = state.tick
        self.sent = 0
        for k in range(len(self.neighbours)):
            self._set_shift(k)
        self.sense(state)
        pose = self._pose = np.array(state.pose, dtype=float)
        self._ref = sc.reference.poses(tick * sc.dt + self.horizon_times)
        warm = shift_plan(self.plan) if tick > 0 else self.plan.copy()
        self.compute_s = time.perf_counter() - t0
        self.receive((yield self._best(0, pose, warm, np.nan)))
        t0 = time.perf_counter()

        self.begin(tick, warm)
        last, every = self.rounds, sc.swarm.exchange_every
        costs, spreads = np.empty(last), np.empty(last)
        for r in range(1, last + 1):
            costs[r - 1], spreads[r - 1] = self.round(r, last)
            final = r == last or (stop is not None and stop())
            if not final and r % every:
                continue  # no exchange this round: go on against the plans held
            plan, cost = self.plan_now()
            self.compute_s += time.perf_counter() - t0
            received = yield self._best(r, pose, plan, cost, final)
            t0 = time.perf_counter()
            if final:
                break
            self.receive(received)

        self.plan = plan
        self.last_costs, self.last_spreads = costs[:r], spreads[:r]
        h = self.plan.shape[0] // 2
        self.compute_s += time.perf_counter() - t0
        return Control(self.robot, tick, float(self.plan[0]), float(self.plan[h]), self.plan, cost,
                       self.predictions())

    def _best(self, generation, pose, plan, cost, final=False) -> Best:
        self.seq += 1
        self.sent += 1
        return Best(self.robot, self.tick, generation, pose, plan, cost, final, self.seq)

    def report(self, tick: int) -> dict:
        """What this robot tells of its last control step: Telemetry's fields that are its own."""
        every = self.scenario.recording.particles_every
        endpoints = self.endpoints() if every and tick % every == 0 else np.zeros((0, 2))
        return {"robot": self.robot, "tick": tick, "best_cost": self.last_costs, "spread": self.last_spreads,
                "compute_s": self.compute_s, "sent": self.sent, "iterations": len(self.last_costs),
                "age": np.asarray(self.neighbour_ages(), np.int64), "endpoints": np.ascontiguousarray(endpoints)}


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
