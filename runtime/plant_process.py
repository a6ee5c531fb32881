"""The plant as its own process: publish every robot's state, wait for their controls,
advance the plant, publish the tick's record; write the run's outputs.

`sync` and `async` modes step as soon as every live agent's control of the tick is in
(at most `control_timeout`); a missing control gets the plant's fallback. In `realtime`
mode the plant keeps the wall clock and a control that misses its tick is a deadline miss.
"""

from __future__ import annotations

import time
from pathlib import Path

from agents.gaps import gap_meter
from broker_free_sim.faults import FailureSchedule
from broker_free_sim.messages import Control, Telemetry
from broker_free_sim.plant import Plant
from broker_free_sim.runlog import RunLog, TelemetryLog, percentiles_ms, safety_summary, summary, write_outputs
from runtime import liveliness
from runtime.cli import Progress
from runtime.groups import groups_of, role_of
from runtime.memory import own_share_mb, peak_rss_mb
from runtime.node import Liveliness, Message, Node, log
from runtime.trace import PlantTrace


class PlantProcess:
    def __init__(self, node: Node, out_dir: Path, supervisor=None, trace: bool = True):
        """supervisor: a Connection to the launcher, which carries out kills and restarts;
        trace: write the plant's trace (runtime/trace.py)."""
        sc = node.scenario
        self.node, self.scenario = node, sc
        self.plant = Plant(sc, gap_meter(sc))  # gaps: measured here, between ticks
        self.log = RunLog(sc, stream_to=out_dir / "metrics.csv")
        self.telemetry = TelemetryLog(sc.rounds)
        self.controls: dict[int, Control] = {}
        self.step_times: list[float] = []
        self.realtime = sc.network.mode == "realtime"
        self.period = sc.network.tick_period(sc.dt)
        self.t_start = 0.0
        self.deadline_misses = 0
        self.supervisor = supervisor
        self.failures = FailureSchedule(sc.network)
        self.running = False  # from tick 0 on, agents that come and go are agent events
        self.trace = PlantTrace(out_dir, sc, node.run_id) if trace else None  # the controls applied, tick by tick
        # robots held by a process of several agents, and that process's token; every robot's process
        self.grouped = {j: liveliness.process(role_of(g)) for g in groups_of(sc) if len(g) > 1 for j in g}
        self.role = {j: role_of(g) for g in groups_of(sc) for j in g}

    def take_in(self, ev) -> None:
        """Controls (the newest per robot) and telemetry; an agent that joins or is lost
        while the run goes on is an agent event."""
        if isinstance(ev, Message):
            msg = ev.msg
            if isinstance(msg, Control):
                held = self.controls.get(msg.robot)
                if held is None or msg.tick >= held.tick:
                    self.controls[msg.robot] = msg
            elif isinstance(msg, Telemetry):
                self.telemetry.add(msg)
        elif isinstance(ev, Liveliness) and self.running and (robot := liveliness.robot_of(ev.name)) is not None:
            self.failures.note(robot, "joined" if ev.alive else "lost", self.plant.tick, self.plant.t)

    def up(self, j: int, tick: int) -> bool:
        """Whether robot j's agent takes part in `tick`: alone in its process, its token is up;
        in a process of several, that process's is and the schedule has the robot up (the
        process carries out its robots' failures between two ticks)."""
        alive = self.node.alive
        if j not in self.grouped:
            return liveliness.agent(j) in alive
        return self.grouped[j] in alive and not self.failures.down_at(j, tick * self.scenario.dt)

    def ready(self, j: int, tick: int) -> bool:
        """Whether robot j's agent has found its peers and takes part in `tick`."""
        if j not in self.grouped:
            return liveliness.agent_ready(j) in self.node.alive
        return liveliness.ready(self.grouped[j]) in self.node.alive and self.up(j, tick)

    def missing_controls(self, tick: int, robots) -> list[int]:
        """Of `robots` (those ready when the tick's state went out), the live ones whose
        control of `tick` has not come in."""
        return [j for j in robots if self.up(j, tick)
                and (self.controls.get(j) is None or self.controls[j].tick != tick)]

    def fail(self, what: str, robot: int) -> bool:
        """A scheduled kill or restart. Of an agent alone in its process, the launcher
        carries it out; a kill is waited for (the launcher says when the process is gone),
        so that it takes effect between two ticks, as in-process: the agent never sees the
        state of the tick it dies at, and its trace holds every tick it took part in. A
        process of several agents carries out its robots' own, by the schedule."""
        if robot in self.grouped:
            return True
        if self.supervisor is None:
            log.warning("cannot %s agent %d: no launcher (roles started by hand)", what, robot)
            return False
        self.supervisor.send((what, robot))
        if what == "kill" and self.supervisor.poll(10.0):
            self.supervisor.recv()
        return True

    def tick(self):
        node, plant, k = self.node, self.plant, self.plant.tick
        self.failures.run(k, plant.t, self.fail)
        if self.realtime:  # tick k starts at t_start + k period
            node.take_until(self.take_in, deadline=self.t_start + k * self.period)
        t0 = time.monotonic()
        # the robots whose control of this tick the plant waits for: those ready as its state goes out
        awaited = [j for j in range(self.scenario.robots) if self.ready(j, k)]
        for s in plant.states():
            node.publish(s)
        deadline = t0 + (self.period if self.realtime else self.scenario.network.control_timeout)
        node.take_until(self.take_in, lambda: not self.missing_controls(k, awaited), deadline, block_on="control/*")
        if self.realtime:
            self.deadline_misses += len(self.missing_controls(k, awaited))
        record = plant.advance(self.controls)
        node.publish(record)
        if self.trace is not None:
            self.trace.tick_done(record, self.controls, self.failures.events)
        self.log.add(record)
        self.step_times.append(time.monotonic() - t0)
        return record

    def collect_last_telemetry(self, wait_s: float = 1.0) -> None:
        """The agents report a tick's telemetry after its control: give them a moment."""
        last = self.plant.tick - 1
        self.node.take_until(self.take_in, lambda: all(
            self.telemetry.ticks_seen.get(j, -1) >= last for j in range(self.scenario.robots)
            if self.up(j, last)), time.monotonic() + wait_s)

    def summary(self, wall_s: float) -> dict:
        t = self.telemetry
        step = percentiles_ms(self.step_times)
        for name, values in t.times.items():  # compute, wait, publish, decode: per agent and tick
            step[name.removesuffix("_s")] = percentiles_ms(values)
        return summary(self.log, "distributed", wall_s, self.step_times, step_time_ms=step,
                       messages=t.messages(self.plant.t, self.node.rejects.count), generations=t.generations(),
                       fallback_ticks=int(self.plant.fallback_ticks.sum()),
                       safety=safety_summary(self.plant.safety, self.scenario), plant=self.plant.disturbances(),
                       peak_rss_mb={"plant": round(peak_rss_mb(), 1),
                                    **{self.role[j]: round(mb, 1) for j, mb in sorted(t.peak_rss_mb.items())}},
                       own_share_mb={"plant": own_share_mb(),
                                     **{self.role[j]: share for j, share in sorted(t.own_share_mb.items())}},
                       deadline_misses=self.deadline_misses, agent_events=self.failures.events,
                       authenticated=self.node.authenticated)


