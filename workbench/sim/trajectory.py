"""Tag trajectories: where a tag is at world time t (static, waypoints at a speed, circle).

Every trajectory maps an array of world times (seconds) to positions (n, 3) in
metres, vectorized. 2-D scenes simply keep z constant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from workbench.sim.tables import Table

#: Trajectory kinds a ``[[tag]]`` table's ``trajectory`` key may name.
TRAJECTORY_KINDS = ("static", "waypoints", "circle")


class Trajectory(Protocol):
    """Anything that can say where a tag is."""

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Return positions (n, 3), metres, at world times ``t_s`` (n,), seconds."""
        ...


@dataclass(frozen=True, slots=True)
class StaticTrajectory:
    """A tag that never moves."""

    position_m: tuple[float, float, float]

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Return the fixed position repeated, shape (n, 3), metres."""
        t = np.asarray(t_s, dtype=float)
        return np.broadcast_to(np.array(self.position_m), (t.size, 3)).copy()


@dataclass(frozen=True, slots=True)
class WaypointTrajectory:
    """Straight legs between waypoints at a constant speed, with an optional dwell at each.

    ``loop`` adds a leg back to the first point and repeats forever; otherwise
    the tag stays at the last point. The tag starts at the first point.
    """

    points_m: tuple[tuple[float, float, float], ...]
    speed_m_s: float
    loop: bool = False
    dwell_s: float = 0.0

    def knots(self) -> tuple[np.ndarray, np.ndarray]:
        """Return knot times (k,), seconds, and knot positions (k, 3), metres, of one pass."""
        pts = np.array(self.points_m, dtype=float)
        if self.loop:
            pts = np.vstack([pts, pts[:1]])
        times, where = [0.0], [pts[0]]
        t = 0.0
        for i in range(len(pts) - 1):
            if self.dwell_s > 0:
                t += self.dwell_s
                times.append(t)
                where.append(pts[i])
            t += float(np.linalg.norm(pts[i + 1] - pts[i])) / self.speed_m_s
            times.append(t)
            where.append(pts[i + 1])
        if self.dwell_s > 0 and not self.loop:
            times.append(t + self.dwell_s)
            where.append(pts[-1])
        return np.array(times), np.array(where)

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Return positions (n, 3), metres, linearly interpolated between the knots."""
        t = np.asarray(t_s, dtype=float).ravel()
        kt, kp = self.knots()
        if self.loop and kt[-1] > 0:
            t = np.mod(t, kt[-1])
        return np.column_stack([np.interp(t, kt, kp[:, j]) for j in range(3)])


@dataclass(frozen=True, slots=True)
class CircleTrajectory:
    """A horizontal circle around ``center_m`` (z from the centre), one turn per ``period_s``."""

    center_m: tuple[float, float, float]
    radius_m: float
    period_s: float
    phase_deg: float = 0.0
    clockwise: bool = False

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Return positions (n, 3), metres, on the circle at times ``t_s``."""
        t = np.asarray(t_s, dtype=float).ravel()
        sign = -1.0 if self.clockwise else 1.0
        ang = math.radians(self.phase_deg) + sign * 2.0 * math.pi * t / self.period_s
        cx, cy, cz = self.center_m
        return np.column_stack(
            [
                cx + self.radius_m * np.cos(ang),
                cy + self.radius_m * np.sin(ang),
                np.full(t.size, cz),
            ]
        )


def parse_trajectory(tab: Table) -> Trajectory:
    """Return the trajectory a ``[[tag]]`` table describes (keys read from ``tab``)."""
    kind = tab.string("trajectory", "static", TRAJECTORY_KINDS)
    if kind == "static":
        return StaticTrajectory(tab.point3("position_m"))
    if kind == "waypoints":
        return WaypointTrajectory(
            points_m=tuple(tab.points3("points_m", min_count=2)),
            speed_m_s=tab.number("speed_m_s", positive=True),
            loop=tab.boolean("loop", False),
            dwell_s=tab.number("dwell_s", 0.0, min_value=0.0),
        )
    return CircleTrajectory(
        center_m=tab.point3("center_m"),
        radius_m=tab.number("radius_m", positive=True),
        period_s=tab.number("period_s", positive=True),
        phase_deg=tab.number("phase_deg", 0.0),
        clockwise=tab.boolean("clockwise", False),
    )
