"""The TDoA measurement builder's parameters (the ``[measurements]`` section of a method
config): which anchor pairs a frame gives, and the reference anchor.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class PairMode(enum.StrEnum):
    """Which anchor pairs a frame's TDoA measurements use."""

    REFERENCE = "reference"  # every anchor against one reference, correlated covariance
    ALL = "all"  # every pair once, independent errors assumed


class Reference(enum.StrEnum):
    """How the reference anchor of a frame is chosen."""

    FIRST = "first"  # the first anchor in survey order that heard the frame
    STRONGEST = "strongest"  # the highest received power


@dataclass(frozen=True, slots=True)
class MeasurementParams:
    """TDoA measurement builder."""

    pairs: PairMode = PairMode.REFERENCE
    reference: Reference = Reference.FIRST
    #: Add each anchor's clock-model variance to its timestamp noise in the covariance.
    clock_variance: bool = True
