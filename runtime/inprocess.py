"""The in-process runtime: every agent and the plant in one process, over a LocalBus.

The same messages flow as in the distributed runtime (state, best, control, telemetry,
metrics). The exchange runs in simulated time (`sync` mode, broker_free_sim/timing.py):
the agents' rounds in time order, each agent handed the bests that have arrived by its
round. Fast and deterministic: the reference the distributed runtime is compared against.
The wall-clock modes (async, realtime) need the distributed runtime.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from agents.controller import answered, create, implementation, run_steps
from agents.gaps import gap_meter
from broker_free_sim.bus import LocalBus
from broker_free_sim.codec import wire_size
from broker_free_sim.faults import FailureSchedule, link_model
from broker_free_sim.inbox import Inbox
from broker_free_sim.messages import Telemetry
from broker_free_sim.plant import Plant
from broker_free_sim.runlog import RunLog, TelemetryLog, safety_summary, summary, write_outputs
from broker_free_sim.scenario import Scenario
from broker_free_sim.timing import Timing
from runtime.cli import Progress, show_outputs
from runtime import trace
from runtime.link_trace import staleness_for
from runtime.memory import peak_rss_mb


def central_faults(sc) -> str | None:
    """Why the scenario cannot run (faults or failures on a team controller), or None."""
    net = sc.network
    if sc.distributed or not (net.kill or net.restart or not net.faults.is_null):
        return None
    return (f"controller {sc.controller}: one solver for the whole team has no links and no agents to fail; "
            "faults, --kill and --restart need a distributed controller (cpso, dmpc, ...)")


class InProcessRun:
    def __init__(self, scenario: Scenario, bus: LocalBus | None = None, stream_to: Path | None = None,
                 trace_to: Path | None = None):
        """trace_to: a run folder to write the run's trace into, as a distributed run does
        (runtime/trace.py): the sync model's own exchange, to set beside a real run's."""
        net = scenario.network
        if net.mode != "sync":
            raise ValueError(f"{net.mode} mode runs on the wall clock: use the distributed runtime")
        self.scenario = scenario
        self.bus = bus or LocalBus()
        self.plant = Plant(scenario, gap_meter(scenario))
        # a centralised controller plans for the whole team; a distributed one is one agent per robot
        self.central = None if scenario.distributed else implementation(scenario.controller)(scenario,
                                                                                               scenario.controller)
        self.agents = [create(scenario, j) for j in range(scenario.robots)] if self.central is None else []
        self.log = RunLog(scenario, stream_to)
        self.step_times: list[float] = []
        self.timing = Timing(scenario)
        self.staleness = staleness_for(scenario)  # a recorded network's receive rule, built once for every inbox
        self.inbox = [self.new_inbox(j) for j in range(len(self.agents))]
        if (why := central_faults(scenario)) is not None:
            raise ValueError(why)
        self.states: dict = {}
        self.controls: dict = {}
        self.receivers = [[j for j in range(scenario.robots) if i in scenario.neighbours[j]]
                          for i in range(scenario.robots)]  # of robot i's bests
        self.bus.subscribe("state/*", lambda s: self.states.__setitem__(s.robot, s))
        self.bus.subscribe("control/*", lambda c: self.controls.__setitem__(c.robot, c))
        self.telemetry = TelemetryLog(scenario.rounds if scenario.distributed else None)
        self.bus.subscribe("telemetry/*", self.telemetry.add)
        self.active = [True] * scenario.robots
        self.failures = FailureSchedule(net)
        self.trace_to = trace_to
        self.traces = [None] * len(self.agents)
        self.plant_trace = None
        if trace_to is not None:
            trace.clear(trace_to)
            self.traces = [self.new_trace(j) for j in range(len(self.agents))]
            self.plant_trace = trace.PlantTrace(trace_to, scenario, "inprocess")

    def new_trace(self, j: int):
        if self.trace_to is None:
            return None
        return trace.AgentTrace(self.trace_to, self.scenario, j, self.scenario.neighbours[j], "inprocess")

    def new_inbox(self, j: int) -> Inbox:
        return Inbox(j, self.scenario.neighbours[j], self.timing,
                     link_model(self.scenario.network.faults, self.scenario.seed), self.staleness)

    def round_time(self, best) -> int:
        """Simulated ns of the round in which `best` is published."""
        return self.timing.round_time(best.robot, best.tick, best.generation)

    def fail(self, what: str, j: int) -> bool:
        """A killed agent stops taking part; a restarted one comes back as a fresh agent
        (cold swarm, sequence numbers from the start). Whether anything changed."""
        if what == "kill" and self.active[j]:
            self.active[j] = False
            return True
        if what == "restart" and not self.active[j]:
            self.active[j], self.agents[j] = True, create(self.scenario, j)
            self.inbox[j] = self.new_inbox(j)  # a new process: it heard nothing while it was gone
            if self.traces[j] is not None:
                self.traces[j].close()
                self.traces[j] = self.new_trace(j)
            return True
        return False

    def exchange(self, bests: dict) -> dict:
        """One round time: hand every best of it to its receivers' inboxes (sent now, with its
        size on the wire) and publish it on the bus (the recorder), then give each agent
        what has arrived by then."""
        sent = {j: self.round_time(best) for j, best in bests.items()}
        for j, best in bests.items():
            size = wire_size(best)
            for r in self.receivers[j]:
                if self.active[r]:  # a killed agent's process hears nothing
                    self.inbox[r].offer(best, size, sent[j])
            self.bus.publish(best)
        taken = {j: self.inbox[j].take((best.tick, best.generation), sent[j]) if answered(best) else None
                 for j, best in bests.items()}
        if self.trace_to is not None:
            for j, best in bests.items():
                self.traces[j].round_done(best, taken[j])
        return taken

    def tick(self):
        """One control step of every robot, then one plant step; the tick's record."""
        t0 = time.perf_counter()
        bus, plant, k = self.bus, self.plant, self.plant.tick
        self.failures.run(k, plant.t, self.fail)
        for s in plant.states():
            bus.publish(s)
        if self.central is not None:
            self.central_step(k)
        else:
            steps = {j: a.control_step(self.states[j]) for j, a in enumerate(self.agents) if self.active[j]}
            order = None if self.timing.lockstep else self.round_time  # equal paces: every round at once
            for j, control in run_steps(steps, self.exchange, order).items():
                if self.traces[j] is not None:
                    self.traces[j].tick_done()
                bus.publish(control)
                bus.publish(Telemetry(**self.agents[j].report(k), **self.inbox[j].take_counts()))
        record = plant.advance(self.controls)
        if self.plant_trace is not None:
            self.plant_trace.tick_done(record, self.controls, self.failures.events)
        bus.publish(record)
        self.log.add(record)
        self.step_times.append(time.perf_counter() - t0)
        return record

    def central_step(self, k: int) -> None:
        """A centralised controller's step: one joint plan from every robot's state; a
        control and the solver's telemetry per robot."""
        poses = np.array([self.states[j].pose for j in range(self.scenario.robots)])
        for msg in self.central.team_step(k, poses, self.plant.speeds):
            self.bus.publish(msg)

    def run(self, progress: Progress | None = None) -> None:
        try:
            while not self.plant.done:
                record = self.tick()
                if progress:
                    progress.tick(record)
        finally:
            for t in [*self.traces, self.plant_trace]:
                if t is not None:
                    t.close()


