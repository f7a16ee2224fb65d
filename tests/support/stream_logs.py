"""The logs the windowed-replay tests run on: the bundled TDoA samples, and a simulated log
with faults (the paper room at 100 ms SYNCs with an anchor reboot, a sync-node reboot and
2 % lost lines)."""

from __future__ import annotations

from pathlib import Path

from tests.support.paths import SAMPLES
from workbench.logformat.reader import Log, read_log
from workbench.sim.scenario import parse_scenario
from workbench.sim.session import deliver_world, write_log
from workbench.sim.world import simulate

TDOA_SAMPLES = ("paper-tdoa-100ms", "paper-tdoa-300ms", "paper-tdoa-500ms", "drone-flight")
#: An anchor reboot (a clock column more), a sync-node reboot (a second time base) and lost
#: lines; the 40-bit counters wrap every 17.2 s, so each node wraps at least once in 30 s.
FAULTS = """
[[reboot]]
node = "A2"
at_s = 12.0
down_s = 0.5

[[reboot]]
node = "S0"
at_s = 26.0
down_s = 0.3

[link]
lose_line_prob = 0.02
"""


def faulty_log(folder: Path, duration_s: float) -> Log:
    """Return the faulty session of ``duration_s`` (at least 27 s: both reboots), written
    into ``folder`` and read back."""
    text = (SAMPLES / "paper-tdoa-100ms.toml").read_text(encoding="utf-8")
    text = text.replace("duration_s = 120.0", f"duration_s = {duration_s}") + FAULTS
    world = simulate(parse_scenario(text))
    path = folder / "faulty.mcap"
    write_log(path, world, deliver_world(world))
    return read_log(path)


def tdoa_samples() -> dict[str, Log]:
    """Return every bundled TDoA sample by name."""
    return {name: read_log(SAMPLES / f"{name}.mcap") for name in TDOA_SAMPLES}
