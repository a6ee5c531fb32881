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

from agents.controller import implementation
from agents.team import Team, link_counts, make_team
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


class InProcessExchange:
    """The in-process runtime's exchange (agents/team.py Exchange): a best goes to each of
    its receivers' inboxes, sent at its round's simulated time with its size on the wire,
    and a robot's take hands over what has arrived by its own round's time. The links a
    team holds in memory never come here. A killed robot's inbox hears nothing."""

    def __init__(self, run: "InProcessRun"):
        self.run = run

    def publish(self, best) -> None:
        run = self.run
        size, sent = wire_size(best), run.timing.round_time(best.robot, best.tick, best.generation)
        for r in run.listeners[best.robot]:
            if run.team.active[r]:  # a killed agent's process hears nothing
                run.inbox[r].offer(best, size, sent)

    def take(self, robot: int, stamp) -> list:
        return self.run.inbox[robot].take(stamp, self.run.timing.round_time(robot, *stamp))

    def record(self, best) -> None:
        self.run.bus.publish(best)

    @property
    def records(self) -> bool:
        """Whether anyone on the bus reads the bests `record` publishes (the recorder, a test)."""
        return self.run.bus.heard("best/0")


class InProcessRun:
    def __init__(self, scenario: Scenario, bus: LocalBus | None = None, stream_to: Path | None = None,
                 trace_to: Path | None = None, team: Team | None = None):
        """trace_to: a run folder to write the run's trace into, as a distributed run does
        (runtime/trace.py): the sync model's own exchange, to set beside a real run's.
        team: the robots' team (agents/team.py; default: make_team of every robot)."""
        net = scenario.network
        if net.mode != "sync":
            raise ValueError(f"{net.mode} mode runs on the wall clock: use the distributed runtime")
        if (why := central_faults(scenario)) is not None:
            raise ValueError(why)
        self.scenario = scenario
        self.bus = bus or LocalBus()
        self.plant = Plant(scenario, gap_meter(scenario))
        # a centralised controller plans for the whole team; a distributed one is one agent per robot
        self.central = None if scenario.distributed else implementation(scenario.controller)(scenario,
                                                                                               scenario.controller)
        robots = range(scenario.robots) if self.central is None else ()
        self.team = team if team is not None else make_team(scenario, robots)
        self.log = RunLog(scenario, stream_to)
        self.step_times: list[float] = []
        self.timing = Timing(scenario)
        self.staleness = staleness_for(scenario)  # a recorded network's receive rule, built once for every inbox
        self.inbox = [self.new_inbox(j) for j in self.team.robots]
        self.listeners = [self.team.listeners(j) for j in range(scenario.robots)]  # of robot j's bests, via the inboxes
        self.exchange = InProcessExchange(self)
        self.states: dict = {}
        self.controls: dict = {}
        self.bus.subscribe("state/*", lambda s: self.states.__setitem__(s.robot, s))
        self.bus.subscribe("control/*", lambda c: self.controls.__setitem__(c.robot, c))
        self.telemetry = TelemetryLog(scenario.rounds if scenario.distributed else None)
        self.bus.subscribe("telemetry/*", self.telemetry.add)
        self.failures = FailureSchedule(net)
        self.plant_trace = None
        if trace_to is not None:
            trace.clear(trace_to)
            self.team.trace = trace.TeamTrace(self.team, trace_to, scenario, "inprocess", per_robot=True)
            self.plant_trace = trace.PlantTrace(trace_to, scenario, "inprocess")

    @property
    def agents(self) -> list:
        """Each robot's controller, by robot."""
        return self.team.controllers if self.central is None else []

    def new_inbox(self, j: int) -> Inbox:
        """Robot j's inbox of the bests it hears through the exchange (the links its team
        does not hold in memory)."""
        return Inbox(j, self.team.exchanged(j), self.timing, link_model(self.scenario.network.faults, self.scenario.seed),
                     self.staleness)

    def fail(self, what: str, j: int) -> bool:
        """A killed agent stops taking part; a restarted one comes back as a fresh agent
        (cold swarm, sequence numbers from the start). Whether anything changed."""
        team = self.team
        if what == "kill" and team.active[j]:
            team.kill(j)
            return True
        if what == "restart" and not team.active[j]:
            team.restart(j)
            self.inbox[j] = self.new_inbox(j)  # a new process: it heard nothing while it was gone
            if team.trace is not None:
                team.trace.restart(j)
            return True
        return False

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
            team = self.team
            controls = team.step({j: self.states[j] for j in team.robots}, self.exchange)
            if team.trace is not None:
                team.trace.tick_done(k)
            for j, control in sorted(controls.items()):
                bus.publish(control)
                bus.publish(Telemetry(**team.controller(j).report(k),
                                      **link_counts(team, j, self.inbox[j].take_counts())))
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
            if self.team.trace is not None:
                self.team.trace.close()
            if self.plant_trace is not None:
                self.plant_trace.close()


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
