"""Link faults: delay, jitter, drops, Gilbert-Elliott burst loss, partitions, and the
link's capacity (bandwidth and queue).

The model is applied by the receiver of a robot-to-robot link (sender -> receiver) as each
"best" message comes off the transport: `FaultModel.decide(sender, receiver, seq, t)` says
whether the message is delivered and after what delay. Every draw is a function of (run
seed, link, message seq) only, so a fault pattern is the same in every runtime and run.
The bandwidth and queue are deterministic: `timing.Link` turns them, with the verdict,
into the message's arrival time.

Scenario form (every key optional; the defaults are no faults)::

    [network.faults]          # applies to every link
    delay = 0.002             # s, fixed
    jitter = 0.001            # s, added to the delay: see jitter_distribution
    jitter_distribution = "uniform"   # "uniform" on [0, jitter], "normal" |N(0, jitter)|,
                                      # "exponential" with mean jitter
    drop = 0.1                # independent loss probability per message (in the good state)
    burst = [0.05, 0.5]       # Gilbert-Elliott [p_enter, p_exit] per message; [] or omitted: none
    partitions = ["0,1|2@10-20"]

    [[network.links]]         # per-link override; unset keys inherit [network.faults]
    from = 0                  # sender robot id (0-based)
    to = 1                    # receiver robot id
    drop = 0.5                # any of delay, jitter, jitter_distribution, drop, burst, bandwidth,
                              # bandwidth_trace, queue

Capacity: `bandwidth` (kbit/s per directed link, 1 kbit = 1000 bits; default inf,
unlimited) and `queue` (messages that may wait for the link; default unlimited). A
message's transmission takes its bytes x 8 / bandwidth; messages wait first in first out
behind the ones the link is still sending; one that finds `queue` messages waiting is
dropped ("overflow"). Every transmitted message occupies the link, lost or not.
`bandwidth_trace = "FILE"` takes the capacity from a recorded Mahimahi trace instead
(capacity_trace.py; one table sets either it or `bandwidth`, and the one set nearer the
link wins); `link_schedule = "FILE"` ([network.faults] only) adds delay and loss that change
over time, per link (link_schedule.py). A relative FILE in a scenario file is read from that
file's folder.

Burst loss: a two-state chain per link that moves once per message (good -> bad with
p_enter, bad -> good with p_exit) before the message is judged; in the bad state every
message is lost ("burst"); in the good state it is lost with probability `drop` ("drop").
The chain starts good.

A partition "G|G|...@t0-t1" (G a comma-separated list of robot ids, t1 may be "inf")
cuts, for t0 <= t < t1 (t the simulated time of the message's tick), every link between
robots of different groups, in both directions. Links within a group, and every link of
a robot named in no group, are untouched. Robots may belong to one group only.

Command-line flags set these keys before validation (see runtime/cli.py), so a bad flag
is reported under its field.

Message seq: the sender numbers its messages 1, 2, 3, ...; message seq takes its draws
from position seq of its link's stream, whatever messages were seen before it. A seq not
greater than the last seen on the link is read as a restarted sender: the link starts a
new epoch with a fresh stream keyed (seed, sender, receiver, epoch) and a good chain (the
counters go on). A transport that reorders messages would therefore be read as restarts.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass

import numpy as np

from broker_free_sim.capacity_trace import CapacityTrace, read_trace
from broker_free_sim.link_schedule import LinkSchedule, LinkTimeline, read_schedule
from broker_free_sim.validation import ScenarioError, Table

JITTER_DISTRIBUTIONS = ("uniform", "normal", "exponential")
BLOCK = 1024  # messages drawn ahead at a time, per link
_DRAWS = 4  # uniforms per message: drop, burst chain, jitter a, jitter b (normal only)
_NUMBER = r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_WINDOW = re.compile(rf"\s*({_NUMBER})\s*-\s*({_NUMBER}|inf)\s*")
PARTITION_SYNTAX = "'G|G|...@t0-t1', G a comma-separated list of robot ids, e.g. '0,1|2@10-20'"


# ---------------------------------------------------------------- configuration


@dataclass(frozen=True)
class LinkParams:
    """The fault parameters of one link (times in s, probabilities per message)."""

    delay: float = 0.0
    jitter: float = 0.0
    jitter_distribution: str = "uniform"
    drop: float = 0.0
    burst: tuple[float, float] | None = None  # (p_enter, p_exit)
    bandwidth: float = math.inf  # kbit/s
    queue: int | None = None  # messages that may wait for the link (None: any number)
    bandwidth_trace: CapacityTrace | None = None  # the capacity from a trace (bandwidth is inf then)
    schedule: LinkTimeline | None = None  # delay and loss over time (FaultConfig.link attaches it)

    @property
    def is_null(self) -> bool:
        """Nothing happens on this link: no delay, no loss, no capacity limit."""
        return (self.delay == 0 and self.jitter == 0 and self.drop == 0
                and (self.burst is None or self.burst[0] == 0) and math.isinf(self.bandwidth)
                and self.bandwidth_trace is None and self.schedule is None)


@dataclass(frozen=True)
class Partition:
    """Links between robots of different groups are cut for t0 <= t < t1."""

    groups: tuple[tuple[int, ...], ...]
    t0: float
    t1: float

    def separates(self, a: int, b: int) -> bool:
        ga = gb = None
        for k, g in enumerate(self.groups):
            if a in g:
                ga = k
            if b in g:
                gb = k
        return ga is not None and gb is not None and ga != gb

    def cuts(self, sender: int, receiver: int, t: float) -> bool:
        return self.t0 <= t < self.t1 and self.separates(sender, receiver)

    def __str__(self) -> str:
        groups = "|".join(",".join(map(str, g)) for g in self.groups)
        return f"{groups}@{self.t0:g}-{self.t1:g}"


@dataclass(frozen=True)
class FaultConfig:
    """Every link's parameters: a default, per-link overrides, and the partitions."""

    default: LinkParams = LinkParams()
    links: tuple[tuple[int, int, LinkParams], ...] = ()  # (sender, receiver, params) overrides
    partitions: tuple[Partition, ...] = ()
    schedule: LinkSchedule | None = None  # delay and loss over time, per link

    def link(self, sender: int, receiver: int) -> LinkParams:
        """The effective parameters of sender -> receiver (its timeline of the schedule attached)."""
        params = self.default
        for s, r, p in self.links:
            if (s, r) == (sender, receiver):
                params = p
                break
        if self.schedule is None:
            return params
        return dataclasses.replace(params, schedule=self.schedule.of_link(sender, receiver))

    def cut_windows(self, sender: int, receiver: int) -> tuple[tuple[float, float], ...]:
        """The [t0, t1) windows in which sender -> receiver is cut by a partition."""
        return tuple((p.t0, p.t1) for p in self.partitions if p.separates(sender, receiver))

    @property
    def is_null(self) -> bool:
        """No fault at all: a runtime may skip the model."""
        return (self.default.is_null and not self.partitions and self.schedule is None
                and all(p.is_null for _, _, p in self.links))

    def to_dict(self) -> dict:
        """A plain form for summary.json, in the scenario's own keys (the files by their paths,
        named only where set)."""
        def params(p: LinkParams) -> dict:
            trace = {} if p.bandwidth_trace is None else {"bandwidth_trace": p.bandwidth_trace.path}
            return {"delay": p.delay, "jitter": p.jitter, "jitter_distribution": p.jitter_distribution,
                    "drop": p.drop, "burst": list(p.burst) if p.burst else [],
                    "bandwidth": None if math.isinf(p.bandwidth) else p.bandwidth,  # JSON has no inf
                    "queue": p.queue, **trace}
        schedule = {} if self.schedule is None else {"link_schedule": self.schedule.path}
        return {**params(self.default), "partitions": [str(p) for p in self.partitions], **schedule,
                "links": [{"from": s, "to": r, **params(p)} for s, r, p in self.links]}


