"""The command line, shared by launch.py and the benchmarks: the scenario flags (one table
that builds the options, applies them and names the flag behind a bad field), the
progress bar and the summary table on the terminal, the default output folder."""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from broker_free_sim.faults import JITTER_DISTRIBUTIONS
from broker_free_sim.formation import GRAPHS, PATTERNS
from broker_free_sim.controllers import CONTROLLERS as REGISTRY
from broker_free_sim.scenario import CONTROLLER_NAMES, FIRST_STEPS, MODES, NEIGHBOUR_SEEDS, ScenarioError, shipped


@dataclass(frozen=True)
class Flag:
    """A command-line flag that sets one scenario field (before validation)."""

    name: str  # the flag without its dashes
    field: str  # the dotted scenario field it sets
    help: str
    type: Callable = float
    metavar: str | None = None
    choices: tuple | None = None
    nargs: int | None = None
    repeat: bool = False  # may be given again; the values replace the scenario's list
    scale: float = 1.0  # flag units -> scenario units (ms -> s)
    group: str = "scenario overrides"
    const: object = None  # a switch: the flag alone sets the field to this value

    @property
    def dest(self) -> str:
        return self.name.replace("-", "_")

    def to_field(self, value):
        """The scenario value of a parsed flag value."""
        if self.scale == 1.0 or value is None:
            return value
        return [x * self.scale for x in value] if isinstance(value, list) else value * self.scale

    def to_words(self, value) -> list[str]:
        """The command-line words that parse back to a parsed flag value (numbers by repr: exact)."""
        if self.const is not None:
            return [f"--{self.name}"]
        if self.repeat:
            return [w for v in value for w in (f"--{self.name}", str(v))]
        if self.nargs:
            return [f"--{self.name}", *map(repr, value)]
        return [f"--{self.name}", value if isinstance(value, str) else repr(value)]


def file_path(text: str) -> str:
    """A file named on the command line, read from the folder the command runs in (or, where
    it has none, a shipped example such as scenarios/traces/handover.csv)."""
    return os.path.abspath(shipped(Path(os.path.expanduser(text)))) if text else text


