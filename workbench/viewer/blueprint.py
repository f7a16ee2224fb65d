"""The shape of a replay recording: entity paths, timelines, colours and the viewer layout.

The entity builders (:mod:`workbench.viewer.entities`) log under the paths named here
and the sink collects which entities feed which panel in a :class:`Layout`; the
blueprint is built from that list, so the layout never names an entity that was not
logged (docs/rerun.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

#: The timelines every recording carries (sync_time only when a clock model ran).
LOG_TIME = "log_time"
SYNC_TIME = "sync_time"
FRAME = "frame"
TIMELINES = (LOG_TIME, SYNC_TIME, FRAME)

SURVEY = "/survey"
GATEWAY = "/gateway"

#: Panel (view) titles; the keys of :attr:`Layout.panels`.
FLOOR = "floor plan"
ERROR = "error vs truth (m)"
RESIDUAL = "solver residual rms (m)"
RATE = "update rate (Hz)"
ANCHORS_USED = "anchors used"
SKEW = "clock skew (ppm)"
OFFSET = "clock offset residual (ns)"
INNOVATION = "KF innovation (ns)"
TRACK_INNOVATION = "track innovation (m)"
TRACK_GATE = "track gate (sigma)"
HEALTH = "gateway health (cumulative)"
REJECTIONS = "rejected fixes"
ALLAN = "Allan deviation (log10 tau s across, log10 adev up)"


def part(name: str) -> str:
    """Return ``name`` escaped as one entity path part."""
    return str(rr.escape_entity_path_part(name))


def method_root(method: str) -> str:
    """Return the entity root of one method's data."""
    return f"/{part(method)}"


def plan_root(method: str) -> str:
    """Return the parent of a method's floor-plan entities (it carries the y-up flip)."""
    return f"{method_root(method)}/plan"


def plan_path(method: str, tag: str, what: str) -> str:
    """Return the floor-plan entity ``what`` (fix, track, ellipse, ...) of one tag."""
    return f"{plan_root(method)}/{part(tag)}/{what}"


def series_path(method: str, tag: str, what: str) -> str:
    """Return the per-fix time series ``what`` (error_m, ...) of one tag."""
    return f"{method_root(method)}/series/{part(tag)}/{what}"


def clock_path(method: str, anchor: str, what: str) -> str:
    """Return the clock-trace series ``what`` (skew_ppm, ...) of one anchor."""
    return f"{method_root(method)}/clock/{part(anchor)}/{what}"


def rejections_path(method: str, tag: str) -> str:
    """Return the text log of one tag's rejected fixes."""
    return f"{method_root(method)}/rejections/{part(tag)}"


def gateway_path(gateway: str, what: str) -> str:
    """Return the gateway-health series ``what`` (bad_lines, ...) of one gateway."""
    return f"{GATEWAY}/{part(gateway)}/{what}"


@dataclass
class Layout:
    """Which logged entities feed which panel, and the floor plan's bounds in metres.

    ``bounds_m`` is (x_lo, x_hi, y_lo, y_hi) in survey coordinates (y up);
    ``accumulate`` lists entities shown from the start up to the time cursor
    (tracks), instead of only their latest value.
    """

    bounds_m: tuple[float, float, float, float]
    panels: dict[str, list[str]] = field(default_factory=dict)
    accumulate: list[str] = field(default_factory=list)

    def add(self, panel: str, path: str) -> None:
        """Record that ``path`` belongs in ``panel``."""
        self.panels.setdefault(panel, []).append(path)


