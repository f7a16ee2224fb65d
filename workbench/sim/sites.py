"""Scenario texts for clock studies: a 2-D room of anchors whose oscillators are chosen per node.

:func:`site_scenario` returns the TOML of a periodic-TDoA session (docs/simulator.md):
``n_anchors`` (4-8) anchors round an 8 m x 6 m room, a sync node on one wall, a static
tag and optionally one circling at ``speed_m_s``; every node's oscillator noise given
explicitly (``[radio.clock.nodes.ID]``), so a benchmark or a test knows the truth it
identifies and no preset is assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Oscillator:
    """Oscillator noise: white FM h0 (s), flicker FM h-1, random-walk FM h-2 (1/s)."""

    h0: float
    h_1: float
    h_2: float

    def scaled(self, factor: float) -> Oscillator:
        """Return this oscillator with every coefficient times ``factor`` (variance)."""
        return Oscillator(self.h0 * factor, self.h_1 * factor, self.h_2 * factor)


#: Anchor positions (x, y) m, in the order anchors are added.
_ANCHORS = (
    (0.0, 0.0),
    (8.0, 0.0),
    (8.0, 6.0),
    (0.0, 6.0),
    (4.0, 6.5),
    (4.0, -0.5),
    (-0.5, 3.0),
    (8.5, 3.0),
)
SYNC_XY = (2.0, -0.6)
STATIC_TAG_XY = (3.0, 2.5)
CIRCLE_CENTRE_XY = (4.5, 3.2)
CIRCLE_RADIUS_M = 1.5


def anchor_positions_m(n_anchors: int) -> list[tuple[float, float, float]]:
    """Return the positions (x, y, 0) m of a site's anchors, in anchor order."""
    return [(x, y, 0.0) for x, y in _ANCHORS[:n_anchors]]


def anchor_ids(n_anchors: int) -> list[str]:
    """Return the anchor ids of a site with ``n_anchors`` anchors."""
    return [f"A{i + 1}" for i in range(n_anchors)]


def site_scenario(
    *,
    seed: int,
    duration_s: float,
    sync_ms: float,
    oscillators: dict[str, Oscillator],
    n_anchors: int = 5,
    rate_hz: float = 10.0,
    range_delay_ms: float = 3.0,
    speed_m_s: float = 0.0,
    timestamp_noise_ps: float = 150.0,
) -> str:
    """Return the TOML text of the site; ``oscillators`` names every anchor and ``S0``."""
    if not 4 <= n_anchors <= len(_ANCHORS):
        raise ValueError(f"n_anchors must be 4..{len(_ANCHORS)}, got {n_anchors}")
    ids = anchor_ids(n_anchors) + ["S0"]
    missing = [i for i in ids if i not in oscillators]
    if missing:
        raise ValueError(f"no oscillator given for {', '.join(missing)}")
    lines = [
        f"seed = {seed}",
        f"duration_s = {duration_s}",
        "[survey]",
        "version = 1",
        'name = "clock-site"',
        'frame = "room"',
        "dimensions = 2",
    ]
    for node, (x, y) in zip(ids, [*_ANCHORS[:n_anchors], SYNC_XY]):
        role = "sync" if node == "S0" else "anchor"
        lines += [
            "[[survey.node]]",
            f'id = "{node}"',
            f'role = "{role}"',
            f"position_m = [{x}, {y}, 0.0]",
        ]
    lines += [
        "[protocol]",
        'kind = "tdoa-periodic"',
        'sync_node = "S0"',
        f"sync_interval_ms = {sync_ms}",
        f"range_delay_ms = {range_delay_ms}",
        f"rate_hz = {rate_hz}",
        "[radio]",
        f"timestamp_noise_ps = {timestamp_noise_ps}",
        "[radio.clock]",
        'preset = "ideal"',  # every node below sets its own
    ]
    for node in ids:
        osc = oscillators[node]
        lines += [
            f"[radio.clock.nodes.{node}]",
            f"h0 = {osc.h0!r}",
            f"h_1 = {osc.h_1!r}",
            f"h_2 = {osc.h_2!r}",
        ]
    lines += [
        "[[tag]]",
        'id = "T1"',
        'trajectory = "static"',
        f"position_m = [{STATIC_TAG_XY[0]}, {STATIC_TAG_XY[1]}]",
    ]
    if speed_m_s > 0:
        period = 2.0 * math.pi * CIRCLE_RADIUS_M / speed_m_s
        lines += [
            "[[tag]]",
            'id = "T2"',
            'trajectory = "circle"',
            f"center_m = [{CIRCLE_CENTRE_XY[0]}, {CIRCLE_CENTRE_XY[1]}]",
            f"radius_m = {CIRCLE_RADIUS_M}",
            f"period_s = {period:.6f}",
        ]
    return "\n".join(lines) + "\n"
