"""The installed command, formation-mpc: its version, every subcommand's --help with an
example, a bad flag or value refused with status 2 naming it, and run and plan-hosts
from a folder that is not the clone's (the scenarios ship inside the package)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from formation_mpc import __version__, main
from tests.support import summary

COMMANDS = list(main.COMMANDS)
TINY = ["--duration", "1", "--particles", "10", "--generations", "5"]
REQUIRED = {"replay": ["RUN_DIR"], "compare": ["SWEEP_DIR", "--baseline", "drop=0"],
            "plan-hosts": ["hosts.toml", "--run-id", "x"]}  # what a command needs before it looks at the flags


def call(argv, capsys) -> tuple[int, str, str]:
    """main.main(argv): (status, stdout, stderr), argparse's exits included."""
    try:
        status = main.main(argv)
    except SystemExit as e:
        status = e.code
    out = capsys.readouterr()
    return status, out.out, out.err


def test_version_is_the_package_metadata(capsys):
    status, out, _ = call(["--version"], capsys)
    assert status == 0 and out.strip() == f"formation-mpc {__version__}" and __version__ != "0+unknown"


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_help_shows_an_example(command, capsys):
    status, out, _ = call([command, "--help"], capsys)
    assert status == 0 and out.startswith(f"usage: formation-mpc {command}")
    examples = [line for line in out.splitlines() if line.strip().startswith(f"formation-mpc {command} ")]
    assert examples, f"formation-mpc {command} --help shows no example"


def test_the_top_level_help_lists_every_command_with_an_example(capsys):
    status, out, _ = call(["--help"], capsys)
    assert status == 0
    for command in COMMANDS:
        assert f"\n  {command} " in out and f"\n  formation-mpc {command} " in out


@pytest.mark.parametrize("command", COMMANDS)
def test_an_unknown_flag_exits_2_naming_it(command, capsys):
    status, _, err = call([command, *REQUIRED.get(command, []), "--no-such-flag"], capsys)
    assert status == 2 and "--no-such-flag" in err


@pytest.mark.parametrize("argv, named", [
    (["run", "--duration", "soon"], "--duration"),
    (["run", "--inprocess", "--particles", "0", "--no-record"], "--particles"),
    (["run", "no_such_scenario", "--inprocess"], "no_such_scenario"),
    (["sweep", "--grid", "drop=2"], "--grid drop=2"),
    (["sweep", "--jobs", "0"], "--jobs"),
    (["sweep", "--scheduler", "8786"], "--scheduler"),
    (["compare", "/no/such/sweep", "--baseline", "drop=0"], "/no/such/sweep"),
    (["controllers", "--variants", "cpso-9000"], "--variants"),
    (["calibrate", "--duration", "-1"], "--duration"),
    (["model-check", "--seeds", "0"], "seeds"),
    (["replay", "/no/such/run"], "/no/such/run"),
    (["plan-hosts", "/no/such/hosts.toml", "--run-id", "x"], "/no/such/hosts.toml"),
    (["bogus"], "bogus"),
    (["--bogus"], "--bogus"),
], ids=lambda x: x if isinstance(x, str) else " ".join(x))
def test_a_bad_value_exits_2_naming_it(argv, named, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    status, _, err = call(argv, capsys)
    assert status == 2 and named in err
    assert list(tmp_path.iterdir()) == []  # nothing was written


def test_run_finds_a_shipped_scenario_from_any_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main.main(["run", "swap", "--inprocess", "--no-record", "--quiet", *TINY, "--out", "out"]) == 0
    s = summary(tmp_path / "out")
    assert s["scenario"] == "swap" and s["robots"] == 4 and s["ticks"] == 10


def test_plan_hosts_writes_a_start_script_that_calls_the_installed_module(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "hosts.toml").write_text('[[host]]\nname = "a"\naddress = "127.0.0.1"\n'
                                         'roles = ["plant", "agent:0", "agent:1", "agent:2"]\n')
    assert main.main(["plan-hosts", "hosts.toml", "paper_tuned", "--run-id", "demo", "--out", "plan",
                      "--no-record", "--duration", "3"]) == 0
    script = (tmp_path / "plan" / "a" / "start.sh").read_text()
    runs = [line for line in script.splitlines() if "-m formation_mpc run" in line]
    assert len(runs) == 1 and runs[0].startswith('exec "$PYTHON" -m formation_mpc run paper_tuned --duration 3.0')
    assert "--host-roles" in runs[0]  # one process forks the host's four roles
    roles = json.loads((tmp_path / "plan" / "a" / "roles.json").read_text())["roles"]
    assert [r["role"] for r in roles] == ["plant", "agent:0", "agent:1", "agent:2"]


SCRIPT = shutil.which("formation-mpc", path=str(Path(sys.executable).parent)) or shutil.which("formation-mpc")


@pytest.mark.skipif(SCRIPT is None, reason="the formation-mpc script is not installed in this environment")
def test_the_installed_script_and_python_m_agree(tmp_path):
    script = SCRIPT
    for argv in ([script, "--version"], [sys.executable, "-m", "formation_mpc", "--version"]):
        p = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert (p.returncode, p.stdout.strip()) == (0, f"formation-mpc {__version__}")
