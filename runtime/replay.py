"""Rerun a distributed run in-process from its scenario.json and its trace (runtime/trace.py):
`launch.py --replay RUN_DIR`. Its metrics.csv is byte-identical to the real run's, in
every mode (sync, async, realtime), with faults, kills and restarts, for any distributed
controller.

The trace says what the clock decided; the seed decides the rest. The replay drives the
same controllers (agents/controller.py) and the same Plant as both runtimes, and at each
of robot j's exchange rounds hands it exactly the neighbours' bests the real agent was
handed, stops its rounds where the real one stopped (realtime's anytime stop), and
applies at each tick the controls the real plant applied. The order of the work is
demand-driven: a round runs once the bests it uses have been replayed, a tick's plant
step once its applied controls have: the real run's causality, not its wall clock.

It checks itself: every best's and every applied control's digest is compared with the
trace's, and the first that differs stops the replay (`Diverged`, naming robot, tick and
round). A trace that does not fit its scenario or this version is a `TraceError` naming
the first record that does not fit; a trace cut short (a killed run) replays up to its
last complete tick and says so.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.controller import create
from agents.gaps import gap_meter
from broker_free_sim import scenario as scenario_mod
from broker_free_sim.bus import LocalBus
from broker_free_sim.messages import Telemetry
from broker_free_sim.plant import Plant
from broker_free_sim.runlog import RunLog, TelemetryLog, safety_summary, summary, write_outputs
from broker_free_sim.scenario import ScenarioError
from runtime import trace as trace_mod
from runtime.cli import Progress, show_outputs
from runtime.trace import NONE, TraceError, best_digest, control_digest


class Diverged(RuntimeError):
    """The replay did not reproduce a best or a control of the real run."""


@dataclass
class Life:
    """One agent process's life, replayed: its trace rows and where it is in them."""

    robot: int
    stream: trace_mod.Stream
    row: int = 0  # the next row to replay
    controller: object = None
    step: object = None  # the running control step (a generator), or None between ticks
    pending: object = None  # the best it published last and whose round's take is due
    tick_rows: dict = field(default_factory=dict)  # tick -> (first row, end row)

    def name(self, i: int | None = None) -> str:
        i = self.row if i is None else i
        c = self.stream.columns
        where = f" (tick {c['tick'][i]}, round {c['round'][i]})" if i < self.stream.rows else ""
        return f"{self.stream.label} row {i}{where}"

    @property
    def done(self) -> bool:
        return self.row >= self.stream.rows and self.step is None


def _check_meta(stream: trace_mod.Stream, sc, what: str) -> None:
    meta, name = stream.meta, stream.label
    expect = {"version": str(trace_mod.VERSION), "scenario": trace_mod.scenario_digest(sc),
              "code": trace_mod.code_digest()}
    why = {"version": "written by another version of the trace format",
           "scenario": "written for another scenario than this scenario.json (edited, or another run's)",
           "code": "written by another version of the controllers or the plant (agents/, broker_free_sim/)"}
    for key, value in expect.items():
        if meta.get(key) != value:
            raise TraceError(f"{name}: {why[key]}: {key} {meta.get(key)!r}, this one {value!r}")
    if what == "agent":
        robot = int(meta["robot"])
        if not 0 <= robot < sc.robots:
            raise TraceError(f"{name}: robot {robot} is not in this scenario of {sc.robots} robots")
        if json.loads(meta["neighbours"]) != list(sc.neighbours[robot]):
            raise TraceError(f"{name}: neighbours {meta['neighbours']} are not robot {robot}'s in scenario.json "
                             f"({list(sc.neighbours[robot])})")


