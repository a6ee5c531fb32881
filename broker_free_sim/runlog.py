"""What a run leaves behind: metrics.csv (a row per tick) and summary.json. Shared by both runtimes."""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np

from broker_free_sim import NUMERICS
from broker_free_sim.completion import completion
from broker_free_sim.messages import LINK_COUNTS, TIME_SPLIT, TickRecord
from broker_free_sim.scenario import Scenario


class RunLog:
    """Per-tick rows: the state at tick k, the inputs applied over [k, k+1), the errors at k.

    With `stream_to`, rows are also appended to that CSV as they come (flushed about once
    a second), so a run that is killed still leaves the ticks it completed.
    """

    def __init__(self, scenario: Scenario, stream_to: Path | None = None):
        self.scenario = scenario
        self.rows: list[list[float]] = []
        self.link_errors: list[np.ndarray] = []  # per tick: prediction_error of each link, TickRecord' order
        self.slot_errors: list[np.ndarray] = []  # per tick: each robot's distance from its slot
        m = scenario.robots
        self.header = list(TICK_COLUMNS) + [
            f"{name}_{j}" for j in range(m) for name in ("x", "y", "theta", "v", "omega")]
        self._stream = self._writer = None
        self._flushed = 0.0
        if stream_to is not None:
            stream_to.parent.mkdir(parents=True, exist_ok=True)
            self._stream = open(stream_to, "w", newline="")
            self._writer = csv.writer(self._stream)
            self._writer.writerow(self.header)

    def add(self, metrics: TickRecord) -> None:
        """The row of one tick's record (the plant's TickRecord)."""
        per_robot = np.column_stack([metrics.poses, metrics.inputs]).ravel().tolist()
        maybe = [None if math.isnan(g) else g for g in (metrics.optimality_gap, metrics.potential_gap, metrics.nash_gap,
                                                        metrics.min_separation, metrics.min_clearance)]
        row = [metrics.tick, metrics.t, metrics.e_T, metrics.e_F, metrics.closed_loop_cost,
               _nanmean(metrics.prediction_error), *maybe] + per_robot
        self.rows.append(row)
        self.link_errors.append(metrics.prediction_error)
        self.slot_errors.append(np.asarray(metrics.slot_error, float))
        if self._writer is not None:
            self._writer.writerow(_csv_row(row))
            if time.monotonic() - self._flushed > 1.0:
                self._stream.flush()
                self._flushed = time.monotonic()

    def save(self, path: Path) -> None:
        """metrics.csv at `path`: finish the streamed file, or write it whole."""
        if self._stream is not None:
            self._stream.close()
            self._stream = self._writer = None
        else:
            self.write_csv(path)

    def column(self, name: str) -> np.ndarray:
        i = self.header.index(name)
        return np.array([np.nan if r[i] is None else r[i] for r in self.rows], dtype=float)

    def write_csv(self, path: Path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(self.header)
            for r in self.rows:
                w.writerow(_csv_row(r))

    def stats(self, name: str) -> dict:
        """{initial, max, mean_last_half, final} of a column over the ticks that have it;
        mean_last_half over those in the second half of the run. None where no tick has it:
        prediction_error is NaN where nothing was predicted (e.g. every neighbour's plan aged
        out under total loss), and a mean over the first second must not pass for the run's."""
        x = self.column(name)
        half = x[len(x) // 2:]
        x, half = x[~np.isnan(x)], half[~np.isnan(half)]
        if x.size == 0:
            return {"initial": None, "max": None, "mean_last_half": None, "final": None}
        return {"initial": float(x[0]), "max": float(x.max()),
                "mean_last_half": float(half.mean()) if half.size else None, "final": float(x[-1])}

    def completion(self) -> dict:
        """summary.json's `completion` (broker_free_sim/completion.py): whether and when every
        robot reached its slot, and the time the team stood deadlocked."""
        m = self.scenario.robots
        per_robot = lambda name: np.column_stack([self.column(f"{name}_{j}") for j in range(m)]) if self.rows \
            else np.zeros((0, m))
        poses = np.stack([per_robot("x"), per_robot("y")], axis=-1)
        return completion(np.array(self.slot_errors).reshape(-1, m), poses, per_robot("v"), self.scenario)

    def gap_stats(self, name: str) -> dict:
        """{median, p95, max, median_after_3s} of a gap over the ticks that measured it (None: none did)."""
        x, t = self.column(name), self.column("t")
        have = ~np.isnan(x)
        x, after = x[have], x[have & (t >= 3.0)]
        if x.size == 0:
            return {"median": None, "p95": None, "max": None, "median_after_3s": None, "measured": 0}
        return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "max": float(x.max()),
                "median_after_3s": float(np.median(after)) if after.size else None, "measured": int(x.size)}

    def link_prediction_errors(self) -> dict:
        """Per link "i->j": the mean over the ticks of its prediction error, in metres."""
        links = [(i, j) for j, nb in enumerate(self.scenario.neighbours) for i in nb]
        errors = np.array(self.link_errors, float).reshape(len(self.link_errors), len(links))  # a team of one: no links
        return {f"{i}->{j}": _nanmean(errors[:, n]) for n, (i, j) in sorted(enumerate(links), key=lambda e: e[1])}


TICK_COLUMNS = ("tick", "t", "e_T", "e_F", "closed_loop_cost", "prediction_error", "optimality_gap", "potential_gap",
                "nash_gap", "min_separation", "min_clearance")
GAPS = ("optimality_gap", "potential_gap", "nash_gap")


def _nanmean(x) -> float | None:
    x = np.asarray(x, float)
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else None


def _csv_row(r) -> list:
    return [r[0]] + ["" if x is None else repr(float(x)) for x in r[1:]]  # repr: an exact round trip; "": none


def percentiles_ms(seconds) -> dict:
    s = np.asarray(seconds, dtype=float) * 1e3
    if s.size == 0:
        return {"median": None, "p95": None}
    return {"median": float(np.median(s)), "p95": float(np.percentile(s, 95))}


def summary(log: RunLog, runtime: str, wall_time_s: float, step_times_s, **extra) -> dict:
    sc = log.scenario
    ticks = len(log.rows)
    simulated = ticks * sc.dt
    out = {
        "scenario": sc.name, "seed": sc.seed, "runtime": runtime, "mode": sc.network.mode,
        "numerics": NUMERICS,  # which draws and arithmetic made these figures (docs/numerics.md)
        "robots": sc.robots, "ticks": ticks, "duration_s": simulated,
        "particles": sc.swarm.particles,  # `generations`: what the agents ran (below), not the setting
        "wall_time_s": wall_time_s,
        "real_time_factor": simulated / wall_time_s if wall_time_s > 0 else None,
        "step_time_ms": percentiles_ms(step_times_s),
        "controller": sc.controller, "exchange_every": sc.swarm.exchange_every,
        "tracking_error": log.stats("e_T"), "formation_error": log.stats("e_F"),
        "closed_loop_cost": log.stats("closed_loop_cost"),
        "prediction_error": {**log.stats("prediction_error"), "links": log.link_prediction_errors()},
        "completion": log.completion(),
    }
    if sc.gap_every:
        out["gap_every"] = sc.gap_every
        out.update({name: log.gap_stats(name) for name in GAPS})
    if not sc.network.faults.is_null:
        out["faults"] = sc.network.faults.to_dict()
    out.update({k: v for k, v in extra.items() if v is not None})  # None: not this kind of run
    return out


def safety_summary(meter, scenario) -> dict | None:
    """summary.json's `safety` (broker_free_sim/safety.py SafetyMeter), for a run with bodies
    or obstacles; its settings beside."""
    if not scenario.safety.measured:
        return None
    return {**meter.summary(scenario.dt), "settings": scenario.safety.to_dict()}


def write_outputs(out_dir: Path, log: RunLog, summary_dict: dict) -> None:
    """metrics.csv, summary.json, and scenario.json (the validated tables, overrides applied:
    `scenario.from_dict(json.load(f))` rebuilds the run's scenario)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log.save(out_dir / "metrics.csv")
    (out_dir / "scenario.json").write_text(json.dumps(log.scenario.source, indent=2) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(summary_dict, indent=2) + "\n")


class TelemetryLog:
    """Aggregates agents' telemetry: time split per step, generations run, and message
    counts per link."""

    def __init__(self, generations: int | None = None):
        """generations: the swarm's G, to count the ticks a compute budget stopped it short
        of (None: a controller without generations)."""
        self.planned = generations
        self.times: dict[str, list[float]] = {name: [] for name in TIME_SPLIT}  # per agent and tick
        self.iterations: list[int] = []  # per agent and tick
        self.sent = 0
        self.rejected = 0
        self.link_counts: dict[tuple, np.ndarray] = {}  # (robot, its senders) -> counts (LINK_COUNTS, senders)
        self.max_age: dict[tuple, np.ndarray] = {}  # the same -> the oldest plan it used of each sender, ticks
        self.sent_by: dict[int, int] = {}  # robot -> best messages it published
        self.ticks_seen: dict[int, int] = {}  # robot -> last tick reported
        self.peak_rss_mb: dict[int, float] = {}  # robot -> its agent process's peak memory (distributed)
        self.own_share_mb: dict[int, dict] = {}  # robot -> its agent's USS and PSS at the last tick (distributed)

    def add(self, tel) -> None:
        for name, values in self.times.items():
            values.append(getattr(tel, name))
        self.iterations.append(int(tel.iterations))
        self.sent += int(tel.sent)
        self.sent_by[tel.robot] = self.sent_by.get(tel.robot, 0) + int(tel.sent)
        self.rejected += int(tel.rejected)
        self.ticks_seen[tel.robot] = max(tel.tick, self.ticks_seen.get(tel.robot, -1))
        if tel.peak_rss_mb:
            self.peak_rss_mb[tel.robot] = max(tel.peak_rss_mb, self.peak_rss_mb.get(tel.robot, 0.0))
        if not math.isnan(tel.pss_mb):
            self.own_share_mb[tel.robot] = {"uss": round(tel.uss_mb, 1), "pss": round(tel.pss_mb, 1)}
        key = (tel.robot, tuple(tel.neighbours.tolist()))  # its senders, in the order its counts come
        counts = np.array([getattr(tel, name) for name in LINK_COUNTS], np.int64).reshape(len(LINK_COUNTS), -1)
        held = self.link_counts.get(key)
        if held is None:
            self.link_counts[key] = counts
            self.max_age[key] = np.maximum(np.asarray(tel.age, np.int64), 0)
        else:
            held += counts
            np.maximum(self.max_age[key], tel.age, out=self.max_age[key])  # ticks, of the plan used

    @property
    def links(self) -> dict[str, dict[str, int]]:
        """Per link 'sender->receiver': its counts (LINK_COUNTS) and max_age."""
        out: dict[str, dict[str, int]] = {}
        for (robot, senders), counts in self.link_counts.items():
            ages = self.max_age[(robot, senders)]
            for k, sender in enumerate(senders):
                link = out.setdefault(f"{sender}->{robot}", dict.fromkeys(LINK_COUNTS + ("max_age",), 0))
                for n, name in enumerate(LINK_COUNTS):
                    link[name] += int(counts[n, k])
                link["max_age"] = max(link["max_age"], int(ages[k]))
        return out

    def messages(self, duration_s: float, extra_rejected: int = 0) -> dict:
        """summary.json's `messages`: totals, and per link its counts and its mean offered
        load `kbit_s` (bytes x 8 / 1000 / the run's simulated seconds)."""
        links = self.links
        total = {"sent": self.sent}
        for name in LINK_COUNTS:
            total[name] = sum(link[name] for link in links.values())
        total["rejected"] = self.rejected + extra_rejected
        links = {name: {"sent": self.sent_by.get(int(name.split("->")[0]), 0), **c,
                        "kbit_s": 8e-3 * c["bytes"] / duration_s if duration_s > 0 else None}
                 for name, c in sorted(links.items())}
        return {**total, "links": links}

    def generations(self) -> dict | None:
        """Generations run per agent and tick {mean, min, max}, and `budget_stops`: the
        agent-ticks a compute budget stopped short of G (None without a swarm)."""
        if self.planned is None or not self.iterations:
            return None
        x = np.asarray(self.iterations)
        return {"mean": float(x.mean()), "min": int(x.min()), "max": int(x.max()),
                "budget_stops": int((x < self.planned).sum())}
