"""The plant: integrates every robot's control over delta t and reports the tick's record.

`Plant` is a plain object with a step function, `advance`; the in-process runtime calls
it directly and the plant process wraps it in a transport. It keeps the true poses; with
the scenario's [plant] disturbances (broker_free_sim/disturbances.py) the agents are told
measured poses and the bodies move by imperfect actuators, and every metric is still
computed on the truth.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from broker_free_sim.cost import costs_of_followed_plans
from broker_free_sim.disturbances import MEASUREMENT, PROCESS, SENSING, Actuators, Noise, draw
from broker_free_sim.messages import Control, TickRecord, State
from broker_free_sim.metrics import formation_metrics
from broker_free_sim.model import step as model_step
from broker_free_sim.safety import SafetyMeter, pair_distances, sensed_states, sensing_tracks
from broker_free_sim.scenario import Scenario


class Plant:
    def __init__(self, scenario: Scenario, gaps=None):
        """gaps: measure(tick, poses, plans, speeds) -> (optimality, potential, Nash gap), called
        every scenario.gap_every ticks (agents.gaps.GapMeter, handed in by the runtime)."""
        self.scenario, self.gaps = scenario, gaps
        self.poses = np.array(scenario.initial_poses, dtype=float)
        self.speeds = np.zeros(scenario.robots)  # v applied over the last tick: what sensing reports
        self.safety = SafetyMeter(scenario.safety, scenario.robots)
        self.tick = 0
        self._distances: tuple[int, np.ndarray] | None = None  # (tick, pair distances of its poses)
        m = scenario.robots
        self.last_plan: list[tuple[int, np.ndarray] | None] = [None] * m  # (tick, plan) per robot
        self.fallback_ticks = np.zeros(m, np.int64)
        mpc = scenario.mpc
        self.plan_len = 2 * (mpc.horizon - 1)
        self.horizon_times = np.arange(mpc.horizon) * mpc.prediction_dt
        self.weights = (np.asarray(mpc.P, float), np.asarray(mpc.Q, float))
        self.links = [(i, j) for j, nb in enumerate(scenario.neighbours) for i in nb]  # i -> j, TickRecord's order
        self.link_sender = np.array([i for i, _ in self.links], np.int64)
        self.link_slot = [k for nb in scenario.neighbours for k in range(len(nb))]  # i's place among j's neighbours
        d = scenario.plant
        self.actuators = Actuators(d, m, scenario.seed)
        self.process_noise = Noise(d.process_noise, scenario.seed, PROCESS, m)
        self.measurement_noise = Noise(d.measurement_noise, scenario.seed, MEASUREMENT, m)

    @property
    def t(self) -> float:
        return self.tick * self.scenario.dt

    @property
    def done(self) -> bool:
        return self.tick >= self.scenario.ticks

    def distances(self) -> np.ndarray:
        """(M, M) centre distances of this tick's true poses (safety.pair_distances), computed
        once a tick for what the robots sense, the safety metrics and the closed-loop cost."""
        if self._distances is None or self._distances[0] != self.tick:
            self._distances = (self.tick, pair_distances(self.poses))
        return self._distances[1]

    def states(self) -> list[State]:
        """Each robot's pose, and what it senses of the others (safety.sense_radius): as its
        sensors measure them (the truth plus the measurement noise)."""
        sensed = sensed_states(self.poses, self.speeds, self.scenario.safety, self.distances())
        out = []
        for j in range(self.scenario.robots):
            pose = self.poses[j] + self.measurement_noise.of(j, self.tick)
            ids, others = sensed[j]
            if self.measurement_noise.on and len(ids):  # the robots it senses, by the same sensors
                others = others.copy()
                others[:, :3] += self.measurement_noise.scale * draw(self.scenario.seed, SENSING, j, self.tick,
                                                                     (len(ids), 3))
            out.append(State(j, self.tick, self.t, pose, ids, others))
        return out

    def fallback_plan(self, robot: int) -> np.ndarray:
        """What the robot does without a new control: the rest of its last plan, then standstill."""
        plan = np.zeros(self.plan_len)
        held = self.last_plan[robot]
        if held is not None:
            k0, last = held
            h, i = self.plan_len // 2, self.tick - k0
            if i < h:
                plan[:h - i], plan[h:2 * h - i] = last[i:h], last[h + i:]
        return plan

    def fallback_input(self, robot: int) -> tuple[float, float]:
        """The next input of the robot's last plan, or standstill once it is used up."""
        plan = self.fallback_plan(robot)
        return float(plan[0]), float(plan[self.plan_len // 2])

    def advance(self, controls: Mapping[int, Control]) -> TickRecord:
        """Apply tick k's controls (a missing or stale one gets the fallback) and step to k + 1.

        Returns the record of tick k: its errors and poses, the inputs applied over
        [k, k + 1), and which of them were the fallback.
        """
        sc, m = self.scenario, self.scenario.robots
        ref = sc.reference.poses(self.t)
        e_t, e_f, slots = formation_metrics(self.poses, sc.offsets, ref, sc.neighbours)
        distances = self.distances()
        separation, clearance = self.safety.measure(self.tick, self.t, self.poses, distances)
        contacts = self.safety.onsets_now
        poses = self.poses.copy()
        fresh = {j: c for j, c in controls.items() if c.tick == self.tick}
        plans = np.array([fresh[j].plan if j in fresh else self.fallback_plan(j) for j in range(m)])
        closed_loop_cost, prediction_error = self.evaluate(poses, plans, fresh, distances)
        gaps = (math.nan,) * 3
        if self.gaps is not None and sc.gap_every and self.tick % sc.gap_every == 0:
            gaps = self.gaps.measure(self.tick, poses, plans, self.speeds)
        h = self.plan_len // 2
        commanded = plans[:, [0, h]]
        inputs, realised = self.actuators.apply(commanded)
        fell_back = np.array([j not in fresh for j in range(m)], np.int64)
        for j in range(m):
            if j in fresh:
                self.last_plan[j] = (self.tick, fresh[j].plan)
            self.poses[j] = model_step(self.poses[j], realised[j, 0], realised[j, 1], sc.dt)
            self.poses[j] += self.process_noise.of(j, self.tick)
        self.speeds = realised[:, 0].copy()
        record = TickRecord(self.tick, self.t, e_t, e_f, closed_loop_cost, prediction_error, *gaps, separation,
                            clearance, contacts, slots, ref, poses, inputs, commanded, fell_back)
        self.fallback_ticks += fell_back
        self.tick += 1
        return record

    def disturbances(self) -> dict | None:
        """summary.json's `plant`: the settings and the noise each robot really got (RMS)."""
        if not self.scenario.plant.active:
            return None
        return {**self.actuators.settings(), "process_noise_rms": self.process_noise.rms(),
                "measurement_noise_rms": self.measurement_noise.rms()}

    def evaluate(self, poses, plans, fresh, distances) -> tuple[float, np.ndarray]:
        """The tick's closed-loop cost and per-link prediction errors (see TickRecord), from
        the tick's poses and their pair distances."""
        sc = self.scenario
        mpc = sc.mpc
        ref = sc.reference.poses(self.t + self.horizon_times)
        tracks, owner = sensing_tracks(poses, self.speeds, sc.neighbours, sc.safety, mpc.horizon, mpc.prediction_dt,
                                       distances)
        costs, states = costs_of_followed_plans(poses, plans, ref, sc.offsets, sc.neighbours, *self.weights,
                                                mpc.prediction_dt, sc.safety, tracks, owner)
        errors = np.full(len(self.links), np.nan)
        known = [n for n, (_, j) in enumerate(self.links) if j in fresh]
        if known:  # each link's mean distance between what j predicted of i and i's own plan (NaN: no prediction)
            predicted = np.array([fresh[self.links[n][1]].predictions[self.link_slot[n]] for n in known])
            own = states[self.link_sender[known], :, :2]
            errors[known] = np.hypot(predicted[..., 0] - own[..., 0], predicted[..., 1] - own[..., 1]).mean(axis=1)
        return float(costs.sum()), errors
