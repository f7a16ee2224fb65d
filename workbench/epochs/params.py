"""Epoch assembly's parameters (the ``[epochs]`` section of a method config).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class EpochParams:
    """Epoch assembly: which sync node, and how reports group into RANGE frames."""

    sync_node: str = ""  # "" = the sync node whose SYNCs the anchors heard most
    #: Reports of one tag and seq further apart in host time than this are different frames.
    frame_gap_ms: float = 500.0
    #: A node's device-time step that disagrees with its host-time step by more than this is
    #: a counter restart (reboot): the clock models start that node's clock afresh.
    clock_jump_ms: float = 250.0
    #: Remove the received-power-dependent timestamp bias (APS011) from every reception.
    power_bias_correction: bool = True
