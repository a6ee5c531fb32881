"""Every command block the README and docs/ show, run in a short form, so that no command
goes stale: bash expands each block (its loops, variables and line continuations) with the
project's commands replaced by a recorder, then each recorded command runs here, in a
folder of its own per page. In-process runs, sweeps, comparisons, plots, bags and plans
run for real, shortened (`--duration 1 --particles 10 --generations 5`, two seeds, no
recording; a sweep's runs one after another in this process); what would take minutes
or more than this machine (distributed runs, benchmarks, calibration, a Dask cluster)
has its flags and values parsed by its own parser and its scenario loaded, and so have
the commands after it in the block that name its output folder (their scenario not
loaded: it may name that folder). NOT_RUN says what is never run, and why; a block may
say more in an HTML comment on the line before it: `<!-- doc-test: parse (why) -->` or
`skip (why)`."""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support import ROOT

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELLS = {"bash", "sh", "shell", "console"}
RECORDED = ("python3", "python", "formation-mpc", "pip", "mkdocs", "ros2", "rerun", "dask")
NOT_RUN = {  # a command's first words: why the doc test never runs it
    ("-m", "pip"): "installs packages (.ci/run installs the project)",
    ("pip",): "installs packages (.ci/run installs the project)",
    ("-m", "pytest"): "the test suite itself",
    ("mkdocs",): "builds or serves this site (.ci/run builds it strict)",
    ("ros2",): "needs a ROS 2 install (tests/test_bag.py reads the bags with two readers)",
    ("rerun",): "opens the viewer",
    ("dask",): "starts a cluster that stays up (tests/test_dask_sweep.py starts one on loopback)",
}
PARSED_ONLY = {  # subcommands and modules whose short form would still take minutes
    "controllers": "real runs of every variant (tests/test_central.py and others run the controllers)",
    "calibrate": "real distributed runs in the wall-clock modes",
    "model-check": "real distributed runs in the wall-clock modes",
    "bench": "a benchmark: minutes of measurements",
}
SHORT = {"--duration": "1", "--particles": "10", "--generations": "5"}
END = "\x1e"  # ends a recorded command's words