def parse_faults(faults_table: dict | None, links_list: list | None, robots: int) -> FaultConfig:
    """Validate [network.faults] and [[network.links]] (raw TOML values) into a FaultConfig."""
    ft = Table({} if faults_table is None else faults_table, "network.faults")
    traces: dict[str, CapacityTrace] = {}  # each file read once, whatever the links that name it
    default = _link_params(ft, LinkParams(), traces)
    schedule_path = ft.get("link_schedule", "")
    if not isinstance(schedule_path, str):
        raise ScenarioError(ft.name("link_schedule"), schedule_path,
                            "the path of a link schedule CSV file (t_s,link,delay_ms,loss), or '' for none")
    schedule = read_schedule(schedule_path, robots, ft.name("link_schedule")) if schedule_path else None
    parts = ft.get("partitions", [])
    if not isinstance(parts, list):
        raise ScenarioError("network.faults.partitions", parts,
                                     f"a list of partition strings {PARTITION_SYNTAX}")
    partitions = tuple(parse_partition(p, robots, f"network.faults.partitions[{i}]") for i, p in enumerate(parts))
    ft.close()

    links_list = [] if links_list is None else links_list
    if not isinstance(links_list, list):
        raise ScenarioError("network.links", links_list, "a list of tables ([[network.links]])")
    links, where = [], {}
    for i, raw in enumerate(links_list):
        lt = Table(raw, f"network.links[{i}]")
        top = max(robots - 1, 0)
        s = lt.number("from", None, lo=0, hi=top, integer=True)
        r = lt.number("to", None, lo=0, hi=top, integer=True)
        if r == s:
            raise ScenarioError(lt.name("to"), r, f"a robot other than from = {s}")
        if (s, r) in where:
            raise ScenarioError(lt.name("to"), r,
                                         f"a link not given before ({s}->{r} is network.links[{where[s, r]}])")
        where[s, r] = i
        links.append((s, r, _link_params(lt, default, traces)))
        lt.close()
    return FaultConfig(default, tuple(links), partitions, schedule)


