"""The Rerun logger as its own process: subscribe to what the recording draws (states,
controls, telemetry, the plant's tick records; not the hundreds of best particles per tick), feed the
Recorder, write one .rrd. It ends when the plant is gone after the run's last tick,
after a short grace for the last messages, and closes the file on every path; a plant
gone before it is waited for (a cut link), at most the ready timeout. A robot whose
agent goes is logged as lost only once the plant's next tick shows the run went on."""

from __future__ import annotations

import json
import time
from pathlib import Path

from broker_free_sim.messages import TickRecord
from runtime import liveliness
from runtime.node import Liveliness, Message, Node
from runtime.signals import term_with_parent
from viz.recorder import Recorder


def run_logger(scenario, run_id: str, listen, connect, ready_timeout: float, record: Path,
               out_dir: Path, credentials=None, bag: Path | None = None) -> int:
    """bag: also write a ROS 2 bag of what the logger hears there (viz/bag.py)."""
    from viz.bag import attach_bag
    record.parent.mkdir(parents=True, exist_ok=True)
    recorder = Recorder(scenario, record, run_id, child_setup=term_with_parent)
    bag_writer = attach_bag(None, scenario, bag, run_id)
    lost: dict[str, int] = {}  # robots whose token went, and the tick then: a loss only if the run goes on
    unheard: set[str] = set()  # robots whose tokens went with the plant's: the logger's own link, not theirs
    running = False  # from the run's start on, agents that come and go are logged

    def log(ev):
        if isinstance(ev, Message):
            msg = ev.msg
            recorder.log_message(msg)
            bag_writer.log_message(msg)
            if isinstance(msg, TickRecord):
                for name, tick in [(n, k) for n, k in lost.items() if msg.tick > k]:
                    recorder.warn(f"robot {name} lost at tick {tick}", tick)
                    del lost[name]
        elif isinstance(ev, Liveliness) and running and liveliness.robot_of(ev.name) is not None:
            if ev.alive:
                if ev.name in unheard:
                    unheard.discard(ev.name)
                elif lost.pop(ev.name, None) is not None or recorder.last_tick > 0:  # back, or late: not a start-up join
                    recorder.info(f"robot {ev.name} joined at tick {recorder.last_tick}")
            elif liveliness.PLANT not in node.alive:  # gone with the plant's: the logger's own link, or the run's end
                unheard.add(ev.name)
            else:  # at the end of a run, or on Ctrl-C, every agent goes: no tick follows, no warning
                lost[ev.name] = recorder.last_tick

    try:
        with Node(scenario, run_id, listen, connect, credentials) as node:
            for key in ("state/*", "control/*", "telemetry/*", "record"):
                node.bus.subscribe(key)
            node.bus.watch_alive(liveliness.EVERY)
            node.bus.declare_alive(liveliness.LOGGER)
            node.wait_for_peers({liveliness.PLANT}, ready_timeout, log)
            node.bus.declare_alive(liveliness.ready(liveliness.LOGGER))
            running = True  # the joins before tick 0 are no events
            while True:
                node.take_until(log, lambda: liveliness.PLANT not in node.alive)
                node.take_until(log, deadline=time.monotonic() + 0.5)  # telemetry of the last tick may trail the plant
                if recorder.last_tick >= scenario.ticks - 1:
                    break
                unheard.update(lost)  # lost with the plant: the logger cannot tell who else was
                lost.clear()
                tick = recorder.last_tick
                recorder.warn(f"the plant is gone after tick {tick}; waiting up to {ready_timeout:g} s for it", tick)
                if not node.wait_for_return(liveliness.PLANT, "logger", tick, ready_timeout, log):
                    recorder.info(f"the plant did not come back within {ready_timeout:g} s: the recording ends here")
                    break
                recorder.info(f"the plant is back after tick {tick}")
            if node.rejects.count:
                recorder.warn(f"logger rejected {node.rejects.count} malformed message(s)")
    finally:
        summary_path = out_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
        try:
            bag_writer.close(summary)  # first: the recording's compaction can take longer than the launcher waits
        finally:
            recorder.close(summary)  # stopped while it compacts, it leaves the compaction to finish (viz/recorder.py)
    return 0
