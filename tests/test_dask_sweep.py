"""Sweeps on a Dask cluster (formation-mpc sweep --scheduler): a real `dask scheduler` and
two `dask worker` processes on loopback, started here and killed by PID afterwards; the
sweep's runs.csv and sweep.csv equal the local pool's (wall times aside), and a run that
fails is tried once more, then marked failed, on the cluster and in the local pool, while
the others go on."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from broker_free_sim import scenario
from experiments import dispatch, sweep
from runtime.launcher import free_ports
from tests import dispatch_jobs
from tests.support import ROOT, pid_alive, wait_for

distributed = pytest.importorskip("distributed", reason="Dask distributed is in the test extra")

TINY = ["paper_tuned", "--grid", "drop=0,0.5", "--seeds", "0", "1", "--duration", "1", "--particles", "10",
        "--generations", "5"]
TIMED = {"wall_s", "step_ms"}  # wall-clock figures: they differ between any two sweeps


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """The address of a scheduler with two single-thread workers, all on 127.0.0.1."""
    logs = tmp_path_factory.mktemp("dask")
    port = free_ports(1)[0]
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    argvs = [[*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
              "--idle-timeout", "300"]]
    argvs += [[*dask, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
               "--name", f"w{i}", "--death-timeout", "60"] for i in range(2)]
    procs = []
    try:
        for i, argv in enumerate(argvs):
            with open(logs / f"{i}.log", "w") as log:  # the child keeps its own descriptor
                procs.append(subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                              start_new_session=True))
        with distributed.Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):  # workers first, then the scheduler
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
        for p in procs:
            if not wait_for(lambda: not pid_alive(p.pid), 10):
                os.kill(p.pid, signal.SIGKILL)
            p.wait(10)


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def untimed(table: list[dict]) -> list[dict]:
    """The rows without their wall-clock columns, run folders by name (the sweeps' folders differ)."""
    return [{k: (Path(v).name if k == "run_dir" else v) for k, v in r.items()
             if k not in TIMED and not k.startswith("step_ms")} for r in table]


def test_a_sweep_on_the_cluster_equals_the_local_one(scheduler, tmp_path, capsys):
    assert sweep.main([*TINY, "--jobs", "2", "--out", str(tmp_path / "local")]) == 0
    t0 = time.perf_counter()
    assert sweep.main([*TINY, "--scheduler", scheduler, "--out", str(tmp_path / "dask")]) == 0
    assert "on the Dask cluster at " + scheduler in capsys.readouterr().err
    local, remote = rows(tmp_path / "local" / "runs.csv"), rows(tmp_path / "dask" / "runs.csv")
    assert len(remote) == 4 and all(r["status"] == "ok" and r["attempts"] == "1" for r in remote)
    assert untimed(remote) == untimed(local)
    assert untimed(rows(tmp_path / "dask" / "sweep.csv")) == untimed(rows(tmp_path / "local" / "sweep.csv"))
    with distributed.Client(scheduler, timeout=30) as client:  # the workers ran them, not this process
        ran = client.run_on_scheduler(lambda dask_scheduler: sum(
            sum(p.state_counts.values()) for name, p in dask_scheduler.task_prefixes.items() if name == "run_point"))
    assert ran >= 4, f"the scheduler saw {ran} run_point tasks ({time.perf_counter() - t0:.1f} s)"


def test_a_failing_run_is_tried_twice_on_the_cluster_and_the_sweep_goes_on(scheduler, tmp_path):
    good = scenario.load("paper_tuned", {"duration": 1.0, "swarm.particles": 10, "swarm.generations": 5}).source
    runs = [dispatch.Job("broken", ({"dt": -1.0}, "inprocess", str(tmp_path / "broken"))),
            dispatch.Job("good", (good, "inprocess", str(tmp_path / "good")))]
    retried = []
    with dispatch.cluster(scheduler) as client:
        got = dict(dispatch.on_dask(client, sweep.run_point, runs, lambda k, r: retried.append(k)))
        flaky = dict(dispatch.on_dask(client, dispatch_jobs.fail_once,
                                      [dispatch.Job("flaky", (str(tmp_path / "flaky"), "raise"))],
                                      lambda k, r: retried.append(k)))
    assert (got["broken"]["status"], got["broken"]["attempts"]) == ("failed", 2) and "dt" in got["broken"]["error"]
    assert (got["good"]["status"], got["good"]["attempts"]) == ("ok", 1)
    assert (tmp_path / "good" / "summary.json").exists()
    assert (flaky["flaky"]["status"], flaky["flaky"]["attempts"]) == ("ok", 2)  # a worker's exception, then fine
    assert sorted(retried) == ["broken", "flaky"]


def test_the_local_pool_retries_a_failed_row_and_a_dead_worker_once(tmp_path):
    jobs = [dispatch.Job("row", (str(tmp_path / "row"), "row")), dispatch.Job("die", (str(tmp_path / "die"), "die")),
            dispatch.Job("never", ("no luck",))]
    fns = {"never": dispatch_jobs.always_fail}
    got = {}
    for job in jobs:  # one pool each: the dying worker must not take the others' runs with it here
        got.update(dispatch.on_pool(fns.get(job.key, dispatch_jobs.fail_once), [job], 1))
    assert {k: (r["status"], r["attempts"]) for k, r in got.items()} == {
        "row": ("ok", 2), "die": ("ok", 2), "never": ("failed", 2)}
    assert got["never"]["error"] == "no luck"


def test_an_unreachable_scheduler_exits_1_naming_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(dispatch, "CONNECT_TIMEOUT_S", 1.0)
    address = f"tcp://127.0.0.1:{free_ports(1)[0]}"
    assert sweep.main([*TINY, "--scheduler", address, "--out", str(tmp_path / "s")]) == 1
    assert f"--scheduler {address}: no Dask scheduler answered" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv, named", [
    (["--scheduler", "localhost"], "--scheduler"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--jobs", "2"], "--jobs"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--runtime", "distributed"], "--scheduler"),
])
def test_bad_scheduler_flags_exit_2_naming_them(argv, named, capsys):
    with pytest.raises(SystemExit) as e:
        sweep.main([*TINY, *argv])
    assert e.value.code == 2 and named in capsys.readouterr().err