def _link_params(t: Table, inherit: LinkParams, traces: dict) -> LinkParams:
    burst = t.get("burst", list(inherit.burst) if inherit.burst else [])
    if (not isinstance(burst, list) or len(burst) not in (0, 2)
            or not all(isinstance(p, (int, float)) and not isinstance(p, bool) and 0 <= p <= 1 for p in burst)):
        raise ScenarioError(t.name("burst"), burst, "[p_enter, p_exit], each in [0, 1], or [] for none")
    bandwidth = t.get("bandwidth", inherit.bandwidth)
    if bandwidth is None:  # JSON's form of inf (summary.json, scenario.json)
        bandwidth = math.inf
    if not (isinstance(bandwidth, (int, float)) and not isinstance(bandwidth, bool) and bandwidth > 0):
        raise ScenarioError(t.name("bandwidth"), bandwidth, "a number of kbit/s > 0, or inf for unlimited")
    trace = _bandwidth_trace(t, inherit, bandwidth, traces)
    queue = t.get("queue", inherit.queue)
    if queue is not None and (not isinstance(queue, int) or isinstance(queue, bool) or queue < 0):
        raise ScenarioError(t.name("queue"), queue, "an integer >= 0: the messages that may wait for the link")
    return LinkParams(
        delay=t.number("delay", inherit.delay, lo=0.0),
        jitter=t.number("jitter", inherit.jitter, lo=0.0),
        jitter_distribution=t.choice("jitter_distribution", inherit.jitter_distribution, JITTER_DISTRIBUTIONS),
        drop=t.number("drop", inherit.drop, lo=0.0, hi=1.0),
        burst=(float(burst[0]), float(burst[1])) if burst else None,
        bandwidth=math.inf if trace else float(bandwidth), queue=queue, bandwidth_trace=trace,
    )


