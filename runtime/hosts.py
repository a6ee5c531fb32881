"""One description of a run over several machines: a hosts file says which role runs
where; `formation-mpc plan-hosts HOSTS.toml SCENARIO --run-id ID --out DIR [flags]` makes
the run's credentials and writes, per host, a folder with its roles' credentials and a
`start.sh` that starts them, each with its --listen and --connect endpoints (roles.json),
forked from one process that loaded their modules and kernels once, as the local
launcher does.

    [[host]]
    name = "a"                      # the folder of its script and credentials
    address = "10.0.0.1"            # where the other hosts reach it; its roles listen there
    roles = ["plant", "logger"]
    port = 7447                     # optional (default 7447): its roles take port, port + 1, ...

Every role of the scenario (the plant, each agent:<j>) is placed on exactly one host;
the logger is optional, and best beside the plant (a cut between them stalls the plant:
plan_main warns). With `--agents-per-process K` the agent roles are the run's processes of
K robots (agents:<first>-<last>, runtime/groups.py): a hosts file places those. The links follow the graph, as on one machine (runtime/topology.py:
each agent with the plant, the logger and its neighbours; peers do not relay for each
other): in the order of the file, each role connects to the roles it links to that come
before it, so each link is made once, by the later role, and a role started before the
ones it connects to retries until they are up.

The scripts set ZENOH_RUNTIME (unless it is set) to one app and one tx thread without
handing Zenoh's receive tasks over to the app thread as runtime/transport.py does. After
a real 2 s cut of one host's link (bench/hosts.py cut), with that hand-over the plant
stepped no tick from the lease until the link was back (3 runs of 3, --zenoh-runtime
transport); with this setting the uncut roles stepped on through the cut (3 runs of 3).
On one machine the hand-over is kept: it makes the loopback step about 10 % faster.
"""

from __future__ import annotations

import ipaddress
import json
import re
import shlex
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

from runtime import cli, topology
from runtime.credentials import credentials_file
from runtime.credentials import roles as roles_of_run
from runtime.groups import agent_groups, groups_of
from runtime.roles import parse_role

DEFAULT_PORT = 7447
# The Zenoh threads start.sh sets (unless the user set ZENOH_RUNTIME): runtime/transport.py's
# ZENOH_RUNTIME, one app and one tx worker, without its hand-over of the rx, net and acc tasks to
# the app thread. Not the same string on purpose: across machines the hand-over stalled the plant
# through a cut link (bench/hosts.py cut, --zenoh-runtime script against transport; module docstring).
ZENOH_RUNTIME_ACROSS_HOSTS = "(app: (worker_threads: 1), tx: (worker_threads: 1))"
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,62}")
HOSTNAME = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


class HostsError(ValueError):
    """A hosts file that cannot be planned; the message names the file and the field (exit status 2)."""


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    roles: tuple[str, ...]
    port: int = DEFAULT_PORT


@dataclass(frozen=True)
class Placement:
    """One role of the run: its host, the endpoint it listens on, those it connects to."""

    role: str
    host: Host
    listen: str
    connect: tuple[str, ...]


# ---------------------------------------------------------------- reading the hosts file