def run_plant(scenario, run_id: str, listen, connect, out_dir: Path, ready_timeout: float,
              quiet: bool = False, expect_logger: bool = False, supervisor=None, credentials=None,
              trace: bool = True) -> int:
    """Returns 0 when the run completed; Shutdown propagates after the outputs are written."""
    with Node(scenario, run_id, listen, connect, credentials) as node:
        proc = PlantProcess(node, out_dir, supervisor, trace)
        bus = node.bus
        bus.subscribe("control/*")
        bus.subscribe("telemetry/*")
        bus.watch_alive(liveliness.EVERY)
        bus.declare_alive(liveliness.PLANT)
        peers = ({liveliness.ready(proc.grouped[j]) if j in proc.grouped else liveliness.agent_ready(j)
                  for j in range(scenario.robots)} | ({liveliness.ready(liveliness.LOGGER)} if expect_logger else set()))
        progress = Progress(scenario.ticks, enabled=not quiet, label=f"{scenario.name} (distributed)")
        t0 = time.monotonic()
        try:
            node.wait_for_peers(peers, ready_timeout, proc.take_in)
            proc.running = True  # the joins before tick 0 are no events
            t0 = proc.t_start = time.monotonic()
            while not proc.plant.done:
                progress.tick(proc.tick())
            proc.collect_last_telemetry()
        finally:
            progress.close()
            if proc.trace is not None:
                proc.trace.close()
            write_outputs(out_dir, proc.log, proc.summary(time.monotonic() - t0))
    return 0
