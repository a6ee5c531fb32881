"""The controllers a scenario may name: where each is implemented and what it is tuned by.

A distributed controller runs one instance per robot (agents/controller.py's contract),
each exchanging its plan with its neighbours over the links every round; a centralised
one plans for the whole team at once (in-process only). The core knows a controller only
by its registration: the import path of its implementation (a string: the core imports
no controller), its parameter table and the parameter that counts its rounds per control
step. The runtimes create controllers from here (`agents.controller.create`).

Adding a controller is one file under agents/ and one line below. Its parameters form a
table of the scenario named after it (`[dmpc]`, `[gradient]`), validated like every
other; each has a flag `--<name>` (runtime/cli.py) when `flag` is set.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Param:
    """One parameter of a controller: its default (its type: int or float), its bounds."""

    default: float
    lo: float
    hi: float = float("inf")
    lo_open: bool = False
    help: str = ""
    flag: str | None = None  # the command-line flag that sets it, if any


@dataclass(frozen=True)
class Registration:
    target: str  # "module:Class" of the implementation
    help: str
    distributed: bool = True
    rounds: str = "swarm.generations"  # the dotted field that counts its rounds per control step
    params: dict[str, Param] = field(default_factory=dict)


CONTROLLERS: dict[str, Registration] = {
    "cpso": Registration("agents.cpso_agent:CPSOAgent", "the paper's cooperative PSO (default; the [swarm] table)"),
    "dmpc": Registration("agents.dmpc:DMPCAgent", "iterative best-response distributed MPC: each round every robot "
                         "solves its own MPC problem (L-BFGS-B) against its neighbours' last plans", rounds="dmpc.iterations",
                         params={"iterations": Param(10, 1, 10_000, help="best-response rounds per control step",
                                                     flag="iterations"),
                                 "relaxation": Param(0.5, 0.0, 1.0, lo_open=True, help="the step towards each best "
                                                     "response (1: pure Jacobi)", flag="relaxation")}),
    "gradient": Registration("agents.gradient:GradientAgent", "the README's example: a fixed number of projected "
                             "gradient steps on each robot's cost", rounds="gradient.steps",
                             params={"steps": Param(20, 1, 10_000, help="gradient steps (rounds) per control step"),
                                     "step_size": Param(5.0, 0.0, lo_open=True, help="the step, in plan units per unit of the gradient")}),
    "central-pso": Registration("agents.central:CentralController", "one PSO over the joint plan of all robots, "
                                "CPSO's rollout budget (in-process)", distributed=False),
    "central-opt": Registration("agents.central:CentralController", "the exact joint minimum by L-BFGS-B "
                                "(in-process)", distributed=False, rounds=""),
}