def run_inprocess(scenario: Scenario, out_dir: Path, quiet: bool = False, record: Path | None = None,
                  plots: bool = True, bag: Path | None = None) -> dict:
    """Run to the end (or to an interruption, which propagates after the outputs of the
    completed ticks are written); write metrics.csv (streamed), summary.json, the
    recording and plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    run = InProcessRun(scenario, stream_to=out_dir / "metrics.csv")
    from viz.bag import attach_bag  # a writer that writes nothing without a path
    bag_writer = attach_bag(run.bus, scenario, bag, run_id=f"{scenario.name}-seed{scenario.seed}-inprocess")
    recorder = None
    if record is not None:
        from viz.recorder import Recorder
        record.parent.mkdir(parents=True, exist_ok=True)
        recorder = Recorder(scenario, record, run_id=f"{scenario.name}-seed{scenario.seed}-inprocess")
        run.bus.subscribe("**", recorder.log_message)  # the same messages the logger process gets
    progress = Progress(scenario.ticks, enabled=not quiet, label=scenario.name)
    t0 = time.perf_counter()
    try:
        run.run(progress)
    finally:
        progress.close()
        result = summary(run.log, "inprocess", time.perf_counter() - t0, run.step_times,
                         messages=run.telemetry.messages(run.plant.t), generations=run.telemetry.generations(),
                         fallback_ticks=int(run.plant.fallback_ticks.sum()),
                         safety=safety_summary(run.plant.safety, scenario),
                         peak_rss_mb={"inprocess": round(peak_rss_mb(), 1)}, plant=run.plant.disturbances(),
                         agent_events=run.failures.events)
        write_outputs(out_dir, run.log, result)
        bag_writer.close(result)
        if recorder is not None:
            for e in run.failures.events:
                recorder.warn(f"robot {e['robot']} {e['event']} at t = {e['t']:g} s", e["tick"])
            recorder.close(result)
    show_outputs(out_dir, result, quiet, plots)
    return result
