"""Where a sweep's runs execute: a pool of local processes (the default) or a Dask cluster
(`--scheduler tcp://HOST:8786`). Either way a run is one call of a function that returns
its row and never raises; a row that is not ok (the run failed, or its worker died) is run
once more and the second row stands, so a flaky worker costs no point and a broken point
costs two tries, never the sweep. Dask is imported only for a cluster: the core install
has none."""

from __future__ import annotations

import multiprocessing as mp
import os
import re
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Hashable, Iterator

ATTEMPTS = 2  # a failed run is tried once more
ADDRESS = re.compile(r"(tcp|tls|ws|wss|ucx)://[^\s/:]+:\d{1,5}")
CONNECT_TIMEOUT_S = 10.0


class DispatchError(RuntimeError):
    """The cluster cannot be reached, or has no Dask: the sweep stops before its first run."""


@dataclass(frozen=True)
class Job:
    """One run: a key for its row, and the arguments of the run function."""

    key: Hashable
    args: tuple


def failed(error: str) -> dict:
    return {"status": "failed", "error": error}


def scheduler_address(text: str) -> str:
    """A Dask scheduler's address as --scheduler takes it; ValueError names what is expected."""
    if not ADDRESS.fullmatch(text):
        raise ValueError(f"{text!r}: expected a Dask scheduler address PROTOCOL://HOST:PORT, e.g. tcp://10.0.0.5:8786")
    return text


def threads_per_run(workers: int) -> int:
    """A run's share of this machine's cores when `workers` run at once: each run's compiled
    kernels take that many threads. More threads than cores is ruinous with OpenMP's
    barriers: two in-process runs of 2 threads each on 2 cores took 8-19 s where one took
    0.12 s (a short swap run)."""
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def _pool_worker(sweep_pid: int) -> None:
    """A pool worker's start: it ends when the sweep does (its parent-death signal), even
    after a SIGKILL of the sweep, and never outlives it (no orphans)."""
    from runtime.signals import term_with_parent  # noqa: PLC0415
    term_with_parent()
    if os.getppid() != sweep_pid:  # the sweep died before the signal was asked for
        os._exit(1)


def on_pool(fn: Callable, jobs: list[Job], workers: int, on_retry=None) -> Iterator[tuple[Hashable, dict]]:
    """(key, row) of each job as it ends, run in spawned processes, `workers` at a time,
    each of which ends with this one. A worker that dies breaks the pool: the runs it took
    with it are retried in a fresh one."""
    attempts = {job.key: 0 for job in jobs}
    queue, pending, pool = list(jobs), {}, None
    try:
        while queue or pending:
            if queue and pool is None:
                pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                           initializer=_pool_worker, initargs=(os.getpid(),))
            for job in queue:
                attempts[job.key] += 1
                pending[pool.submit(fn, *job.args)] = job
            queue = []
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            broken = False
            for fut in done:
                job = pending.pop(fut)
                try:
                    row = fut.result()
                except BrokenProcessPool as e:
                    row, broken = failed(f"worker process died ({e})"), True
                if row["status"] != "ok" and attempts[job.key] < ATTEMPTS:
                    queue.append(job)
                    if on_retry:
                        on_retry(job.key, row)
                else:
                    yield job.key, {**row, "attempts": attempts[job.key]}
            if broken:
                pool.shutdown(wait=False, cancel_futures=True)
                pool = None
    finally:
        for fut in pending:
            fut.cancel()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def cluster(address: str):
    """A Dask client of the scheduler at `address`, closed on leaving; DispatchError when
    Dask is not installed or no scheduler answers in CONNECT_TIMEOUT_S."""
    try:
        from dask.distributed import Client  # noqa: PLC0415
    except ImportError:
        raise DispatchError("--scheduler needs Dask distributed: pip install 'formation-mpc[dask]'") from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as e:
        raise DispatchError(f"--scheduler {address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                            f"({type(e).__name__}: {e})") from None
    try:
        yield client
    finally:
        client.close()


def on_dask(client, fn: Callable, jobs: list[Job], on_retry=None) -> Iterator[tuple[Hashable, dict]]:
    """(key, row) of each job as it ends, run on the cluster's workers (as many at once as
    they have threads). An exception on a worker, or a worker lost with the run, is a failed
    row, retried like any other."""
    from dask.distributed import as_completed  # noqa: PLC0415
    attempts = {job.key: 0 for job in jobs}
    pending = {}

    def submit(job: Job):
        attempts[job.key] += 1
        fut = client.submit(fn, *job.args, pure=False)  # impure: a retry is a new task, not the same result
        pending[fut] = job
        return fut

    finished = as_completed([submit(job) for job in jobs], loop=client.loop)
    try:
        for fut in finished:
            job = pending.pop(fut)
            try:
                row = fut.result()
            except Exception as e:  # noqa: BLE001 -- whatever happened on the worker is the row's error
                row = failed(f"{type(e).__name__} on the cluster: {e}")
            if row["status"] != "ok" and attempts[job.key] < ATTEMPTS:
                finished.add(submit(job))
                if on_retry:
                    on_retry(job.key, row)
            else:
                yield job.key, {**row, "attempts": attempts[job.key]}
    finally:
        if pending:
            client.cancel(list(pending))
