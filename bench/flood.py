#!/usr/bin/env python3
"""Flood: a run under attack from inside and from outside, against the same run in peace.

Inside: an authenticated insider, a Zenoh peer holding agent 0's credentials (its own
session without access rules: an insider configures its own peer as it likes), puts
malformed and oversized payloads on every key of the run, those agent 0 may publish
(best/0, control/0, telemetry/0) and those it may not (every other robot's, the plant's),
at up to --rate puts a second for --seconds. Payloads: random bytes, cut and spliced
messages, a best of another robot on agent 0's key, ~900 kB of garbage (under the
transport's limit, over nothing the decoder allows) and 2 MB (over the transport's
message limit) now and then. Outside: a bounded storm of TCP connects to every listening
port of the run (127.0.0.1), each sending a few garbage bytes and closing.

The run: the paper scenario in sync mode, roles started by hand (launch.py --role, with
credentials from --make-credentials) so that the insider can hold agent 0's. It prints
whether metrics.csv equals the clean run's (sync mode: it must, bit for bit), the
rejections per key (from the roles' reject warnings) and in all (summary.json), what the
insider sent per key, and the step time with and without the flood.

  python3 -m bench.flood [--seconds 20] [--rate 10000] [--duration 30] [--connects 200]

Loopback only: every endpoint is 127.0.0.1; every process it starts is ended by PID.
"""

from __future__ import annotations

import argparse
import json
import re
import secrets
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

EXACT = ["--exchange-timeout", "30"]  # a stall on a loaded machine must not become a miss