def _index_ticks(life: Life, sc, rounds: int) -> None:
    """Rows by tick, and the rows' own consistency: ticks rise, rounds rise within a tick,
    each tick ends with its final round (the last tick of a cut-short stream may not)."""
    c, n = life.stream.columns, life.stream.rows
    ticks, rnds, final = c["tick"], c["round"], c["final"]
    start, last_tick = 0, -1
    for i in range(n):
        k, r = int(ticks[i]), int(rnds[i])
        if not 0 <= k < sc.ticks or not 0 <= r <= rounds:
            raise TraceError(f"{life.name(i)}: outside the scenario (ticks 0..{sc.ticks - 1}, rounds 0..{rounds})")
        first = i == start
        if first and r != 0:
            raise TraceError(f"{life.name(i)}: a tick's first round is 0")
        if not first and r <= rnds[i - 1]:
            raise TraceError(f"{life.name(i)}: rounds of a tick rise")
        if first and k <= last_tick:
            raise TraceError(f"{life.name(i)}: ticks rise")
        if not first and k != ticks[i - 1]:
            raise TraceError(f"{life.name(i)}: tick {ticks[i - 1]} ends without its final round")
        if final[i] or i == n - 1:
            life.tick_rows[k] = (start, i + 1)
            start, last_tick = i + 1, k
    ft, fr = c["from_tick"], c["from_round"]
    checks = (((ft < NONE) | (ft >= sc.ticks), f"from_tick outside -1..{sc.ticks - 1}"),
              ((fr < NONE) | (fr > rounds), f"from_round outside -1..{rounds}"),
              ((ft == NONE) != (fr == NONE), "from_tick and from_round: one is -1 (none), the other not"))
    for bad, why in checks:
        rows = np.flatnonzero(bad.any(axis=1)) if bad.size else []
        if len(rows):
            raise TraceError(f"{life.name(int(rows[0]))}: {why}")