def load(path: Path, robots: int, groups=None) -> list[Host]:
    """The hosts of a hosts file, checked against a scenario of `robots` robots held by the
    agent processes `groups` (runtime/groups.py; default one per robot)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as e:
        raise HostsError(f"hosts file {path}: cannot read it ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise HostsError(f"hosts file {path}: not valid TOML ({e})") from None
    return parse(raw, robots, str(path), groups)


def parse(raw: dict, robots: int, where: str = "hosts file", groups=None) -> list[Host]:
    groups = agent_groups(robots) if groups is None else groups

    def bad(field: str, problem: str):
        return HostsError(f"{where}: {field}: {problem}")

    unknown = sorted(set(raw) - {"host"})
    if unknown:
        raise bad(unknown[0], "unknown key (a hosts file has only [[host]] tables)")
    tables = raw.get("host")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise bad("host", "expected one [[host]] table per machine, at least one")
    hosts, placed, names, ports = [], {}, set(), {}
    for n, t in enumerate(tables):
        field = f"host[{n}]"
        unknown = sorted(set(t) - {"name", "address", "roles", "port"})
        if unknown:
            raise bad(f"{field}.{unknown[0]}", "unknown key (expected name, address, roles, port)")
        for key in ("name", "address", "roles"):
            if key not in t:
                raise bad(f"{field}.{key}", "missing")
        name = t["name"]
        if not isinstance(name, str) or not NAME.fullmatch(name):
            raise bad(f"{field}.name", f"got {name!r}, expected letters, digits, '_', '.', '-' (a folder name)")
        if name in names:
            raise bad(f"{field}.name", f"{name!r} names two hosts")
        names.add(name)
        address = t["address"]
        if not isinstance(address, str) or not valid_address(address):
            raise bad(f"{field}.address", f"got {address!r}, expected an IP address or a host name")
        roles = t["roles"]
        if not isinstance(roles, list) or not roles or not all(isinstance(r, str) for r in roles):
            raise bad(f"{field}.roles", "expected a non-empty list of roles: plant, logger, agent:<j> "
                      "(agents:<first>-<last> with --agents-per-process)")
        for role in roles:
            try:
                parse_role(role, groups)
            except ValueError as e:
                raise bad(f"{field}.roles", str(e)) from None
            if role in placed:
                raise bad(f"{field}.roles", f"{role} is placed on host {placed[role]!r} already")
            placed[role] = name
        port = t.get("port", DEFAULT_PORT)
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65536 - len(roles):
            raise bad(f"{field}.port", f"got {port!r}, expected an integer with port + {len(roles) - 1} <= 65535")
        for p in range(port, port + len(roles)):
            if (address, p) in ports:
                raise bad(f"{field}.port", f"{address}:{p} is taken by host {ports[address, p]!r}")
            ports[address, p] = name
        hosts.append(Host(name, address, tuple(roles), port))
    missing = [r for r in roles_of_run(robots, logger=False, groups=groups) if r not in placed]
    if missing:
        raise bad("roles", f"{', '.join(missing)} placed on no host (every role but the logger must be)")
    return hosts


def valid_address(address: str) -> bool:
    try:
        ipaddress.ip_address(address)
        return True
    except ValueError:
        return bool(HOSTNAME.fullmatch(address)) and len(address) <= 253


def endpoint(scheme: str, address: str, port: int) -> str:
    host = f"[{address}]" if ":" in address else address  # an IPv6 address
    return f"{scheme}/{host}:{port}"


def place(hosts: list[Host], neighbours, scheme: str = "tls", groups=None) -> list[Placement]:
    """Every role with its endpoint; in the file's order each connects to the roles before
    it that it links to (runtime/topology.py, for the graph `neighbours` and the agent
    processes `groups`)."""
    logger = any("logger" in h.roles for h in hosts)
    listen = {role: endpoint(scheme, host.address, host.port + n)
              for host in hosts for n, role in enumerate(host.roles)}
    connects = topology.connects(neighbours, logger, order=listen, groups=groups)  # listen: the file's order
    return [Placement(role, host, listen[role], tuple(listen[r] for r in connects[role]))
            for host in hosts for role in host.roles]


# ---------------------------------------------------------------- writing the plan


def scenario_argv(scenario, args) -> list[str]:
    """The scenario and its flags as given (parsed `args`: runtime/cli.py's words), to repeat on every host."""
    return ([str(scenario)] if scenario is not None else []) + cli.words(args)


def host_roles(placements: list[Placement], has_logger: bool) -> dict:
    """A host's roles.json: each role with its endpoints and its credentials file (beside it)."""
    roles = []
    for p in placements:
        r = {"role": p.role, "listen": p.listen, "connect": list(p.connect), "credentials": credentials_file(p.role)}
        if p.role == "plant" and has_logger:
            r["expect_logger"] = True
        roles.append(r)
    return {"roles": roles}


def start_script(host: Host, run_id: str, scenario_args: list[str], ready_timeout: float | None,
                 record: str | None) -> str:
    """A host's start.sh: one process that preloads the roles' modules and kernels and forks
    each role of roles.json from there (runtime/launcher.py run_host), as the local
    launcher does, instead of an interpreter per role."""
    extra = []
    if ready_timeout is not None:
        extra += ["--ready-timeout", repr(ready_timeout)]
    if record:
        extra += ["--record", record]
    words = [*scenario_args, "--run-id", run_id, *extra]
    line = " ".join(shlex.quote(w) for w in words)
    lines = [
        "#!/bin/sh",
        f"# formation-mpc run {run_id}: the roles of host {host.name} ({', '.join(host.roles)}), in roles.json.",
        f"# Made by formation-mpc plan-hosts. Copy this folder to {host.name} only (it holds the roles'",
        "# credentials) and run it there, where formation-mpc is installed: sh PATH/TO/THIS/start.sh",
        f"# Outputs in $OUT (default runs/{run_id}); PYTHON (default python3) runs formation_mpc. One process",
        "# loads the roles' modules and kernels once and forks each role from there; Ctrl-C or SIGTERM stops",
        "# every role of this host; the status is the first failure's.",
        'HERE=$(cd "$(dirname "$0")" && pwd)',
        'PYTHON=${PYTHON:-python3}',
        "# Zenoh's receive, network and accept tasks on their own threads (not handed over to one",
        "# app thread as runtime/transport.py does for many peers on one machine): with that",
        "# hand-over a cut link stalled the whole session until the link came back (bench/hosts.py).",
        f'export ZENOH_RUNTIME="${{ZENOH_RUNTIME:-{ZENOH_RUNTIME_ACROSS_HOSTS}}}"',
        f'OUT=${{OUT:-runs/{shlex.quote(run_id)}}}',
        f'exec "$PYTHON" -m formation_mpc run {line} --host-roles "$HERE/roles.json" --out "$OUT"',
    ]
    return "\n".join(lines) + "\n"


def write_plan(hosts: list[Host], neighbours, run_id: str, scenario_args: list[str], out: Path, credentials: dict,
               ready_timeout: float | None = None, record: str | None = None, groups=None) -> dict[str, Path]:
    """Each host's folder in `out` (its start.sh, its roles' credentials, mode 0600); the scripts by host."""
    placements = place(hosts, neighbours, groups=groups)
    has_logger = any(p.role == "logger" for p in placements)
    scripts = {}
    for host in hosts:
        folder = out / host.name
        folder.mkdir(parents=True, exist_ok=True)
        mine = [p for p in placements if p.host is host]
        for p in mine:
            credentials[p.role].save(folder / credentials_file(p.role))
        (folder / "roles.json").write_text(json.dumps(host_roles(mine, has_logger), indent=2) + "\n")
        script = folder / "start.sh"
        script.write_text(start_script(host, run_id, scenario_args, ready_timeout, record))
        script.chmod(0o755)
        scripts[host.name] = script
    return scripts


def plan_main(parser, args, sc) -> int:
    """formation-mpc plan-hosts HOSTS SCENARIO --run-id ID [--out DIR] [flags] (or run --plan-hosts): status 0,
    or 2 for a bad hosts file (the message names the file and the field)."""
    from runtime.certificates import make  # noqa: PLC0415
    if not args.run_id:
        parser.error("--plan-hosts needs --run-id (the id every role of the run will use)")
    if not NAME.fullmatch(args.run_id):
        parser.error(f"--run-id {args.run_id!r}: expected letters, digits, '_', '.', '-' (it names keys and files)")
    if args.insecure:
        parser.error("--plan-hosts makes credentials for an authenticated run: drop --insecure")
    try:
        hosts = load(args.plan_hosts, sc.robots, groups_of(sc))
    except HostsError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    if args.no_record and any("logger" in h.roles for h in hosts):
        parser.error(f"{args.plan_hosts} places a logger, which needs a recording: drop --no-record")
    plant_host = next(h for h in hosts if "plant" in h.roles)
    logger_host = next((h for h in hosts if "logger" in h.roles), plant_host)
    if logger_host is not plant_host:
        print(f"{parser.prog}: warning: the logger is on host {logger_host.name!r}, the plant on {plant_host.name!r}: "
              f"if the link between them goes down, the plant's puts to the logger wait on it (up to Zenoh's 5 s block "
              f"timeout), and so does the run; put the logger beside the plant", file=sys.stderr)
    out = args.out or Path(f"hosts-{args.run_id}")
    roles = [r for h in hosts for r in h.roles]
    scripts = write_plan(hosts, sc.neighbours, args.run_id, scenario_argv(args.scenario, args), out, make(args.run_id, roles),
                         None if args.ready_timeout == parser.get_default("ready_timeout") else args.ready_timeout,
                         None if args.record is None else str(args.record), groups_of(sc))
    print(f"{parser.prog}: run {args.run_id}: copy each folder of {out}/ to its host only (it holds the roles' "
          "credentials), then run there, where formation-mpc is installed:")
    for name, script in scripts.items():
        print(f"  {name}: sh {script}")
    return 0
