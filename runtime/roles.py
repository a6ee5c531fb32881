"""Entry point of one distributed role (plant, agent:<j> or agents:<a>-<b>, logger), in a child process
spawned by the launcher or started by hand with `launch.py --role`.

Exit status: 0 done, 1 failure (peers missing, an error), 128 + signal when stopped.
"""

from __future__ import annotations

import logging
import sys
import traceback
from pathlib import Path

from runtime.groups import agent_roles, groups_of, robots_of
from runtime.node import PeersMissing
from runtime.signals import Shutdown, die_with_parent, install_signal_handlers
from runtime.transport import configure_zenoh_runtime


def parse_role(role: str, groups) -> tuple[str, tuple[int, ...] | None]:
    """'plant' | 'logger' | an agent process's role of this run (runtime/groups.py: `groups`,
    the robots of each) -> (name, its robots); ValueError naming the run's roles otherwise."""
    if role in ("plant", "logger"):
        return role, None
    robots = robots_of(role)
    if robots is not None and robots in [tuple(g) for g in groups]:
        return "agent", robots
    n = sum(len(g) for g in groups)
    if all(len(g) == 1 for g in groups):
        expected = f"agent:<j> with 0 <= j < {n}"
    else:
        names = agent_roles(groups)
        expected = f"one of this run's agent processes ({', '.join(names[:4])}{', ...' if len(names) > 4 else ''})"
    raise ValueError(f"role {role!r}: expected plant, logger or {expected}")


def role_options(sc, run_id: str, listen, connect, out: Path, quiet: bool, ready_timeout: float,
                 expect_logger: bool, record: Path | None, credentials=None, parent_pid: int | None = None,
                 bag: Path | None = None, trace: bool = True, threads: int = 1) -> dict:
    """What role_main takes: picklable values (they cross a spawn, through its pipe: the
    role's credentials never appear on a command line). The scenario is the validated
    Scenario itself: the launcher (or launch.py --role, in the same process) read and
    checked it once, so no child reads the raw tables again."""
    return {"scenario": sc, "run_id": run_id, "listen": listen, "connect": list(connect),
            "out": str(out), "quiet": quiet, "ready_timeout": ready_timeout, "expect_logger": expect_logger,
            "record": str(record) if record else None, "credentials": credentials, "parent_pid": parent_pid,
            "bag": str(bag) if bag else None, "trace": trace, "threads": threads}


def load_run_kernels(sc) -> None:
    """Load (or compile) the kernels of a run's processes in this one (the launcher, the
    benchmarks), so that the children only load them from numba's cache: the controller's
    (distributed ones) and the plant's."""
    from broker_free_sim.plant import Plant  # noqa: PLC0415
    if sc.distributed:
        from agents.controller import load_controller_kernels  # noqa: PLC0415
        load_controller_kernels(sc)
    Plant(sc).advance({})


def role_main(role: str, opts: dict) -> int:
    logging.basicConfig(level=logging.INFO, format=f"{role}: %(levelname)s %(message)s")
    configure_zenoh_runtime()  # before the first session opens
    install_signal_handlers()
    try:
        die_with_parent(opts.get("parent_pid"))
        sc = opts["scenario"]
        name, robots = parse_role(role, groups_of(sc))
        common = dict(run_id=opts["run_id"], listen=opts.get("listen"), connect=opts.get("connect", []),
                      ready_timeout=opts.get("ready_timeout", 30.0), credentials=opts.get("credentials"))
        if name == "agent":
            from agents.controller import load_controller_kernels
            from agents.team import use_threads
            from runtime.agent_process import run_agent
            use_threads(opts.get("threads", 1))  # its share of the machine's cores: the other processes have theirs
            load_controller_kernels(sc)
            return run_agent(sc, robots, out_dir=Path(opts["out"]) if opts.get("trace", True) else None, **common)
        if name == "plant":
            from runtime.plant_process import run_plant
            from viz.plots import make_plots_or_warn
            status = run_plant(sc, out_dir=Path(opts["out"]), quiet=opts.get("quiet", False),
                               expect_logger=opts.get("expect_logger", False),
                               supervisor=opts.get("supervisor"), trace=opts.get("trace", True), **common)
            if opts.get("parent_pid") is None:  # started by hand: no launcher to draw the figures
                make_plots_or_warn(Path(opts["out"]))
            return status
        from runtime.logger_process import run_logger
        return run_logger(sc, record=Path(opts["record"]), out_dir=Path(opts["out"]),
                          bag=Path(opts["bag"]) if opts.get("bag") else None, **common)
    except PeersMissing as e:
        print(f"{role}: error: {e}", file=sys.stderr)
        return 1
    except Shutdown as e:
        return 128 + e.signum
    except Exception:
        print(f"{role}: crashed:\n{traceback.format_exc()}", file=sys.stderr)
        return 1


def run_role(role: str, opts: dict) -> None:
    """multiprocessing target: run the role and exit with its status."""
    sys.exit(role_main(role, opts))