FAULTS = "communication faults (robot-to-robot links; seeded, reproducible)"
SAFETY = "safety (bodies, obstacles, keeping clear)"
PLANT = "the plant's imperfections (seeded by run seed, robot and tick; off by default)"
FAILURES = "agent processes, failures and real time (distributed runtime)"
FLAGS = (
    Flag("duration", "duration", "simulated seconds", metavar="S"),
    Flag("controller", "controller", "; ".join(f"{name}: {reg.help}" for name, reg in REGISTRY.items()), str,
         choices=CONTROLLER_NAMES),
    Flag("gap-every", "gap_every", "every K ticks, measure how far the plans are from the joint optimum "
         "(optimality gap) and from each robot's best response (Nash gap); 0: never (default)", int, "K"),
    Flag("seed", "seed", "run seed (every random draw derives from it)", int),
    Flag("particles", "swarm.particles", "particles per swarm", int, "N"),
    Flag("generations", "swarm.generations", "PSO generations per control step", int, "N"),
    Flag("exchange-every", "swarm.exchange_every", "exchange the bests at generation 0 and every K-th "
         "generation; in between each swarm evaluates against the bests it holds (default 1: the paper)",
         int, "K"),
    Flag("neighbour-seeds", "swarm.neighbour_seeds", "which neighbours' bests seed the first swarm of a tick: "
         "newest (default: each one's newest, advanced to the tick), current (only those of the tick itself), "
         "none", str, choices=NEIGHBOUR_SEEDS),
    Flag("first-step", "swarm.first_step", "the first control step's swarm: standstill (default: seeded with "
         "the warm start and the neighbours', standstill plans at the first step) or random (every particle drawn)",
         str, choices=FIRST_STEPS),
    Flag("robots", "robots.count", "number of robots; they start on their formation slots (named pattern)",
         int, "N"),
    Flag("formation", "formation.pattern", "named formation pattern", str, choices=PATTERNS),
    Flag("graph", "graph.kind", "neighbour graph (nearest: each robot and the --nearest robots whose formation "
         "slots are closest, both ways)", str, choices=GRAPHS),
    Flag("nearest", "graph.k", "graph nearest: how many nearest slots each robot links to (default 4)", int, "K"),
    Flag("mode", "network.mode", "sync (default): the exchange in simulated time, delays and bandwidth change "
         "what the robots know, not how long the run takes, and both runtimes give the same run; the wall-clock "
         "modes (distributed runtime): async (never wait, take what has arrived), realtime (wall-clock plant, "
         "agents stop at their compute budget)", str, choices=MODES),
    Flag("exchange-timeout", "network.exchange_timeout",
         "the longest wait, s, for a neighbour's particle that is due (a dead or frozen neighbour; default 0.5)",
         metavar="S"),
    Flag("generation-time", "network.generation_time", "sync: simulated time one generation of one agent "
         "takes, ms (default 0.5: 100 generations in half the 0.1 s control period)", metavar="MS", scale=1e-3),
    Flag("budget", "network.compute_budget", "the agents' compute budget per tick, ms: simulated in sync mode "
         "(default the control period; a swarm stops, anytime, after the generations that fit), wall-clock in "
         "realtime mode (default 0.8 dt / speed)", metavar="MS", scale=1e-3),
    Flag("control-timeout", "network.control_timeout",
         "the plant's longest wait for a robot's control before it applies the fallback, s (default 5)",
         metavar="S"),
    Flag("radius", "robots.radius", "the robots' body radius, m (default 0: points); the safety distance "
         "defaults to 2.5 radii", metavar="M", group=SAFETY),
    Flag("no-avoidance", "safety.avoid", "leave the keep-clear terms out of the cost (the metrics stay): the "
         "control experiment", group=SAFETY, const=False),
    Flag("sense-radius", "safety.sense_radius", "robots within this distance of a robot are sensed and kept clear "
         "of at constant velocity, m (default 0: only the graph neighbours, through their plans)", metavar="M",
         group=SAFETY),
    Flag("process-noise", "plant.process_noise", "Gaussian noise on each true pose after each step: m and rad per "
         "tick", metavar=("S_XY", "S_THETA"), nargs=2, group=PLANT),
    Flag("measurement-noise", "plant.measurement_noise", "Gaussian noise on the poses the agents are told (their own "
         "and those they sense); every metric uses the truth: m and rad", metavar=("S_XY", "S_THETA"), nargs=2,
         group=PLANT),
    Flag("mismatch", "plant.mismatch", "the actuators realise g v and g omega, each gain drawn per robot in [1 - M, "
         "1 + M]; the controllers keep the nominal model", metavar="M", group=PLANT),
    Flag("rate-limit", "plant.rate_limit", "the applied v and omega change by at most DV and DOMEGA a tick",
         metavar=("DV", "DOMEGA"), nargs=2, group=PLANT),
    Flag("input-delay", "plant.input_delay", "the control of tick k is applied at tick k + K (the plant holds the "
         "last input meanwhile; the agents are not told)", int, "K", group=PLANT),
    Flag("delay", "network.faults.delay", "fixed delay of every robot-to-robot link, ms", metavar="MS",
         scale=1e-3, group=FAULTS),
    Flag("jitter", "network.faults.jitter", "jitter added to the delay, ms", metavar="MS", scale=1e-3,
         group=FAULTS),
    Flag("jitter-distribution", "network.faults.jitter_distribution",
         "uniform on [0, jitter], |N(0, jitter)|, or exponential of mean jitter", str,
         choices=JITTER_DISTRIBUTIONS, group=FAULTS),
    Flag("drop", "network.faults.drop", "independent loss probability per message", metavar="P", group=FAULTS),
    Flag("bandwidth", "network.faults.bandwidth", "capacity of every robot-to-robot link, kbit/s (default inf: "
         "unlimited); a best takes its bytes x 8 / bandwidth to send, and waits behind those before it",
         metavar="KBIT", group=FAULTS),
    Flag("bandwidth-trace", "network.faults.bandwidth_trace", "the capacity of every robot-to-robot link from a "
         "Mahimahi trace: one integer ms timestamp per line, each a delivery opportunity of 1,500 bytes, looping "
         "(a file of '1' is 12 Mbit/s); instead of --bandwidth", file_path, "FILE", group=FAULTS),
    Flag("link-schedule", "network.faults.link_schedule", "delay and loss over time per link from a CSV file "
         "t_s,link,delay_ms,loss (link 'i->j' or '*'; each row in force from t_s on, at the send time; added to "
         "--delay and --drop)", file_path, "FILE", group=FAULTS),
    Flag("queue", "network.faults.queue", "bests that may wait for a busy link; one more is dropped as overflow "
         "(default: unlimited)", int, "N", group=FAULTS),
    Flag("burst", "network.faults.burst",
         "Gilbert-Elliott burst loss: good->bad and bad->good probabilities per message",
         metavar=("P_ENTER", "P_EXIT"), nargs=2, group=FAULTS),
    Flag("partition", "network.faults.partitions", "cut links between groups in a time window, e.g. "
         "'0,1|2@10-20' (robots {0,1} and {2} for 10 <= t < 20 s); repeatable, replaces the scenario's",
         str, "SPEC", repeat=True, group=FAULTS),
    Flag("kill", "network.kill", "kill robot ROBOT's agent at simulated time T s (repeatable): SIGKILL its "
         "process, or, in a process of several agents, stop it there while the others go on", str,
         "ROBOT@T", repeat=True, group=FAILURES),
    Flag("restart", "network.restart", "start robot ROBOT's agent again at simulated time T s (repeatable)",
         str, "ROBOT@T", repeat=True, group=FAILURES),
    Flag("agents-per-process", "network.agents_per_process", "distributed runtime: K robots' agents in each "
         "process, robots 0..K-1 in the first (default 1: a process per robot); a process runs its robots' "
         "generations in one compiled call and their links to each other in memory, and the run is the same "
         "for every K", int, "K", group=FAILURES),
    Flag("link-trace", "network.link_trace", "sync mode under a recorded run's network: at each round a robot may "
         "use a neighbour's newest best no younger than the age of the plan it held from that neighbour at that "
         "moment of RUN_DIR's run (its trace); any seed or controller, equal in both runtimes", str, "RUN_DIR",
         group=FAULTS),
    Flag("speed", "network.speed", "realtime mode: wall-clock speed-up of the plant (default 1)", metavar="X",
         group=FAILURES),
) + tuple(Flag(p.flag, f"{name}.{key}", f"{name}: {p.help} (default {p.default:g})", type(p.default),
               "N" if isinstance(p.default, int) else "X", group=f"controller {name}")
          for name, reg in REGISTRY.items() for key, p in reg.params.items() if p.flag)