@dataclass(frozen=True)
class Block:
    page: Path
    line: int
    text: str
    note: str  # the doc-test comment before it, if any

    def __str__(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def command_blocks(page: Path) -> list[Block]:
    """The fenced blocks of a page that hold shell commands: labelled bash (or sh, shell,
    console), or unlabelled and starting with one of the project's commands."""
    lines, blocks, i = page.read_text().splitlines(), [], 0
    while i < len(lines):
        fence = re.match(r"\s*(```+)\s*(\S*)", lines[i])
        if not fence:
            i += 1
            continue
        end = next(j for j in range(i + 1, len(lines)) if lines[j].strip().startswith(fence.group(1)))
        body = "\n".join(lines[i + 1:end])
        first = (body.strip().split() or [""])[0]
        before = next((lines[j].strip() for j in range(i - 1, -1, -1) if lines[j].strip()), "")
        note = re.fullmatch(r"<!--\s*doc-test:\s*(.*?)\s*-->", before)
        if fence.group(2) in SHELLS or (not fence.group(2) and first in RECORDED):
            blocks.append(Block(page, i + 1, body, note.group(1) if note else ""))
        i = end + 1
    return blocks


BLOCKS = [b for page in PAGES for b in command_blocks(page)]


def expand(block: Block, folder: Path) -> list[list[str]]:
    """The block's commands as bash would run them, recorded instead of run: each of the
    project's commands becomes its words; anything else that is not a shell builtin is
    recorded as ['?', ...] (PATH is empty), so that the test names it."""
    log = folder / ".commands"
    log.write_text("")
    recorder = "".join(f'{name}() {{ printf "%s\\0" {name} "$@" "{END}" >> "$LOG"; }}\n' for name in RECORDED)
    recorder += f'command_not_found_handle() {{ printf "%s\\0" "?" "$@" "{END}" >> "$LOG"; }}\n'
    p = subprocess.run([shutil.which("bash") or "/bin/bash", "--noprofile", "--norc", "-c", recorder + block.text
                        + "\nwait\n"], cwd=folder, env={"LOG": str(log), "PATH": "", "HOME": str(folder)},
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, f"{block}: bash could not expand the block: {p.stderr}"
    words = log.read_text().split("\0")
    commands, current = [], []
    for w in words:
        if w == END:
            commands.append(current)
            current = []
        elif w or current:
            current.append(w)
    return commands


def target(argv: list[str]) -> tuple[str, list[str]] | None:
    """(what the command runs, its arguments): a formation-mpc subcommand ('run', 'sweep',
    ...) or a module ('viz.bag', 'bench.soak', ...); None for what NOT_RUN names."""
    words = argv[1:] if argv[0] in ("python3", "python") else argv
    if any(tuple(words[:len(k)]) == k or tuple(argv[:len(k)]) == k for k in NOT_RUN):
        return None
    if argv[0] == "formation-mpc":
        return ("formation-mpc", words[1:]) if not words[1:] or words[1].startswith("-") else (words[1], words[2:])
    if argv[0] in ("python3", "python") and words and words[0] == "launch.py":
        return "run", words[1:]
    if argv[0] in ("python3", "python") and words[:1] == ["-m"] and len(words) > 1:
        name = {"formation_mpc": "formation-mpc"}.get(words[1], words[1])
        if name.startswith("experiments."):
            return name.split(".", 1)[1].replace("_", "-"), words[2:]
        return name, words[2:]
    raise AssertionError(f"a command the doc test does not know: {shlex.join(argv)}")


def entry(name: str):
    """The main(argv) behind a subcommand or module."""
    from formation_mpc import main as command
    if name == "formation-mpc":
        return command.main
    if name in command.COMMANDS:
        return importlib.import_module(command.COMMANDS[name][0]).main
    return importlib.import_module(name).main


def why_not_run(name: str, args: list[str]) -> str | None:
    """Why this command is parsed rather than run (None: it runs, shortened)."""
    if name in PARSED_ONLY or name.split(".")[0] in PARSED_ONLY:
        return PARSED_ONLY.get(name) or PARSED_ONLY[name.split(".")[0]]
    if name == "run" and "--inprocess" not in args and not {"--plan-hosts", "--make-credentials"} & set(args):
        return "a distributed run: Zenoh peer processes (tests/test_distributed.py runs them)"
    if name == "replay" or (name == "run" and "--replay" in args):
        return "a replay needs a distributed run's trace"
    if name == "sweep" and ("--scheduler" in args or "distributed" in args):
        return "a sweep on a cluster, or of distributed runs"
    return None


def shortened(name: str, args: list[str]) -> list[str]:
    """A run or sweep cut to its short form (SHORT, no recording, two seeds); a plan, its
    credentials and any other command as they are."""
    if name not in ("run", "sweep") or {"--plan-hosts", "--make-credentials"} & set(args):
        return args
    grid = {g.split("=")[0] for flag, g in zip(args, args[1:]) if flag == "--grid"}
    dropped = {f for f in SHORT if f[2:] not in grid} | {"--record", "--seeds", "--seed-count", "--jobs"}
    out, i = [], 0
    while i < len(args):
        if args[i] in dropped:  # the flag and its values
            i += 1
            while i < len(args) and not args[i].startswith("--"):
                i += 1
        elif args[i] in ("--no-record", "--quiet"):
            i += 1
        else:
            out.append(args[i])
            i += 1
    out += [x for flag in sorted(dropped & set(SHORT)) for x in (flag, SHORT[flag])]
    return out + (["--no-record", "--quiet"] if name == "run" else ["--seeds", "0", "1", "--jobs", "2"])


def call(fn, args: list[str]) -> int:
    try:
        return fn(args)
    except SystemExit as e:  # argparse's --help and --version, or its errors
        return e.code


class Parsed(Exception):
    """Raised by the parser wrapper once a command's arguments are parsed."""

    def __init__(self, namespace):
        self.namespace = namespace


def parse(name: str, args: list[str], monkeypatch, load: bool = True) -> None:
    """The command's own parser on its arguments (argparse exits 2 on a bad one), then (with
    `load`: not where it names a folder that no command made) its scenario and scenario
    flags loaded and checked."""
    from broker_free_sim import scenario
    from runtime import cli
    real = argparse.ArgumentParser.parse_args

    def parse_and_stop(self, argv=None, namespace=None):
        raise Parsed(real(self, argv, namespace))
    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", parse_and_stop)
        with pytest.raises(Parsed) as got:
            entry(name)(args)
    ns = got.value.namespace
    has_scenario = hasattr(ns, "scenario") and isinstance(ns.scenario, (str, type(None)))
    if load and has_scenario and hasattr(ns, cli.FLAGS[0].dest):
        scenario.load(ns.scenario, cli.overrides(ns))


@pytest.fixture(scope="module")
def kernels():
    """The numba kernels loaded once (or compiled), not in each page's first run."""
    from broker_free_sim import scenario
    from runtime.roles import load_run_kernels
    load_run_kernels(scenario.load("paper_tuned"))


def serial(fn, jobs, workers, on_retry=None):
    """dispatch.on_pool without the pool: the docs' sweeps run here, one run after another,
    with the kernels this process has loaded (tests/test_sweep.py and test_dask_sweep.py
    check the pool itself)."""
    for job in jobs:
        yield job.key, {**fn(*job.args), "attempts": 1}


def test_the_docs_show_command_blocks():
    assert len(BLOCKS) >= 8 and {b.page.name for b in BLOCKS} >= {"README.md", "cli.md", "ros2.md", "hosts.md"}


@pytest.mark.parametrize("block", BLOCKS, ids=str)
def test_a_command_block_runs(block, kernels, tmp_path, monkeypatch, capsys):
    if block.note.startswith("skip"):
        pytest.skip(f"{block}: {block.note}")
    run_block(block, tmp_path, monkeypatch, capsys)


@pytest.mark.parametrize("text", [
    "python3 launch.py paper_tuned --no-such-flag",                  # parsed only: a distributed run
    "python3 launch.py --inprocess --drop 2",                        # run: exits 2
    "formation-mpc sweep --grid drop=0,2",                           # a grid value out of range
    "python3 -m bench.no_such_benchmark",                            # a module that is gone
    "ls runs/",                                                      # not one of the project's commands
])
def test_a_stale_command_fails_the_doc_test(text, kernels, tmp_path, monkeypatch, capsys):
    with pytest.raises((AssertionError, SystemExit, ImportError, ValueError)):
        run_block(Block(ROOT / "README.md", 0, text, ""), tmp_path, monkeypatch, capsys)


def run_block(block: Block, folder: Path, monkeypatch, capsys) -> None:
    """Each command of the block, run shortened or parsed, in `folder`; AssertionError (or
    the parser's SystemExit) names the first that fails."""
    from experiments import dispatch
    monkeypatch.setattr(dispatch, "on_pool", serial)
    monkeypatch.chdir(folder)
    (folder / "docs").mkdir(exist_ok=True)  # pages write figures to docs/ (paper.md)
    for data in hosts_files(block.page):
        (folder / "hosts.toml").write_text(data)
    commands = expand(block, folder)
    assert commands, f"{block}: no command"
    unmade: list[str] = []  # the output folders of the commands only parsed
    for argv in commands:
        assert argv[0] != "?", f"{block}: {argv[1]!r} is not a command the docs may show ({shlex.join(argv[1:])})"
        found = target(argv)
        if found is None:
            continue
        name, args = found
        needs_unmade = any(a.rstrip("/").startswith(u) for a in args for u in unmade)
        if block.note.startswith("parse") or needs_unmade or why_not_run(name, args):
            parse(name, args, monkeypatch, load=not needs_unmade)
            unmade += [v.rstrip("/") for flag, v in zip(args, args[1:]) if flag == "--out"]
            continue
        status = call(entry(name), shortened(name, args))
        out = capsys.readouterr()
        assert status == 0, f"{block}: {shlex.join(argv)} -> {status}\n{out.err[-3000:]}"


def hosts_files(page: Path) -> list[str]:
    """A page's hosts.toml, where it shows one ([[host]] tables in a toml block): its
    commands name it as hosts.toml."""
    return [m.group(1) for m in re.finditer(r"```toml\n(\[\[host\]\].*?)```", page.read_text(), re.S)
            if '"..."' not in m.group(1)][:1]  # not an abridged one (scale.md)
