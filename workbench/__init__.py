"""uwb-workbench: replay and analysis of UWB (DW1000-class) radio logs."""

from __future__ import annotations

__version__ = "0.1.0"
