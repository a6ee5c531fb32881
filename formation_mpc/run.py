"""formation-mpc run (and launch.py, its shortcut in a clone): run a scenario in-process or as
Zenoh peer processes.

examples:
  formation-mpc run                          the paper scenario, distributed, recorded
  formation-mpc run --inprocess              the same in one process (the reference)
  formation-mpc run ring5 --duration 10 --particles 50
  formation-mpc run --replay runs/paper_tuned-20261217-101500   rerun a distributed run bit for bit
  formation-mpc run SCENARIO --role agent:1 --run-id ID --listen tcp/127.0.0.1:7448 --connect ...

Exit status: 0 success, 1 runtime failure (a process died, peers not found), 2 bad
scenario or flag, 128 + N stopped by signal N (130: Ctrl-C).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from broker_free_sim import scenario as scenario_mod
from broker_free_sim.scenario import ScenarioError
from runtime import cli


def build_parser(prog: str = "formation-mpc run") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default=None,
                   help="scenario TOML file or the name of a shipped one, e.g. swap (default: paper_triangle)")
    p.add_argument("--inprocess", action="store_true",
                   help="run every agent and the plant in this one process (deterministic reference)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: runs/<scenario>-<timestamp>/)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary table")
    r = p.add_argument_group("recording")
    r.add_argument("--record", type=Path, default=None,
                   help="Rerun recording to write (default: run.rrd in the output folder)")
    r.add_argument("--no-record", action="store_true", help="write no Rerun recording")
    r.add_argument("--bag", action="store_true",
                   help="also write a ROS 2 bag of the run (rosbag2 folder OUT/bag: metadata.yaml and MCAP; poses, "
                        "inputs, reference, tf, markers, metrics and events in simulated time, with /clock), written "
                        "live from the run's messages (with plans and measured poses; distributed: by the logger), "
                        "else from the output folder after the run (--no-record); `python -m viz.bag RUN_DIR` "
                        "exports a finished run (see docs/ros2.md)")
    p.add_argument("--replay", type=Path, metavar="RUN_DIR",
                   help="rerun a distributed run (any mode: async and realtime too) in-process from its scenario.json "
                        "and its trace (RUN_DIR/trace/, see runtime/trace.py), into --out (default RUN_DIR/replay): "
                        "its metrics.csv is byte-identical to the real run's; it stops at the first best or control "
                        "it does not reproduce, and a trace that does not fit is an error (exit 2)")
    p.add_argument("--no-trace", action="store_true",
                   help="distributed: write no trace (RUN_DIR/trace/), so the run cannot be replayed; the trace "
                        "costs about 2 KB per robot-tick")
    d = p.add_argument_group("distributed roles (one process by hand, e.g. on another machine)")
    d.add_argument("--role", help="plant, logger or agent:<j>: run only this role")
    d.add_argument("--run-id", help="the run's id: every role of one run must share it")
    d.add_argument("--listen", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    d.add_argument("--connect", nargs="*", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoints of the other roles to connect to")
    d.add_argument("--ready-timeout", type=float, default=30.0,
                   help="seconds to wait for the peers before tick 0 (default 30)")
    d.add_argument("--expect-logger", action="store_true",
                   help="plant role: wait for a logger role before tick 0")
    d.add_argument("--host-roles", type=Path, metavar="ROLES.json",
                   help="start every role of one host of a run over several machines, from one process that loads "
                        "their modules and kernels once and forks each (the roles.json beside a plan-hosts start.sh, "
                        "which calls this; their credentials beside it)")
    d.add_argument("--credentials", type=Path, metavar="FILE",
                   help="this role's credentials (mode 0600), made by --make-credentials for the run id")
    d.add_argument("--make-credentials", type=Path, metavar="DIR",
                   help="write fresh credentials for every role of run --run-id of this scenario into DIR "
                        "(DIR/<role>.json, mode 0600; agent:<j> as agent-<j>.json), then exit")
    d.add_argument("--plan-hosts", type=Path, metavar="HOSTS.toml",
                   help="a run over several machines from one hosts file ([[host]] tables: name, address, roles, "
                        "port; see runtime/hosts.py): make the credentials of run --run-id and write, per host, "
                        "--out DIR/<host>/ (default DIR: hosts-<run id>) with its roles' credentials and a start.sh "
                        "that starts them with this scenario and these flags, then exit")
    s = p.add_argument_group("security")
    s.add_argument("--insecure", action="store_true",
                   help="no authentication and no access control: any process that reaches a port can join "
                        "the run and steer a robot (debugging only)")
    cli.add_scenario_flags(p)
    return p


def main(argv=None, prog: str = "formation-mpc run") -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    if args.ready_timeout <= 0:
        parser.error("--ready-timeout must be > 0")
    if args.replay is not None:
        return replay(parser, args)
    try:
        sc = scenario_mod.load(args.scenario, cli.overrides(args))
    except ScenarioError as e:
        print(f"{parser.prog}: error: {cli.describe(e, args)}", file=sys.stderr)
        return 2
    if sc.network.link_trace:
        from runtime.link_trace import staleness_for
        from runtime.trace import TraceError
        try:
            staleness_for(sc)
        except TraceError as e:
            print(f"{parser.prog}: error: --link-trace: {e}", file=sys.stderr)
            return 2
    if args.bag and (args.role or args.make_credentials or args.plan_hosts):
        parser.error("--bag goes with a whole run (in-process or distributed); for one role's share of a run, "
                     "export the plant's output folder afterwards: python -m viz.bag OUT")
    if args.make_credentials:
        return make_credentials(parser, args, sc)
    if args.plan_hosts:
        from runtime.hosts import plan_main
        return plan_main(parser, args, sc)
    out = args.out or cli.default_out_dir(sc.name)
    if args.bag and (out / "bag").exists():
        parser.error(f"--bag: {out / 'bag'} exists already (a bag is never overwritten): remove it or choose "
                     "another --out")
    record = None if args.no_record else (args.record or out / "run.rrd")
    warning = cli.budget_warning(sc)
    if warning and args.role in (None, "plant"):
        print(f"{parser.prog}: warning: {warning}", file=sys.stderr)
    if args.insecure and not args.inprocess:
        print(f"{parser.prog}: warning: --insecure: the run is not authenticated; any process that reaches its ports "
              "can join it and steer a robot", file=sys.stderr)
    if args.role:
        return run_one_role(parser, args, sc, out, record)
    if args.host_roles:
        return run_host_roles(parser, args, sc, out, record)
    if args.inprocess:
        bag = out / "bag" if args.bag else None
        return then_bag(parser, args, out, inprocess_main(parser, sc, out, args.quiet, record, bag))
    if not sc.distributed:
        parser.error(f"controller {sc.controller} is one solver for the whole team, not one process per robot: "
                     "run it with --inprocess")
    from runtime.launcher import run_distributed
    live_bag = out / "bag" if args.bag and record is not None else None  # the logger writes it as it hears
    status = run_distributed(sc, out, quiet=args.quiet, record=record, ready_timeout=args.ready_timeout,
                             insecure=args.insecure, bag=live_bag, trace=not args.no_trace)
    return then_bag(parser, args, out, status)


def then_bag(parser, args, out: Path, status: int) -> int:
    """After a run that ended well, --bag's ROS 2 bag from its output folder (unless the run wrote one)."""
    if not args.bag or status != 0 or (out / "bag" / "metadata.yaml").exists():
        return status
    from viz.bag import export_run
    from viz.plots import RunDirError
    try:
        bag = export_run(out, out / "bag")
    except RunDirError as e:
        print(f"{parser.prog}: error: --bag: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"  ROS 2 bag in {bag}")
    return status


def make_credentials(parser, args, sc) -> int:
    from runtime import certificates, credentials
    if not args.run_id:
        parser.error("--make-credentials needs --run-id (the id every role of the run will use)")
    args.make_credentials.mkdir(parents=True, exist_ok=True)
    from runtime.groups import groups_of
    roles = credentials.roles(sc.robots, groups=groups_of(sc))
    for role, c in certificates.make(args.run_id, roles).items():
        c.save(args.make_credentials / credentials.credentials_file(role))
    print(f"{parser.prog}: credentials of run {args.run_id} for {', '.join(roles)} in {args.make_credentials}/ "
          "(mode 0600: copy each role's file to its machine only)")
    return 0



def replay(parser, args) -> int:
    """--replay RUN_DIR: the run again, in-process, from its scenario.json and trace."""
    given = [f"--{f.name}" for f in cli.FLAGS if getattr(args, f.dest, None) is not None]
    given += ["a scenario"] if args.scenario else []
    given += [flag for flag, on in (("--inprocess", args.inprocess), ("--role", args.role), ("--bag", args.bag),
                                    ("--plan-hosts", args.plan_hosts), ("--make-credentials", args.make_credentials))
              if on]
    if given:
        parser.error(f"--replay reruns RUN_DIR's own scenario.json as it ran: drop {', '.join(given)}")
    from runtime.replay import Diverged, run_replay
    from runtime.signals import Shutdown, shutdown_on_signals
    from runtime.trace import TraceError
    out = args.out or args.replay / "replay"
    record = None if args.no_record else (args.record or out / "run.rrd")
    try:
        with shutdown_on_signals():
            result = run_replay(args.replay, out, quiet=args.quiet, record=record)
    except TraceError as e:
        print(f"{parser.prog}: error: --replay {args.replay}: {e}", file=sys.stderr)
        return 2
    except Diverged as e:
        print(f"{parser.prog}: the replay diverged: {e}", file=sys.stderr)
        return 1
    except Shutdown as e:
        print(f"\n{parser.prog}: {e}: the replayed ticks are in {out}", file=sys.stderr)
        return 128 + e.signum
    r = result["replay"]
    for name in r["ignored"]:
        print(f"{parser.prog}: warning: ignored trace/{name}: a stream of another run", file=sys.stderr)
    if r["stopped_short"]:
        print(f"{parser.prog}: warning: {r['stopped_short']}", file=sys.stderr)
    if r["identical"] is False:
        print(f"{parser.prog}: the replay's metrics.csv differs from {args.replay / 'metrics.csv'}", file=sys.stderr)
        return 1
    if not args.quiet:
        same = {True: "byte-identical to the real run's", None: "(the real run left none to compare)"}[r["identical"]]
        print(f"  metrics.csv of {r['ticks']} ticks {same}; the replay ran {r['speedup'] or float('nan'):.1f}x "
              "the real run's speed")
    return 0


def inprocess_main(parser, sc, out: Path, quiet: bool, record, bag: Path | None = None) -> int:
    """--inprocess: the run in this process (runtime/inprocess.py's run_inprocess) after its checks; the exit
    status (128 + N when signal N stopped it)."""
    from runtime.inprocess import central_faults, run_inprocess
    from runtime.signals import Shutdown, shutdown_on_signals
    if sc.network.mode != "sync":
        parser.error(f"{sc.network.mode} mode runs on the wall clock: drop --inprocess (in-process runs are in "
                     "simulated time, sync mode)")
    if (why := central_faults(sc)) is not None:
        parser.error(why)
    try:
        with shutdown_on_signals():  # Ctrl-C and SIGTERM: stop after writing the completed ticks
            run_inprocess(sc, out, quiet=quiet, record=record, bag=bag)
    except Shutdown as e:
        print(f"\n{parser.prog}: {e}: outputs of the completed ticks are in {out}", file=sys.stderr)
        return 128 + e.signum
    return 0


def run_host_roles(parser, args, sc, out: Path, record) -> int:
    """--host-roles ROLES.json: one host's roles (runtime/launcher.py run_host), after checking the file."""
    import json
    from runtime.credentials import CredentialsError
    from runtime.groups import groups_of
    from runtime.roles import parse_role
    if not args.run_id:
        parser.error("--host-roles needs --run-id (the same for every role of the run)")
    try:
        plan = json.loads(args.host_roles.read_text())
        roles = plan["roles"]
        for r in roles:
            parse_role(r["role"], groups_of(sc))
            if not isinstance(r["listen"], str) or not all(isinstance(c, str) for c in r["connect"]):
                raise ValueError(f"role {r['role']}: listen is an endpoint, connect a list of them")
    except OSError as e:
        print(f"{parser.prog}: error: --host-roles {args.host_roles}: cannot read it ({e.strerror})", file=sys.stderr)
        return 2
    except (ValueError, KeyError, TypeError) as e:
        print(f"{parser.prog}: error: --host-roles {args.host_roles}: not a host's roles file ({e})", file=sys.stderr)
        return 2
    if any(r["role"] == "logger" for r in roles) and record is None:
        parser.error("--host-roles: the logger role needs a recording (drop --no-record)")
    from runtime.launcher import run_host
    try:
        return run_host(sc, plan, args.host_roles.parent, args.run_id, out, args.quiet, record, args.ready_timeout,
                        trace=not args.no_trace)
    except CredentialsError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2


def run_one_role(parser, args, sc, out: Path, record) -> int:
    from runtime.groups import groups_of
    from runtime.roles import parse_role, role_main, role_options
    try:
        parse_role(args.role, groups_of(sc))
    except ValueError as e:
        parser.error(str(e))
    if not args.run_id:
        parser.error("--role needs --run-id (the same for every role of the run)")
    if args.role == "logger" and record is None:
        parser.error("the logger role needs a recording (drop --no-record)")
    scheme = "tcp" if args.insecure else "tls"
    for endpoint in ([args.listen] if args.listen else []) + list(args.connect):
        if not endpoint.startswith(f"{scheme}/"):
            parser.error(f"endpoint {endpoint!r}: {'--insecure runs use tcp/' if args.insecure else 'authenticated runs use tls/'}"
                         "HOST:PORT endpoints")
    creds = None
    if not args.insecure:
        from runtime.credentials import Credentials, CredentialsError
        if args.credentials is None:
            parser.error("--role needs --credentials FILE (made by --make-credentials), or --insecure")
        try:
            creds = Credentials.load(args.credentials, args.run_id, args.role)
        except CredentialsError as e:
            parser.error(str(e))
    return role_main(args.role, role_options(sc, args.run_id, args.listen, args.connect, out, args.quiet,
                                             args.ready_timeout, args.expect_logger, record, creds,
                                             trace=not args.no_trace))