class Replay:
    """The replay of one traced run (see the module docstring)."""

    def __init__(self, scenario, trace: trace_mod.Trace, bus: LocalBus | None = None,
                 stream_to: Path | None = None):
        sc = self.scenario = scenario
        if not sc.distributed:
            raise TraceError(f"controller {sc.controller} has no agents: nothing to replay")
        self.trace = trace
        _check_meta(trace.plant, sc, "plant")
        rounds = sc.rounds
        self.lives: list[Life] = []
        for robot, streams in sorted(trace.lives.items()):
            for s in streams:
                _check_meta(s, sc, "agent")
                life = Life(robot, s)
                _index_ticks(life, sc, rounds)
                if s.rows:
                    self.lives.append(life)
        self.ticks = self._plant_ticks()
        self.bus = bus or LocalBus()
        self.plant = Plant(sc, gap_meter(sc))
        self.log = RunLog(sc, stream_to)
        self.telemetry = TelemetryLog(sc.rounds)
        self.bus.subscribe("telemetry/*", self.telemetry.add)
        self.states: dict[int, list] = {}
        self.bests: dict[tuple[int, int, int], object] = {}  # (robot, tick, round) -> Best
        self.controls: dict[tuple[int, int], object] = {}  # (robot, tick) -> Control
        self.stopped_short: str | None = None  # why the replay ended before the trace's last tick

    def _plant_ticks(self) -> int:
        c, m = self.trace.plant.columns, self.scenario.robots
        for k in range(self.trace.plant.rows):
            if c["tick"][k] != k:
                raise TraceError(f"plant.arrows row {k}: tick {c['tick'][k]}, expected {k}")
            bad = [j for j in range(m) if c["applied"][k, j] not in (NONE, k)]
            if bad:
                raise TraceError(f"plant.arrows row {k}: robot {bad[0]}'s applied control is of tick "
                                 f"{c['applied'][k, bad[0]]}, not {k} or -1 (the fallback)")
        return self.trace.plant.rows

    # -- the agents ------------------------------------------------------------------
    def advance(self, life: Life) -> bool:
        """Replay as much of the life as is possible now; whether anything was."""
        moved = False
        while not life.done:
            if life.step is None:
                k = int(life.stream.columns["tick"][life.row])
                if k not in self.states:
                    return moved
                self.start_tick(life, k)
            elif not self.take(life):
                return moved
            moved = True
        return moved

    def start_tick(self, life: Life, k: int) -> None:
        if life.controller is None:  # a life's first tick: a fresh agent (a restart is a new process)
            life.controller = create(self.scenario, life.robot)
        first, end = life.tick_rows[k]
        last_round = int(life.stream.columns["round"][end - 1])
        calls = [0]

        def stop() -> bool:  # the real agent's anytime stop fell after this round
            calls[0] += 1
            return calls[0] >= last_round

        life.step = life.controller.control_step(self.states[k][life.robot], stop)
        self.published(life, next(life.step))

    def take(self, life: Life) -> bool:
        """Hand the pending round what the real agent was handed, if all of it has been replayed."""
        c, i = life.stream.columns, life.row
        if c["final"][i]:
            handed = None
        else:
            handed = []
            for k, nb in enumerate(life.controller.neighbours):
                t = int(c["from_tick"][i, k])
                if t == NONE:
                    continue
                best = self.bests.get((nb, t, int(c["from_round"][i, k])))
                if best is None:
                    return False
                if best.seq != c["from_seq"][i, k]:
                    raise TraceError(f"{life.name()}: robot {nb}'s best ({t}, {c['from_round'][i, k]}) has sequence "
                                     f"number {best.seq} in the replay, {c['from_seq'][i, k]} in the trace")
                handed.append(best)
        life.row += 1
        try:
            self.published(life, life.step.send(handed))
        except StopIteration as done:
            self.finished(life, done.value, i)
        return True

    def published(self, life: Life, best) -> None:
        c, i = life.stream.columns, life.row
        if i >= life.stream.rows or c["tick"][i] != best.tick or c["round"][i] != best.generation:
            raise Diverged(f"robot {life.robot}, tick {best.tick}: the replay published round {best.generation} where "
                           f"the trace has {life.name(i) if i < life.stream.rows else 'no more rows'}")
        if best_digest(best) != c["best"][i]:
            raise Diverged(f"robot {life.robot}, tick {best.tick}, round {best.generation}: the replayed best differs "
                           f"from the real run's ({life.name(i)})")
        self.bests[(best.robot, best.tick, best.generation)] = best
        self.bus.publish(best)

    def finished(self, life: Life, control, last_row: int) -> None:
        life.step = None
        self.controls[(life.robot, control.tick)] = control
        self.bus.publish(control)
        self.bus.publish(self.telemetry_of(life, control.tick))

    def telemetry_of(self, life: Life, tick: int) -> Telemetry:
        """The tick's Telemetry: the controller's report, with the real run's wall time of the
        step (its rounds' span) and the rounds that had nothing new per link."""
        first, end = life.tick_rows[tick]
        c = life.stream.columns
        report = life.controller.report(tick)
        nothing_new = (c["from_tick"][first:end - 1] == NONE).sum(axis=0).astype(np.int64)
        zeros = np.zeros(len(life.controller.neighbours), np.int64)
        return Telemetry(**report, agent_step_s=(int(c["wall_ns"][end - 1]) - int(c["wall_ns"][first])) * 1e-9,
                         neighbours=np.asarray(life.controller.neighbours, np.int64), received=zeros, dropped=zeros,
                         overflow=zeros, missed=nothing_new, bytes=zeros, bytes_received=zeros)

    # -- the plant -------------------------------------------------------------------
    def plant_step(self):
        """Tick k's plant step, once every control the real plant applied is in: its record, or None."""
        k, c = self.plant.tick, self.trace.plant.columns
        applied = {j: (j, k) for j in range(self.scenario.robots) if c["applied"][k, j] == k}
        if any(key not in self.controls for key in applied.values()):
            return None
        controls = {j: self.controls[key] for j, key in applied.items()}
        for j, control in controls.items():
            if control_digest(control) != c["control"][k, j]:
                raise Diverged(f"robot {j}, tick {k}: the replayed control differs from the one the real plant "
                               "applied (plant.arrows)")
        record = self.plant.advance(controls)
        self.bus.publish(record)
        self.log.add(record)
        for key in [key for key in self.controls if key[1] <= k - self.scenario.mpc.horizon]:
            del self.controls[key]  # older than any plan a fallback still follows: never needed again
        return record

    def publish_states(self) -> None:
        k = self.plant.tick
        self.states[k] = self.plant.states()
        for s in self.states[k]:
            self.bus.publish(s)

    # -- the run ---------------------------------------------------------------------
    def run(self, progress: Progress | None = None) -> None:
        while self.plant.tick < self.ticks:
            if self.plant.tick not in self.states:
                self.publish_states()
            moved = False
            for life in self.lives:
                moved |= self.advance(life)
            record = self.plant_step()
            if record is not None:
                if progress:
                    progress.tick(record)
                continue
            if not moved:
                self.stuck()
                return

    def stuck(self) -> None:
        """Nothing can go on: a cut-short trace ends here; otherwise the trace does not fit.
        The record named is the one that waits for the best furthest ahead of its own round:
        the others wait for it, in a chain."""
        k = self.plant.tick
        waits = []  # (how far ahead, life, what it waits for)
        for life in self.lives:
            if life.done or life.step is None:
                continue
            c, i = life.stream.columns, life.row
            for n, nb in enumerate(life.controller.neighbours):
                t, r = int(c["from_tick"][i, n]), int(c["from_round"][i, n])
                if t != NONE and (nb, t, r) not in self.bests:
                    ahead = (t - int(c["tick"][i]), r - int(c["round"][i]))
                    waits.append((ahead, life.name(), f"robot {nb}'s best ({t}, {r})", nb))
        if waits:
            _, name, missing, nb = max(waits, key=lambda w: w[0])
            if not self.trace.complete:
                self.stopped_short = (f"the trace was cut short (a killed run): replayed ticks 0..{k - 1}; "
                                      f"{name} uses {missing}, which the trace does not hold")
                return
            raise TraceError(f"{name}: uses {missing}, which robot {nb} had not published by then in the trace "
                             "(or never did)")
        waiting = [j for j in range(self.scenario.robots)
                   if self.trace.plant.columns["applied"][k, j] == k and (j, k) not in self.controls]
        if not self.trace.complete:
            self.stopped_short = f"the trace was cut short (a killed run): replayed ticks 0..{k - 1}"
            return
        raise TraceError(f"plant.arrows row {k}: applied robot {waiting[0]}'s control of tick {k}, which no agent life "
                         "in the trace computed")


