"""A live Rerun sink: the fixes of a live pipeline, with the entities and blueprint of a
replay, sent as they come (``uwb-record --live ... --spawn``, ``uwb-live``).

It has the :class:`workbench.model.sinks.FixSink` methods. ``offer`` puts the batch in
its own bounded outbox (:class:`workbench.model.outbox.Outbox`) and returns; a worker
thread builds each batch's entities with :func:`workbench.viewer.entities.method_items`
(as a replay does for the whole table) and sends them, so the viewer appends them on its
time line. The first batch also opens the sinks with the replay's blueprint and sends the
floor plan. Counters are batches (one per method per pipeline window), not fixes.

A streamed replay (``uwb-replay LOG --stream --rrd OUT.rrd``) sends each window's fixes with
:meth:`LiveRerunSink.send` instead, which builds and sends them in the caller's thread: a
replay waits for its viewer rather than dropping a batch.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import replace
from pathlib import Path

import pandas as pd
import rerun as rr

from workbench.model.outbox import Outbox
from workbench.model.sinks import SinkCounts
from workbench.model.survey import Survey
from workbench.viewer import blueprint as bp
from workbench.viewer.columns import Item
from workbench.viewer.entities import method_items, survey_items
from workbench.viewer.sink import (
    APP_ID,
    RerunSinkError,
    _check_listening,
    _has_display,
    _layout,
    _open_sinks,
)
from workbench.viewer.trace import MethodTrace
from workbench.viewer.tracks import track_items

log = logging.getLogger(__name__)

#: Batches kept pending at most: about 10 s of windows of two methods.
_CAPACITY = 400


def _panel_paths(items: list[Item]) -> set[tuple[str | None, str]]:
    """Return the (panel, entity path) pairs of ``items`` that a panel lists."""
    return {(i.panel, i.path) for i in items if i.panel is not None or i.accumulate}


def _bare(item: Item) -> Item:
    """Return ``item`` without its data: what a layout reads of it (path, panel)."""
    return replace(item, send=_nothing)


def _nothing(rec: rr.RecordingStream) -> None:
    """Send nothing (the sender of a bare item)."""


class LiveRerunSink:
    """Stream live fixes to Rerun viewers and/or an .rrd file (see the module docstring)."""

    def __init__(self, survey: Survey, methods: list[str], *, spawn: bool = False,
                 connect_url: str | None = None, rrd_path: Path | None = None,
                 recording_name: str | None = None) -> None:
        self.survey, self.methods = survey, methods
        self._recording_name = recording_name or f"live {', '.join(methods)}"
        self._spawn, self._url, self._rrd = spawn, connect_url, rrd_path
        # what would fail when the first batch opens the sinks fails now, in one line
        if spawn and not _has_display():
            raise RerunSinkError(
                "--spawn needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set; "
                "write a file with --rrd, or --connect to a running viewer")
        if connect_url is not None:
            _check_listening(connect_url)
        if rrd_path is not None and not rrd_path.parent.is_dir():
            raise RerunSinkError(f"cannot write {rrd_path}: {rrd_path.parent} is not a directory")
        self._rec = rr.RecordingStream(APP_ID, send_properties=False)
        self._rec.set_log_time_enabled(False)
        self._rec.set_log_tick_enabled(False)
        self._opened = False
        self._sent = 0  # batches given to send()
        self._shown: list[Item] = []  # the entities the blueprint lists (bare items)
        self._panels: set[tuple[str | None, str]] = set()
        self._lock = threading.Lock()
        self._outbox: Outbox[pd.DataFrame] = Outbox(self._send, capacity=_CAPACITY,
                                                    name="rerun")

    @property
    def name(self) -> str:
        """Return the sink's name: where it streams."""
        where = [w for w in ("spawned viewer" if self._spawn else None, self._url,
                             str(self._rrd) if self._rrd else None) if w]
        return f"rerun ({', '.join(where)})"

    def offer(self, estimates: pd.DataFrame) -> None:
        """Queue one batch of fixes (rows of an estimates table); never waits."""
        self._outbox.put(estimates)

    def send(self, estimates: pd.DataFrame) -> None:
        """Build and send one batch of fixes now, in the caller's thread (never dropped)."""
        self._send(estimates)
        self._sent += 1

    def _send(self, est: pd.DataFrame) -> bool:
        items = []
        for label, rows in est.groupby("method", observed=True, sort=False):
            k = self.methods.index(str(label)) if str(label) in self.methods else 0
            tr = MethodTrace(str(label), rows.reset_index(drop=True), survey=self.survey)
            items += method_items(tr, k, self.survey, None)[0] + track_items(tr, k)
        with self._lock:
            if not self._opened:
                self._shown = [_bare(i) for i in survey_items(self.survey) + items]
                _open_sinks(self._rec, self._rrd, self._url, self._spawn,
                            bp.build_blueprint(_layout(self._shown, self.survey)))
                self._rec.send_recording_name(self._recording_name)
                for item in survey_items(self.survey):
                    item.send(self._rec)
                self._opened = True
                self._panels = _panel_paths(self._shown)
            else:
                self._show_new_entities(items)
            for item in items:
                item.send(self._rec)
        return True

    def _show_new_entities(self, items: list[Item]) -> None:
        """Send the blueprint again when a batch brings an entity no panel lists yet (a tag
        heard for the first time, or the next method of a streamed replay)."""
        new = _panel_paths(items) - self._panels
        if not new:
            return
        self._panels |= new
        self._shown += [_bare(i) for i in items if (i.panel, i.path) in new]
        self._rec.send_blueprint(bp.build_blueprint(_layout(self._shown, self.survey)),
                                 make_active=True, make_default=True)

    def counts(self) -> SinkCounts:
        """Return the counters now (batches)."""
        c = self._outbox.counts()
        return SinkCounts(self.name, c.sent + self._sent, c.dropped, c.pending, self._opened)

    def close(self, timeout_s: float = 2.0) -> SinkCounts:
        """Return the final counters after sending what is pending for at most ``timeout_s``."""
        c = self._outbox.close(timeout_s)
        if self._opened:
            try:
                self._rec.flush(timeout_sec=timeout_s)
            except RuntimeError as err:
                log.warning("rerun: could not deliver the last batches: %s", err)
            self._rec.disconnect()
        return SinkCounts(self.name, c.sent + self._sent, c.dropped, c.pending, self._opened)
