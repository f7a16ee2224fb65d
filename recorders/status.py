"""Tables for the terminal: the live status during a session and the summary at its end."""

from __future__ import annotations

from collections import deque

from rich import box
from rich.table import Table
from rich.text import Text

from recorders.session import GatewayView, RecordResult, Snapshot
from workbench.gateway.ingest import GatewayStats
from workbench.model.events import Reject

_TEXT_COLUMNS = {"gateway", "state", "bad lines", "port", "note"}
_STATE_STYLE = {
    "connected": "green",
    "waiting": "yellow",
    "reconnecting": "red",
    "silent": "yellow",
    "stopped": "dim",
}


def bad_by_class(stats: GatewayStats) -> str:
    """Return the rejected pieces by class, e.g. ``bad_crc 3, too_long 1``, or ``-``."""
    parts = [f"{r.value} {getattr(stats, r.value)}" for r in Reject if getattr(stats, r.value)]
    return ", ".join(parts) or "-"


def gaps_text(stats: GatewayStats) -> str:
    """Return sequence gaps with the lines they lost, e.g. ``3 (12 lost)``."""
    return f"{stats.lseq_gaps} ({stats.lines_lost} lost)" if stats.lseq_gaps else "0"


class RateMeter:
    """Lines per second of each gateway over the last few seconds of snapshots."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._history: deque[tuple[float, dict[str, int]]] = deque()

    def update(self, snap: Snapshot) -> dict[str, float]:
        """Return lines/s per gateway, after adding ``snap`` to the window."""
        counts = {v.gateway: v.stats.lines_ok for v in snap.gateways}
        self._history.append((snap.elapsed_s, counts))
        while len(self._history) > 2 and snap.elapsed_s - self._history[1][0] >= self.window_s:
            self._history.popleft()
        t_old, old = self._history[0]
        dt = snap.elapsed_s - t_old
        if dt <= 0:
            return dict.fromkeys(counts, 0.0)
        return {g: (n - old.get(g, 0)) / dt for g, n in counts.items()}


def _state_text(view: GatewayView) -> Text:
    label = f"silent {view.silent_s:.0f} s" if view.state == "silent" else view.state
    return Text(label, style=_STATE_STYLE.get(view.state, ""))


def _note(view: GatewayView) -> str:
    return view.last_error if view.state in ("waiting", "reconnecting") else ""


def _table(title: str, header: tuple[str, ...], rows: list[list[str | Text]],
           shrink: tuple[str, ...] = ()) -> Table:
    """Return a compact table; numbers and gateway labels are never cut.

    Columns in ``shrink`` share what width is left and end in an ellipsis.
    """
    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for k, name in enumerate(header):
        width = max([len(name), *(len(str(r[k])) for r in rows)])
        if name in shrink:
            table.add_column(name, overflow="ellipsis", no_wrap=True, min_width=4, ratio=1)
        else:
            table.add_column(name, justify="left" if name in _TEXT_COLUMNS else "right",
                             no_wrap=True, min_width=width)
    for row in rows:
        table.add_row(*row)
    return table


def live_table(snap: Snapshot, rates: dict[str, float]) -> Table:
    """Return the live status table of a session."""
    rows: list[list[str | Text]] = [
        [v.gateway, _state_text(v), str(v.stats.lines_ok), f"{rates.get(v.gateway, 0.0):.0f}",
         str(v.stats.rejected), str(v.stats.duplicates), gaps_text(v.stats),
         str(v.stats.reboots), str(v.stats.reconnects), v.url, _note(v)]
        for v in snap.gateways
    ]
    return _table(
        f"uwb-record  {snap.elapsed_s:.1f} s  queued {snap.queued}",
        ("gateway", "state", "lines", "/s", "bad", "dup", "gaps", "boots", "reconn", "port",
         "note"),
        rows,
        shrink=("state", "port", "note"),
    )


def summary_table(result: RecordResult) -> Table:
    """Return the end-of-session summary: one row per gateway."""
    rows: list[list[str | Text]] = [
        [gw, str(s.lines_ok), f"{result.lines_per_s(gw):.1f}", bad_by_class(s),
         str(s.duplicates), gaps_text(s), str(s.reboots), str(s.reconnects), str(s.bytes),
         result.urls.get(gw, "")]
        for gw, s in result.gateways.items()
    ]
    return _table(
        f"{result.out}: {result.elapsed_s:.1f} s recorded",
        ("gateway", "lines", "lines/s", "bad lines", "duplicates", "seq gaps", "reboots",
         "reconnects", "bytes", "port"),
        rows,
    )
