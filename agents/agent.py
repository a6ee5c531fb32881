"""Robot agent j: one control step = warm start, G CPSO generations, exchange between them.

`Agent.control_step` is a generator, the one piece of agent code both runtimes run.
It yields each generation's global best (a `Best` to publish) and is sent back the
neighbours' `Best` messages that arrived; when done it returns the `Control`.
`run_steps` drives the steps of one or more agents, round by round in (simulated) time
order; which messages each is sent, and how long to wait for them, is the runtime's
`exchange`:

    controls = run_steps({j: agent.control_step(state)}, exchange)
"""

from __future__ import annotations

import time
from typing import Callable, Generator, Iterable, Mapping

import numpy as np

from agents import cpso
from broker_free_sim.messages import Best, Control, State
from broker_free_sim.model import rollout, shift_plan
from broker_free_sim.safety import constant_velocity
from broker_free_sim.scenario import Scenario
from broker_free_sim.timing import Timing


def robot_rng(seed: int, robot: int) -> np.random.Generator:
    """Robot j's own generator: its draws do not depend on the other robots."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(robot,)))


class Agent:
    def __init__(self, scenario: Scenario, robot: int):
        sc, mpc, sw = scenario, scenario.mpc, scenario.swarm
        self.scenario, self.robot = sc, robot
        self.neighbours = sc.neighbours[robot]
        self.rng = robot_rng(sc.seed, robot)
        self.bounds = cpso.Bounds.of(*cpso.bounds(mpc.horizon, mpc.v_max, mpc.omega_max), sw.velocity_limit)
        # writable copies: numba compiles read-only arrays 5x slower here
        self.offset = np.array(sc.offsets[robot], float)
        self.P, self.Q = np.array(mpc.P, float), np.array(mpc.Q, float)
        self.plan = np.zeros(2 * (mpc.horizon - 1))  # standstill before the first step
        self.horizon_times = np.arange(mpc.horizon) * mpc.prediction_dt
        # keeping clear (broker_free_sim/safety.py): obstacles, weights, the robots sensed this tick
        self.obstacles, self.keep = sc.safety.kernel_obstacles(), sc.safety.kernel_weights()
        self.sensed = np.zeros((0, mpc.horizon, 2))  # their constant-velocity tracks
        self.sensed_nb = np.zeros(0, np.int64)  # the neighbour index of each, -1 for none
        n = len(self.neighbours)
        self.nb_index = {i: k for k, i in enumerate(self.neighbours)}
        self.nb_offsets = np.asarray(sc.offsets, float)[list(self.neighbours)].reshape(n, 2)
        # Before a neighbour's first particle arrives, assume it stands still at its start.
        self.nb_poses = np.asarray(sc.initial_poses, float)[list(self.neighbours)].reshape(n, 3)
        self.nb_plans = np.zeros((n, self.plan.shape[0]))
        self.nb_stamp = [(-1, -1)] * n  # (tick, generation) of the plan held, per neighbour
        self.nb_shifts = np.zeros(n, np.int64)
        self.steps_per_tick = sc.dt / mpc.prediction_dt
        self.inertia = np.array([cpso.inertia(g, sw.generations, sw.inertia_start, sw.inertia_end)
                                 for g in range(1, sw.generations + 1)])
        # The generations that fit the compute budget (sync); an anytime swarm does not plan
        # for the stop: its inertia falls as over all G generations.
        self.generations = Timing(sc).generations[robot]
        self.tick = 0
        self.seq = 0  # per-sender message sequence number (the fault model's draws key on it)
        self.sent = 0  # best messages published this tick
        self.last_costs = np.zeros(0)
        self.last_spreads = np.zeros(0)
        self.compute_s = 0.0
        self.swarm: cpso.SwarmState | None = None

    # -- neighbour data -------------------------------------------------------
    def receive(self, messages: Iterable[Best]) -> None:
        """Keep, per neighbour, the newest best particle received."""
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

    # -- one control step -----------------------------------------------------
    def sense(self, state: State) -> None:
        """The robots the plant says this one senses, as tracks at constant velocity."""
        mpc = self.scenario.mpc
        self.sensed = constant_velocity(state.sensed, mpc.horizon, mpc.prediction_dt)
        self.sensed_nb = np.array([self.nb_index.get(int(i), -1) for i in state.sensed_ids], np.int64)

    def control_step(self, state: State, stop: Callable[[], bool] | None = None
                     ) -> Generator[Best, Iterable[Best], Control]:
        """Tick state.tick from state.pose: yields each exchange's best, is sent back the
        neighbours' bests, returns the Control. stop(): an anytime stop (realtime mode)."""
        t0 = time.perf_counter()
        sc, sw, mpc = self.scenario, self.scenario.swarm, self.scenario.mpc
        tick = self.tick = state.tick
        self.sent = 0
        for k in range(len(self.neighbours)):
            self._set_shift(k)
        self.sense(state)
        pose = self._pose = np.array(state.pose, dtype=float)
        ref = sc.reference.poses(tick * sc.dt + self.horizon_times)
        warm = shift_plan(self.plan) if tick > 0 else self.plan.copy()
        self.compute_s = time.perf_counter() - t0
        self.receive((yield self._best(0, pose, warm, np.nan)))
        t0 = time.perf_counter()

        seeds = [warm] + self.neighbour_seeds(tick)
        b = self.bounds
        swarm = self.swarm = cpso.initial_swarm(seeds, b.lo, b.hi, sw.particles, self.rng)
        costs = np.empty(last := self.generations)
        spreads = np.empty(last)
        r = np.empty((2,) + swarm.x.shape)
        every = sw.exchange_every
        for g in range(1, last + 1):
            self.rng.random(out=r)  # r1, r2 per particle and dimension (eq. 3)
            spreads[g - 1], cost, swarm.best = cpso.generation(
                swarm.x, swarm.v, swarm.pbest, swarm.pbest_cost, swarm.best, pose, ref, self.offset,
                self.nb_poses, self.nb_plans, self.nb_shifts, self.nb_offsets,
                self.sensed, self.sensed_nb, self.obstacles, self.keep,
                mpc.prediction_dt, self.P, self.Q, self.inertia[g - 1], sw.c1, sw.c2, b.lo, b.hi, b.vmax, r,
                g < last)
            costs[g - 1] = cost
            final = g == last or (stop is not None and stop())
            if not final and g % every:
                continue  # no exchange this generation: go on against the bests held
            self.compute_s += time.perf_counter() - t0
            received = yield self._best(g, pose, swarm.gbest, cost, final)
            t0 = time.perf_counter()
            if final:
                break
            self.receive(received)

        self.plan = swarm.gbest
        self.last_costs, self.last_spreads = costs[:g], spreads[:g]
        h = self.plan.shape[0] // 2
        self.compute_s += time.perf_counter() - t0
        return Control(self.robot, tick, float(self.plan[0]), float(self.plan[h]), self.plan,
                       swarm.gbest_cost, self.predictions())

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

    def predictions(self) -> np.ndarray:
        """The neighbours' predicted positions (n, N, 2) the last generation was evaluated
        against; NaN for a neighbour no longer predicted (its plan aged out)."""
        states = cpso.neighbour_states(self.nb_poses, self.nb_plans, self.nb_shifts, self.scenario.mpc.prediction_dt,
                                       self.scenario.mpc.horizon)[:, :, :2]
        states[self.nb_shifts < 0] = np.nan
        return states

    def _best(self, generation, pose, plan, cost, final=False) -> Best:
        self.seq += 1
        self.sent += 1
        return Best(self.robot, self.tick, generation, pose, plan, cost, final, self.seq)

    def report(self, tick: int) -> dict:
        """What this agent tells of its last control step: Telemetry's fields that are its own."""
        every = self.scenario.recording.particles_every
        endpoints = np.zeros((0, 2))
        if every and tick % every == 0 and self.swarm is not None:
            endpoints = rollout(self._pose, self.swarm.positions(), self.scenario.mpc.prediction_dt)[:, -1, :2]
        return {"robot": self.robot, "tick": tick, "best_cost": self.last_costs, "spread": self.last_spreads,
                "compute_s": self.compute_s, "sent": self.sent, "iterations": len(self.last_costs),
                "age": np.asarray(self.neighbour_ages(), np.int64), "endpoints": np.ascontiguousarray(endpoints)}


Step = Generator[Best, "Iterable[Best] | None", Control]


def run_steps(steps: Mapping[int, Step], exchange: Callable[[dict[int, Best]], dict],
              when: Callable[[Best], int] | None = None) -> dict[int, Control]:
    """Drive control steps until each returns its Control, round by round in time order.

    Each round takes the pending bests of the earliest round time, when(best) (default: all
    at once, lockstep); exchange({robot: best}) publishes them and returns, per robot, the
    neighbours' bests it is sent back (ignored after a final best). Robots whose rounds
    fall at the same time publish before any of them takes.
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
                pending[j] = steps[j].send(None if best.final else received[j])
            except StopIteration as done:
                controls[j] = done.value
                del pending[j]
    return controls