def launch(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "launch.py"), *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def start_run(tmp: Path, name: str, args: list[str]):
    """Every role of a run by hand, authenticated, on loopback: (processes, endpoints, run id, credentials)."""
    from runtime.credentials import credentials_file
    from runtime.launcher import free_ports
    run_id = f"{name}-{secrets.token_hex(3)}"
    creds = tmp / f"credentials-{run_id}"
    made = subprocess.run([sys.executable, str(ROOT / "launch.py"), *args, "--run-id", run_id, "--make-credentials",
                           str(creds)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    if made.returncode != 0:
        raise SystemExit(f"flood: credentials: {made.stderr}")
    roles = ["plant", "agent:0", "agent:1", "agent:2"]
    eps = [f"tls/127.0.0.1:{port}" for port in free_ports(len(roles))]
    procs = {}
    for i, role in enumerate(roles):
        connect = ["--connect", *eps[:i]] if i else []
        procs[role] = launch(*args, "--role", role, "--run-id", run_id, "--listen", eps[i], *connect,
                             "--credentials", creds / credentials_file(role), "--quiet", "--no-record",
                             "--out", tmp / name)
    return procs, dict(zip(roles, eps)), run_id, creds


def finish(procs: dict, timeout: float) -> dict:
    """Wait for the roles (bounded), kill what is left by PID; {role: (status, stderr)}."""
    out = {}
    deadline = time.monotonic() + timeout
    try:
        for role, p in procs.items():
            _, err = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            out[role] = (p.returncode, err)
    finally:
        for role, p in procs.items():
            if p.poll() is None:
                p.kill()
                _, err = p.communicate()
                out[role] = (p.returncode, err)
    return out


def rejects_by_key(stderr: str) -> Counter:
    """The sum of the 'by key:' counts in a role's reject warnings."""
    c = Counter()
    for line in re.findall(r"by key: ([^;]*);", stderr):
        for part in line.split(", "):
            key, _, n = part.rpartition(" ")
            if n.isdigit():
                c[key] += int(n)
    return c


def payloads(rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """The insider's repertoire: (kind, bytes)."""
    from broker_free_sim.codec import encode
    from broker_free_sim.messages import Best
    good = encode(Best(1, 3, 2, np.zeros(3), np.zeros(18), 0.5, False, 7))  # robot 1's: on another's key
    return [("random", rng.bytes(int(rng.integers(1, 300)))), ("cut", good[:int(rng.integers(1, len(good)))]),
            ("spliced", good[:40] + rng.bytes(16) + good[56:]), ("other robot", good),
            ("900 kB", rng.bytes(900_000)), ("2 MB", rng.bytes(2_000_000))]


def insider(endpoints: dict, run_id: str, creds: Path, seconds: float, rate: float, stop: threading.Event,
            sent: Counter, seed: int) -> None:
    import zenoh

    from runtime.credentials import Credentials
    from runtime.transport import zenoh_config
    rng = np.random.default_rng(seed)
    c = Credentials.load(creds / "agent-0.json", run_id, "agent:0")
    conf = zenoh_config(None, list(endpoints.values()), credentials=c, access={"enabled": False})
    prefix = f"cpso/{run_id}/"
    keys = [f"{topic}/{j}" for topic in ("best", "control", "telemetry", "state") for j in range(3)] + ["record"]
    kinds = payloads(rng)
    small = [k for k in kinds if len(k[1]) < 10_000]
    with zenoh.open(conf) as s:
        pubs = {k: s.declare_publisher(prefix + k) for k in keys}
        t0, n = time.monotonic(), 0
        while not stop.is_set() and time.monotonic() - t0 < seconds:
            key = keys[n % len(keys)]
            kind, data = kinds[4 + (n // 1000) % 2] if n % 1000 == 999 else small[int(rng.integers(len(small)))]
            pubs[key].put(data)
            sent[key] += 1
            sent[kind] += 1
            n += 1
            ahead = n / rate - (time.monotonic() - t0)
            if ahead > 0:
                time.sleep(ahead)
        sent["seconds"] = round(time.monotonic() - t0, 2)


def connect_storm(endpoints: dict, per_port: int, seconds: float, stop: threading.Event, result: Counter,
                  seed: int) -> None:
    """per_port connects to each port, spread over `seconds`."""
    rng = np.random.default_rng(seed)
    for n in range(per_port):
        for role, ep in endpoints.items():
            if stop.is_set():
                return
            port = int(ep.rsplit(":", 1)[1])
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0) as sock:
                    sock.sendall(rng.bytes(64))
                result["connected"] += 1
            except OSError as e:  # refused, reset, timed out: by kind
                result[type(e).__name__] += 1
        time.sleep(seconds / per_port)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of flood (default 20)")
    p.add_argument("--rate", type=float, default=10_000.0, help="the insider's puts a second at most (default 10000)")
    p.add_argument("--duration", type=float, default=30.0, help="simulated seconds of each run (default 30)")
    p.add_argument("--connects", type=int, default=200, help="connects to each listening port (default 200)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if not (0 < a.seconds <= 600 and 0 < a.rate <= 10_000 and a.duration > 0 and 0 <= a.connects <= 10_000):
        p.error("0 < --seconds <= 600, 0 < --rate <= 10000, --duration > 0, 0 <= --connects <= 10000")
    args = ["--duration", f"{a.duration:g}", *EXACT]
    with tempfile.TemporaryDirectory(prefix="flood-") as tmp:
        tmp = Path(tmp)
        procs, _, _, _ = start_run(tmp, "clean", args)
        clean = finish(procs, 600)
        if any(code != 0 for code, _ in clean.values()):
            raise SystemExit(f"flood: the clean run failed: { {r: c for r, (c, _) in clean.items()} }")
        procs, endpoints, run_id, creds = start_run(tmp, "flood", args)
        stop, sent, storm = threading.Event(), Counter(), Counter()
        metrics = tmp / "flood" / "metrics.csv"  # the flood starts once the run is ticking (bounded wait)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (metrics.exists() and len(metrics.read_text().splitlines()) > 5):
            time.sleep(0.1)
        threads = [threading.Thread(target=insider, args=(endpoints, run_id, creds, a.seconds, a.rate, stop, sent,
                                                          a.seed)),
                   threading.Thread(target=connect_storm, args=(endpoints, a.connects, a.seconds, stop, storm,
                                                                 a.seed + 1))]
        for t in threads:
            t.start()
        try:
            flooded = finish(procs, 900)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=30)
        codes = {r: c for r, (c, _) in flooded.items()}
        same = (tmp / "flood" / "metrics.csv").read_text() == (tmp / "clean" / "metrics.csv").read_text()
        sc, sf = (json.loads((tmp / n / "summary.json").read_text()) for n in ("clean", "flood"))
        print(f"exit statuses under flood: {codes}")
        print(f"metrics.csv equal to the clean run's: {same} ({sf['ticks']} ticks)")
        per_key = Counter()
        for role, (_, err) in flooded.items():
            per_key += rejects_by_key(err)
        print(f"the insider ran {sent.pop('seconds', 0)} s: " + ", ".join(f"{k} {v}" for k, v in sorted(sent.items())))
        print("rejected per key (the roles' warnings): " + ", ".join(f"{k} {v}" for k, v in sorted(per_key.items())))
        print(f"rejected in all (summary.json): {sf['messages']['rejected']} (clean run: {sc['messages']['rejected']})")
        print(f"connect storm on {len(endpoints)} ports: {dict(storm)}")
        for name, s in (("clean", sc), ("flood", sf)):
            print(f"{name}: step time median {s['step_time_ms']['median']:.1f} ms, p95 {s['step_time_ms']['p95']:.1f} "
                  f"ms, wall {s['wall_time_s']:.1f} s")
        rise = sf["step_time_ms"]["median"] / sc["step_time_ms"]["median"] - 1
        print(f"step time rise under flood (median, whole run): {100 * rise:+.1f} %")
    return 0 if same and all(c == 0 for c in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
