"""uwb-workbench: replay and analysis of UWB (DW1000-class) radio logs.

The folders follow the data path (docs/architecture.md): ``gateway`` (bytes -> events),
``logformat`` (MCAP), ``epochs``, ``clocks``, ``measurements``, ``solvers``, ``tracks``,
``pipelines`` (methods), ``replay``, ``viewer`` (Rerun); ``model`` is what they share.
"""

from __future__ import annotations

__version__ = "0.1.0"