FLAG_OF_FIELD = {f.field: f for f in FLAGS}


def add_scenario_flags(parser: argparse.ArgumentParser, flags=FLAGS) -> None:
    """One option per flag, in argument groups by topic."""
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in flags:
        if f.group not in groups:
            groups[f.group] = parser.add_argument_group(f.group)
        if f.const is not None:
            groups[f.group].add_argument(f"--{f.name}", dest=f.dest, help=f.help, action="store_const", const=f.const)
            continue
        kw = {"dest": f.dest, "type": f.type, "help": f.help}
        if f.choices:
            kw["choices"] = f.choices
        if f.metavar:
            kw["metavar"] = f.metavar
        if f.nargs:
            kw["nargs"] = f.nargs
        if f.repeat:
            kw["action"] = "append"
        groups[f.group].add_argument(f"--{f.name}", **kw)


def given(args, flags=FLAGS) -> list[tuple[Flag, object]]:
    """(flag, parsed value) of each scenario flag given on the command line, in the table's order."""
    return [(f, getattr(args, f.dest)) for f in flags if getattr(args, f.dest, None) is not None]


def overrides(args, flags=FLAGS) -> dict:
    """{dotted field: value} of the scenario flags given on the command line."""
    return {f.field: f.to_field(value) for f, value in given(args, flags)}


def words(args, flags=FLAGS) -> list[str]:
    """The scenario flags given on the command line as words that parse to the same values
    (and so to the same overrides): runtime/hosts.py repeats them on every host."""
    return [w for f, value in given(args, flags) for w in f.to_words(value)]


def flag_of(field: str) -> Flag | None:
    """The flag that sets a field, e.g. 'network.faults.partitions[1]' -> --partition."""
    return FLAG_OF_FIELD.get(field.split("[")[0])


def describe(e: ScenarioError, args=None) -> str:
    """The error, naming the flag that set the bad field when one did."""
    f = flag_of(e.field)
    given = f is not None and args is not None and getattr(args, f.dest, None) is not None
    return f"{e} (set by --{f.name})" if given else str(e)


