"""What the launcher's fork server loads once, before it forks the run's roles
(runtime/launcher.py): the modules the plant and the agents import and the compiled
kernels of every distributed controller and of the plant. A forked role then starts in
milliseconds and shares these pages with every other role, copy on write.

Importing this module does the loading (multiprocessing's fork server preloads modules by
name). It opens no Zenoh session: a process forked after a session was opened, even one
since closed, hangs; importing zenoh alone is safe to fork (the fork server's children
open their sessions themselves). Measured on this 2-core machine: importing an agent's
modules takes 0.4 s of CPU and loading its kernels from numba's cache another 0.4 s, so
48 spawned agents spent about 40 s of CPU before any of them could talk.
"""

from __future__ import annotations

from runtime.signals import term_with_parent

term_with_parent()  # first: the fork server never outlives the launcher, not even while it loads

from dataclasses import replace  # noqa: E402

import runtime.agent_process  # noqa: E402,F401 -- imported for the fork server's children
import runtime.logger_process  # noqa: E402,F401
import runtime.plant_process  # noqa: E402,F401
from broker_free_sim import scenario as scenario_module  # noqa: E402
from broker_free_sim.controllers import CONTROLLERS  # noqa: E402
from runtime.roles import load_run_kernels  # noqa: E402


def load_kernels() -> None:
    """Each distributed controller's kernels and the plant's, on the default scenario:
    a kernel's machine code depends on its arguments' types, not on the scenario's sizes,
    so a role of another scenario finds them loaded too (or loads what it lacks itself)."""
    sc = scenario_module.load()
    for name, registration in CONTROLLERS.items():
        if registration.distributed:
            load_run_kernels(replace(sc, controller=name))


load_kernels()