def _bandwidth_trace(t: Table, inherit: LinkParams, bandwidth, traces: dict) -> CapacityTrace | None:
    """The table's trace: its own, none where it sets a bandwidth of its own, else the inherited."""
    path = t.get("bandwidth_trace", None)
    if path is None:
        return None if "bandwidth" in t.raw else inherit.bandwidth_trace
    if not isinstance(path, str):
        raise ScenarioError(t.name("bandwidth_trace"), path, "the path of a Mahimahi trace file, or '' for none")
    if not path:
        return None
    if not math.isinf(bandwidth) and "bandwidth" in t.raw:
        raise ScenarioError(t.name("bandwidth_trace"), path,
                            f"either a bandwidth_trace or a bandwidth (here {bandwidth:g} kbit/s), not both")
    if path not in traces:
        traces[path] = read_trace(path, t.name("bandwidth_trace"))
    return traces[path]


def parse_partition(text: str, robots: int, field: str = "partition") -> Partition:
    """Parse "0,1|2@10-20" (see the module docstring); errors name `field`."""
    def bad(problem: str):
        return ScenarioError(field, text, f"{PARTITION_SYNTAX} ({problem})")

    if not isinstance(text, str):
        raise bad("not a string")
    groups_text, at, window = text.partition("@")
    if not at:
        raise bad("no '@t0-t1' time window")
    m = _WINDOW.fullmatch(window)
    if not m:
        raise bad(f"time window {window.strip()!r} is not t0-t1 in seconds")
    t0, t1 = float(m[1]), float(m[2])
    if not t0 < t1:
        raise bad(f"t0 = {t0:g} is not before t1 = {t1:g}")
    groups, seen = [], set()
    for g in groups_text.split("|"):
        ids = []
        for tok in g.split(","):
            tok = tok.strip()
            if not tok.isdigit():
                raise bad(f"{tok!r} is not a robot id" if tok else "an empty group or robot id")
            i = int(tok)
            if i >= robots:
                raise bad(f"robot {i} out of range 0..{robots - 1}")
            if i in seen:
                raise bad(f"robot {i} named twice")
            seen.add(i)
            ids.append(i)
        groups.append(tuple(ids))
    if len(groups) < 2:
        raise bad("fewer than two groups")
    return Partition(tuple(groups), t0, t1)


# ---------------------------------------------------------------- the model


@dataclass(frozen=True, slots=True)
class Verdict:
    """What happens to one message: delivered after delay_s, or lost for `reason`."""

    delivered: bool
    delay_s: float
    reason: str  # "" (delivered), "drop", "burst" or "partition"


DROPPED = Verdict(False, 0.0, "drop")
BURST_LOST = Verdict(False, 0.0, "burst")
PARTITIONED = Verdict(False, 0.0, "partition")


def gilbert_elliott(u: np.ndarray, p_enter: float, p_exit: float, bad: bool) -> np.ndarray:
    """The chain's state (True: bad) after each step, stepping on uniforms u from `bad`.

    A step moves good -> bad if u < p_enter and stays bad if u >= p_exit. Vectorised: each
    step is a map of {good, bad} onto itself (both to bad, both to good, identity or swap),
    so a state is the last constant map's value flipped by the swaps since.
    """
    to_bad, stay_bad = u < p_enter, u >= p_exit
    const = to_bad == stay_bad  # both true: always bad; both false: always good
    swap = to_bad & ~stay_bad
    idx = np.arange(len(u))
    last = np.maximum.accumulate(np.where(const, idx, -1))
    swaps = np.cumsum(swap)
    has = last >= 0
    at = np.where(has, last, 0)
    base = np.where(has, to_bad[at], bad)
    flips = swaps - np.where(has, swaps[at], 0)
    return base ^ (flips & 1).astype(bool)