def _so_far() -> list[rrb.VisibleTimeRange]:
    """Return visible ranges 'from the beginning to the cursor' on every timeline."""
    return [
        rrb.VisibleTimeRange(
            name,
            start=rrb.TimeRangeBoundary.infinite(),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
        for name in TIMELINES
    ]


def _floor_view(layout: Layout) -> rrb.Spatial2DView:
    """Return the floor plan; the data is flipped to y up, so the bounds are in y-down space."""
    x_lo, x_hi, y_lo, y_hi = layout.bounds_m
    return rrb.Spatial2DView(
        name=FLOOR,
        origin="/",
        contents=[f"{p}/**" for p in layout.panels.get(FLOOR, [])],
        visual_bounds=rrb.VisualBounds2D(x_range=[x_lo, x_hi], y_range=[-y_hi, -y_lo]),
        overrides={p: rrb.VisibleTimeRanges(_so_far()) for p in layout.accumulate},
    )


def _series_view(layout: Layout, panel: str) -> rrb.TimeSeriesView | None:
    """Return one time-series panel, or None when nothing was logged for it."""
    paths = layout.panels.get(panel)
    if not paths:
        return None
    return rrb.TimeSeriesView(name=panel, origin="/", contents=paths)


def _allan_view(layout: Layout) -> rrb.Spatial2DView | None:
    """Return the Allan-deviation plot (workbench/viewer/allan.py), or None without one."""
    paths = layout.panels.get(ALLAN)
    if not paths:
        return None
    return rrb.Spatial2DView(name=ALLAN, origin="/", contents=[f"{p}/**" for p in paths])


def _stack(views: Sequence[rrb.View | rrb.Container | None],
           tabs: bool = False) -> rrb.Container | None:
    """Return the non-empty views as tabs or a vertical stack, or None when all are empty."""
    present = [v for v in views if v is not None]
    if not present:
        return None
    return rrb.Tabs(*present) if tabs else rrb.Vertical(*present)


def build_blueprint(layout: Layout) -> rrb.Blueprint:
    """Return the blueprint: floor plan and rejections left, time series right.

    Reading one fix at a time: step the time cursor; the floor plan shows that
    fix (position, ellipse, hyperbolae, truth, error vector) and the track so
    far, and the series on the right mark the same instant.
    """
    left = rrb.Vertical(
        _floor_view(layout),
        *[v for v in [_text_view(layout)] if v is not None],
        row_shares=[5, 1] if REJECTIONS in layout.panels else None,
    )
    right_parts = [
        _stack([_series_view(layout, ERROR), _series_view(layout, RESIDUAL)]),
        _stack([*(_series_view(layout, p) for p in (SKEW, OFFSET, INNOVATION, TRACK_INNOVATION,
                                                   TRACK_GATE)),
                _allan_view(layout)], tabs=True),
        _stack([_series_view(layout, p) for p in (RATE, ANCHORS_USED, HEALTH)], tabs=True),
    ]
    right = _stack(right_parts)
    body = rrb.Horizontal(left, right, column_shares=[3, 2]) if right is not None else left
    return rrb.Blueprint(
        body,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=LOG_TIME, play_state="paused"),
    )


def _text_view(layout: Layout) -> rrb.TextLogView | None:
    """Return the text log of rejected fixes, or None when none was rejected."""
    paths = layout.panels.get(REJECTIONS)
    if not paths:
        return None
    return rrb.TextLogView(name=REJECTIONS, origin="/", contents=paths)


# --------------------------------------------------------------------------- timelines and colours


@dataclass(frozen=True, slots=True)
class Times:
    """The timeline values of n rows: log time, sync-node time (optional), frame (optional)."""

    t_ns: np.ndarray
    sync_ns: np.ndarray | None = None
    frame: np.ndarray | None = None

    def take(self, sel: np.ndarray) -> Times:
        """Return the rows ``sel`` (a mask or an index array)."""
        return Times(self.t_ns[sel],
                     None if self.sync_ns is None else self.sync_ns[sel],
                     None if self.frame is None else self.frame[sel])

    def columns(self) -> list[rr.TimeColumn]:
        """Return the rerun time columns (log time as datetime64[ns], never int ns)."""
        cols = [rr.TimeColumn(LOG_TIME, timestamp=self.t_ns.astype("datetime64[ns]"))]
        if self.sync_ns is not None:
            cols.append(rr.TimeColumn(SYNC_TIME, duration=self.sync_ns.astype("timedelta64[ns]")))
        if self.frame is not None:
            cols.append(rr.TimeColumn(FRAME, sequence=self.frame))
        return cols


def rgba(rgb: tuple[int, int, int], alpha: int = 255) -> int:
    """Return the packed 0xRRGGBBAA colour."""
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | alpha


def color(rgb: tuple[int, int, int], alpha: int = 255) -> np.ndarray:
    """Return one packed colour as the uint32 array rerun reads unambiguously."""
    return np.array([rgba(rgb, alpha)], dtype=np.uint32)


#: One colour per method (in the order given), per anchor, and for the fixed roles.
METHOD_RGB = ((31, 119, 180), (255, 127, 14), (148, 103, 189), (140, 86, 75), (227, 119, 194),
              (23, 190, 207))
ANCHOR_RGB = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
              (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
REJECTED_RGB = (214, 39, 40)
TRUTH_RGB = (44, 160, 44)
ERROR_RGB = (250, 128, 114)
SURVEY_RGB = (230, 230, 230)
SYNC_RGB = (255, 215, 0)
#: A track's snapshot fixes and their ellipses, beside the track's own.
SNAPSHOT_RGB = (128, 128, 128)


def shade(rgb: tuple[int, int, int], k: int) -> tuple[int, int, int]:
    """Return ``rgb`` mixed towards white by 0, 25, 50 % for k = 0, 1, 2 (mod 3)."""
    f = (k % 3) * 0.25
    return tuple(int(c + (255 - c) * f) for c in rgb)  # type: ignore[return-value]
