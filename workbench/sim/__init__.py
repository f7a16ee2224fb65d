"""The simulated DW1000 world: scenario file -> clean gateway lines -> serial link -> MCAP log.

    from workbench.sim import load_scenario, simulate, deliver_world, write_log
    world = simulate(load_scenario("data_samples/paper-tdoa-100ms.toml"))
    write_log("session.mcap", world, deliver_world(world))

See docs/simulator.md for the physics and the scenario format.
"""

from __future__ import annotations

import importlib
from typing import Any

# Names are resolved on first use, so importing one submodule (workbench.sim.link)
# does not pull in the MCAP writer and pandas.
_EXPORTS = {
    "Scenario": "scenario",
    "load_scenario": "scenario",
    "parse_scenario": "scenario",
    "SessionSummary": "session",
    "deliver_world": "session",
    "run": "session",
    "write_log": "session",
    "GatewayLines": "world",
    "Truth": "world",
    "World": "world",
    "simulate": "world",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """Return the exported object ``name`` from its submodule."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'workbench.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(f"workbench.sim.{_EXPORTS[name]}"), name)
