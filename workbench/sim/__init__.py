"""The simulated DW1000 world: scenario file -> clean gateway lines -> serial link -> MCAP log,
on pseudo-terminals or straight to a file, and ``uwb-sim``. See docs/simulator.md.

Imports :mod:`workbench.model`, :mod:`workbench.gateway` and :mod:`workbench.logformat`.
"""