def budget_warning(sc) -> str | None:
    """A sentence when the simulated compute budget cuts a robot's rounds below what the
    scenario asks for (sync mode: the rounds at generation_time each must fit the budget),
    so that a request for more generations is never cut silently."""
    from broker_free_sim.timing import Timing  # noqa: PLC0415
    if sc.network.mode != "sync" or not sc.distributed:
        return None
    rounds = Timing(sc).rounds
    cut = [(j, r) for j, r in enumerate(rounds) if r < sc.rounds]
    if not cut:
        return None
    times = "/".join(f"{t * 1000:g}" for t in sorted(set(sc.network.generation_times(sc.robots))))
    runs = (f"every robot runs {cut[0][1]}" if len(cut) == sc.robots and len(set(rounds)) == 1
            else ", ".join(f"robot {j} runs {r}" for j, r in cut))
    return (f"{REGISTRY[sc.controller].rounds} = {sc.rounds} rounds at {times} ms of simulated compute each do not "
            f"fit the {sc.network.budget(sc.dt) * 1000:g} ms budget a tick: {runs} "
            "(--generation-time or --budget changes this)")


def default_out_dir(name: str) -> Path:
    """runs/<name>-<timestamp>/, numbered if that exists already."""
    base = Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


# ---------------------------------------------------------------- the terminal


class Progress:
    """A one-line progress bar on stderr; silent when disabled or stderr is not a TTY."""

    def __init__(self, total: int, enabled: bool = True, label: str = ""):
        self.total, self.label = max(total, 1), label
        self.enabled = enabled and sys.stderr.isatty()
        self.last = 0.0

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.last < 0.1 and done < self.total:
            return
        self.last = now
        frac = done / self.total
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}% {done}/{self.total} {note}\033[K")
        sys.stderr.flush()

    def tick(self, record) -> None:
        """Progress after a tick's record (the plant's TickRecord)."""
        self.update(record.tick + 1, f"e_T {record.e_T:.4f} e_F {record.e_F:.4f}")

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def summary_table(s: dict) -> str:
    """A short human summary of a run's summary.json."""
    def f(x, unit=""):
        return "-" if x is None else f"{x:.4g}{unit}"
    te, fe = s["tracking_error"], s["formation_error"]
    lines = [
        f"{s['scenario']}  ({s['runtime']}, {s['mode']}, {s['robots']} robots, seed {s['seed']})",
        f"  ticks {s['ticks']}  simulated {f(s['duration_s'], ' s')}  wall {f(s['wall_time_s'], ' s')}"
        f"  real-time factor {f(s['real_time_factor'], 'x')}",
        f"  step time median {f(s['step_time_ms']['median'], ' ms')}  p95 {f(s['step_time_ms']['p95'], ' ms')}",
        f"  {'':18}{'initial':>10}{'max':>10}{'mean 2nd half':>15}{'final':>10}",
    ]
    for label, e in (("tracking e_T [m]", te), ("formation e_F [m]", fe)):
        lines.append(f"  {label:18}{f(e['initial']):>10}{f(e['max']):>10}{f(e['mean_last_half']):>15}{f(e['final']):>10}")
    if "messages" in s:
        m = s["messages"]
        lines.append("  messages " + "  ".join(f"{k} {m[k]}" for k in ("sent", "received", "dropped", "overflow",
                                                                      "missed", "rejected") if k in m))
        rates = [link["kbit_s"] for link in m.get("links", {}).values() if link.get("kbit_s") is not None]
        if rates:
            lines.append(f"  bytes sent {m['bytes']}  load per link {min(rates):.4g}-{max(rates):.4g} kbit/s")
    g = s.get("generations")
    if g and g["budget_stops"]:
        lines.append(f"  generations per tick {g['mean']:.4g} (min {g['min']}); stopped by the budget "
                     f"{g['budget_stops']} times")
    return "\n".join(lines)


def show_outputs(out_dir: Path, result: dict, quiet: bool, plots: bool) -> None:
    """After a run in this process: its figures, and its summary on the terminal."""
    if plots:
        from viz.plots import make_plots_or_warn  # noqa: PLC0415 -- matplotlib, only when drawn
        make_plots_or_warn(out_dir)
    if not quiet:
        print(summary_table(result))
        print(f"  outputs in {out_dir}")