def _jitter(distribution: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit jitters from the uniforms a (and b: normal) of each message."""
    if distribution == "uniform":
        return a
    if distribution == "exponential":
        return -np.log1p(-a)
    return np.sqrt(-2.0 * np.log1p(-a)) * np.abs(np.cos(2.0 * np.pi * b))  # |N(0, 1)| by Box-Muller; 1 - a in (0, 1]


class LinkState:
    """One link's random stream, chain state, verdicts drawn ahead, and counters."""

    def __init__(self, params: LinkParams, cuts: tuple, seed: int, sender: int, receiver: int):
        self.params, self.cuts = params, cuts
        self.seed, self.key = seed, (sender, receiver)
        self.tally = {"": 0, "drop": 0, "burst": 0, "partition": 0}
        self.seen = 0
        self.restarts = -1
        self.last = -1
        self.delivered = Verdict(True, params.delay, "")  # every delivered verdict when jitter is 0
        self.delivered_after: dict[float, Verdict] = {}  # the same under a schedule, by its delay
        self._new_epoch()

    def _new_epoch(self):
        self.restarts += 1
        key = self.key if self.restarts == 0 else (*self.key, self.restarts)
        self.rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=key))
        self.bad = False
        self.base = -BLOCK  # first seq of the block held; none held yet
        self.verdicts: list[Verdict] = []
        self.scheduled: tuple[list, list, list] | None = None  # a scheduled link's block: drop u, burst, delay

    def decide(self, seq: int, t: float, sent_ns: int | None = None) -> Verdict:
        if seq <= self.last:
            if seq < 0:
                raise ValueError(f"link {self.key[0]}->{self.key[1]}: message seq {seq} < 0")
            self._new_epoch()
        self.last = seq
        i = seq - self.base
        if i >= BLOCK:
            self._advance(seq // BLOCK)
            i = seq - self.base
        self.seen += 1
        for t0, t1 in self.cuts:
            if t0 <= t < t1:
                self.tally["partition"] += 1
                return PARTITIONED
        if self.params.schedule is None:
            v = self.verdicts[i]
        else:
            v = self._scheduled(i, round(t * 1e9) if sent_ns is None else sent_ns)
        self.tally[v.reason] += 1
        return v

    def _scheduled(self, i: int, sent_ns: int) -> Verdict:
        """Message i of the block under the schedule's delay and loss in force at sent_ns: the
        same uniforms as without one, its loss judged on the drop uniform with drop."""
        drop_u, burst_lost, delays = self.scheduled
        if burst_lost[i]:
            return BURST_LOST
        extra_s, loss = self.params.schedule.at(sent_ns)
        p = self.params.drop
        threshold = p if loss == 0 else loss if p == 0 else 1 - (1 - p) * (1 - loss)
        if drop_u[i] < threshold:
            return DROPPED
        if self.params.jitter:
            return Verdict(True, delays[i] + extra_s, "")
        verdict = self.delivered_after.get(extra_s)  # without jitter one verdict a row: made once
        if verdict is None:
            verdict = self.delivered_after[extra_s] = Verdict(True, delays[i] + extra_s, "")
        return verdict

    def _advance(self, block: int):
        """Draw up to `block` (the block of seqs [block * BLOCK, (block + 1) * BLOCK))."""
        skipped = block - self.base // BLOCK - 1
        p = self.params
        if skipped > 0 and p.burst is None:
            self.rng.bit_generator.advance(skipped * BLOCK * _DRAWS)  # one 64-bit draw per uniform
        else:
            for _ in range(skipped):  # the chain must still step over every skipped message
                self.bad = bool(gilbert_elliott(self.rng.random((BLOCK, _DRAWS))[:, 1], *p.burst, self.bad)[-1])
        u = self.rng.random((BLOCK, _DRAWS))
        code = (u[:, 0] < p.drop).astype(np.int8)  # 1: drop
        if p.burst is not None:
            bad = gilbert_elliott(u[:, 1], *p.burst, self.bad)
            self.bad = bool(bad[-1])
            code[bad] = 2  # the bad state loses every message
        self.base = block * BLOCK
        if p.schedule is not None:
            delays = ([p.delay] * BLOCK if p.jitter == 0
                      else (p.delay + p.jitter * _jitter(p.jitter_distribution, u[:, 2], u[:, 3])).tolist())
            self.scheduled = (u[:, 0].tolist(), (code == 2).tolist(), delays)
            return
        if p.jitter == 0:
            table = (self.delivered, DROPPED, BURST_LOST)
            self.verdicts = [table[c] for c in code.tolist()]
            return
        delays = (p.delay + p.jitter * _jitter(p.jitter_distribution, u[:, 2], u[:, 3])).tolist()
        self.verdicts = [Verdict(True, d, "") if c == 0 else (DROPPED if c == 1 else BURST_LOST)
                         for c, d in zip(code.tolist(), delays)]

    def counts(self) -> dict:
        return {"seen": self.seen, "delivered": self.tally[""], "drop": self.tally["drop"],
                "burst": self.tally["burst"], "partition": self.tally["partition"], "restarts": self.restarts}


class FaultModel:
    """The link model of one run: reproducible verdicts per (seed, link, seq)."""

    def __init__(self, config: FaultConfig, seed: int):
        self.config, self.seed = config, seed
        self.links: dict[tuple[int, int], LinkState] = {}

    def link_state(self, sender: int, receiver: int) -> LinkState:
        st = self.links.get((sender, receiver))
        if st is None:
            st = self.links[sender, receiver] = LinkState(
                self.config.link(sender, receiver), self.config.cut_windows(sender, receiver),
                self.seed, sender, receiver)
        return st

    def decide(self, sender: int, receiver: int, seq: int, t: float, sent_ns: int | None = None) -> Verdict:
        """The fate of message `seq` of sender, in the tick starting at simulated time t (s; the
        partitions), sent at sent_ns (the link schedule; None: t); call in seq order per link."""
        st = self.links.get((sender, receiver))
        if st is None:
            st = self.link_state(sender, receiver)
        return st.decide(seq, t, sent_ns)

    def counts(self) -> dict:
        """{"links": {"s->r": counters}, "total": counters}, counters as in LinkState.counts."""
        links = {f"{s}->{r}": self.links[s, r].counts() for s, r in sorted(self.links)}
        total = {k: sum(c[k] for c in links.values())
                 for k in ("seen", "delivered", "drop", "burst", "partition", "restarts")}
        return {"links": links, "total": total}


def link_model(config: FaultConfig, seed: int) -> FaultModel | None:
    """A receiver's model of its robot-to-robot links; None when there are no faults."""
    return None if config.is_null else FaultModel(config, seed)


class FailureSchedule:
    """The scenario's agent kills and restarts (process faults), taken as simulated time
    reaches them, and the log of agent events (killed, restarted, lost, joined)."""

    def __init__(self, network):
        self.pending = sorted([(t, "kill", j) for j, t in network.kill] + [(t, "restart", j) for j, t in network.restart])
        self.schedule = tuple(self.pending)
        self.events: list[dict] = []

    def down_at(self, robot: int, t: float) -> bool:
        """Whether robot's agent is down at simulated time t by the schedule: the kills and
        restarts due by then, in the order `run` carries them out, leave it killed."""
        down = False
        for when, what, j in self.schedule:
            if when > t + 1e-9:
                break
            if j == robot:
                down = what == "kill"
        return down

    def run(self, tick: int, t: float, act) -> None:
        """Carry out what is due by time t: act("kill" | "restart", robot) -> whether it happened."""
        while self.pending and self.pending[0][0] <= t + 1e-9:
            _, what, robot = self.pending.pop(0)
            if act(what, robot):
                self.note(robot, "killed" if what == "kill" else "restarted", tick, t)

    def note(self, robot: int, event: str, tick: int, t: float) -> None:
        """One entry of summary.json's agent_events."""
        self.events.append({"robot": robot, "event": event, "tick": tick, "t": round(t, 9)})