def load_run(run_dir: Path):
    """The run's scenario (scenario.json) and trace; TraceError naming what is missing or wrong."""
    path = Path(run_dir) / "scenario.json"
    try:
        raw = json.loads(path.read_text())
    except OSError as e:
        raise TraceError(f"{path}: cannot read: {e.strerror}") from e
    except json.JSONDecodeError as e:
        raise TraceError(f"{path}: not JSON: {e}") from e
    try:
        sc = scenario_mod.from_dict(raw)
    except ScenarioError as e:
        raise TraceError(f"{path}: {e}") from e
    return sc, trace_mod.read(run_dir)


def run_replay(run_dir: Path, out_dir: Path, quiet: bool = False, record: Path | None = None,
               plots: bool = True) -> dict:
    """Replay the run in RUN_DIR into OUT_DIR (metrics.csv, summary.json, the recording and
    plots, like any run); summary.json's `replay` says how it went and whether its
    metrics.csv equals the real run's byte for byte."""
    sc, trace = load_run(run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    replay = Replay(sc, trace, stream_to=out_dir / "metrics.csv")
    recorder = None
    run_id = f"{sc.name}-seed{sc.seed}-replay"
    if record is not None:
        from viz.recorder import Recorder
        record.parent.mkdir(parents=True, exist_ok=True)
        recorder = Recorder(sc, record, run_id=run_id)
        replay.bus.subscribe("**", recorder.log_message)
    progress = Progress(replay.ticks, enabled=not quiet, label=f"{sc.name} (replay)")
    t0 = time.perf_counter()
    try:
        replay.run(progress)
    finally:
        progress.close()
        wall = time.perf_counter() - t0
        walls = trace.plant.columns["wall_ns"]
        real_wall = (int(walls[-1]) - int(walls[0])) * 1e-9 if len(walls) > 1 else None
        result = summary(replay.log, "replay", wall, [], messages=None, generations=replay.telemetry.generations(),
                         fallback_ticks=int(replay.plant.fallback_ticks.sum()),
                         safety=safety_summary(replay.plant.safety, sc), plant=replay.plant.disturbances())
        result["replay"] = {"of": str(run_dir), "ticks": len(replay.log.rows), "trace_ticks": replay.ticks,
                            "complete": trace.complete and replay.stopped_short is None,
                            "stopped_short": replay.stopped_short, "real_wall_time_s": real_wall,
                            "speedup": real_wall / wall if real_wall and wall > 0 else None,
                            "ignored": trace.ignored}
        from runtime.trace_stats import summarise  # noqa: PLC0415
        result["trace"] = summarise(trace, sc.rounds)
        write_outputs(out_dir, replay.log, result)
        result["replay"]["identical"] = same_metrics(Path(run_dir) / "metrics.csv", out_dir / "metrics.csv",
                                                     len(replay.log.rows))
        (out_dir / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
        if recorder is not None:
            recorder.close(result)
    show_outputs(out_dir, result, quiet, plots)
    return result


def same_metrics(real: Path, replayed: Path, ticks: int) -> bool | None:
    """Whether the replayed metrics.csv equals the real one's first `ticks` rows byte for
    byte (all of it, when the replay covered every tick); None without the real one."""
    try:
        real_lines = real.read_bytes().splitlines(keepends=True)
    except OSError:
        return None
    return replayed.read_bytes() == b"".join(real_lines[:ticks + 1])
