"""DS-TWR exchanges from a log's rx/tx tables, and the ranges table they give.

One anchor's gateway reports all six timestamps of an exchange with a tag
(PROTOCOL.md): RX POLL (poll_rx), TX RESP (resp_tx) and RX FINAL (final_rx, with
the tag's poll_tx_ts, resp_rx_ts and final_tx_ts as extras). The three lines
share (anchor, tag, seq); the 8-bit seq wraps every 256 exchanges of a tag, so
host time decides: a FINAL takes the latest POLL and RESP of the same key no
older than ``max_exchange_ns`` (a backward ``merge_asof`` by key, written in numpy:
one sort of the lines per window). :class:`ExchangeStream` does it window by window,
carrying the lines a later FINAL can still match; the whole log is one window.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from workbench.measurements.ranging import Scheme, twr_range_m
from workbench.model.errors import TwrError

log = logging.getLogger(__name__)

#: A FINAL line older than this after its POLL is not the same exchange (host time, ns).
DEFAULT_MAX_EXCHANGE_NS: int = 200_000_000
_TS_COLS = ("poll_tx", "resp_rx", "final_tx", "poll_rx", "resp_tx", "final_rx")
EXCHANGE_COLUMNS = ("t_ns", "anchor", "tag", "seq", *_TS_COLS, "rxp_dbm", "fpp_dbm")
_RX_NEEDS = {"t_ns", "node", "frame", "src", "seq", "ts", "poll_tx_ts", "resp_rx_ts", "final_tx_ts"}
_TX_NEEDS = {"t_ns", "node", "frame", "dst", "seq", "ts"}


def _need(df: pd.DataFrame, cols: set[str], table: str) -> None:
    missing = sorted(cols - set(df.columns))
    if missing:
        raise TwrError(f"{table} table lacks column(s) {', '.join(missing)}")


#: One frame's lines as columns: t_ns, anchor and tag (name codes), seq, ts, and extras.
_Lines = dict[str, np.ndarray]


class _Names:
    """Integer codes of the anchor and tag names, kept from window to window."""

    def __init__(self) -> None:
        self.code: dict[str, int] = {}
        self.names: list[str] = []

    def of(self, col: pd.Series, rows: np.ndarray) -> np.ndarray:
        """Return the code of each value of ``col`` at ``rows`` (its string, "nan" when
        missing)."""
        cat = col if isinstance(col.dtype, pd.CategoricalDtype) else col.astype("category")
        cats = [*map(str, cat.cat.categories), "nan"]
        lut = np.array([self.code.setdefault(c, len(self.code)) for c in cats], dtype=np.int64)
        if len(self.names) < len(self.code):
            self.names.extend(list(self.code)[len(self.names):])
        return lut[cat.cat.codes.to_numpy()[rows]]  # code -1 (missing) takes the last, "nan"

    def strings(self, codes: np.ndarray) -> pd.Categorical:
        """Return the names of ``codes`` as a Categorical (of the names present, sorted)."""
        present = np.unique(codes)
        names = np.array(self.names, dtype=object)[present]
        order = np.argsort(names.astype(str), kind="stable")
        rank = np.empty(len(present), dtype=np.int64)
        rank[order] = np.arange(len(present))
        return pd.Categorical.from_codes(rank[np.searchsorted(present, codes)],
                                         categories=pd.Index(list(names[order])))


def _frames(df: pd.DataFrame, frame: str, peer: str, extra: list[str], names: _Names) -> _Lines:
    """Return the ``frame`` lines of ``df`` in host-time order (stable)."""
    col = df["frame"]
    if isinstance(col.dtype, pd.CategoricalDtype):  # compare codes, not a string per row
        cats = [str(c) for c in col.cat.categories]
        is_frame = col.cat.codes.to_numpy() == (cats.index(frame) if frame in cats else -2)
    else:
        is_frame = (col.astype(str) == frame).to_numpy()
    rows = np.flatnonzero(is_frame)
    t = df["t_ns"].to_numpy(np.int64)[rows]
    order = np.argsort(t, kind="stable")
    rows = rows[order]
    out = {"t_ns": t[order], "anchor": names.of(df["node"], rows),
           "tag": names.of(df[peer], rows), "seq": df["seq"].to_numpy(np.int64)[rows],
           "ts": df["ts"].to_numpy(np.int64)[rows]}
    out.update({c: df[c].to_numpy()[rows] for c in extra})
    return out


def _group_ids(rows: np.ndarray) -> np.ndarray:
    """Return an integer per row of ``rows`` (n, c), equal for equal rows."""
    n = len(rows)
    if not n:
        return np.empty(0, dtype=np.int64)
    order = np.lexsort(rows.T[::-1])
    ordered = rows[order]
    new = np.ones(n, dtype=bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    ids = np.empty(n, dtype=np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids


def _keys(*lines: _Lines) -> list[np.ndarray]:
    """Return one integer per line of each set naming its (anchor, tag, seq)."""
    rows = np.concatenate([np.column_stack([x["anchor"], x["tag"], x["seq"]]) for x in lines])
    return np.split(_group_ids(rows), np.cumsum([len(x["t_ns"]) for x in lines])[:-1])


def _match(f_t: np.ndarray, f_key: np.ndarray, r_t: np.ndarray, r_key: np.ndarray,
           max_ns: int) -> np.ndarray:
    """Return per left line the index of the latest right line of its key at or before it
    and at most ``max_ns`` older (-1: none): ``pd.merge_asof(direction="backward")``'s."""
    n_r = len(r_t)
    t = np.concatenate([r_t, f_t])
    key = np.concatenate([r_key, f_key])
    left = np.concatenate([np.zeros(n_r, dtype=bool), np.ones(len(f_t), dtype=bool)])
    order = np.lexsort((left, t, key))  # a right line at the same time comes first
    pos = np.arange(len(order))
    last = np.maximum.accumulate(np.where(left[order], -1, pos)) if len(order) else pos
    key_sorted = key[order]
    ok = last >= np.searchsorted(key_sorted, key_sorted, "left")  # within the same key
    hit = np.where(ok, order[np.maximum(last, 0)], -1)
    out = np.full(len(f_t), -1, dtype=np.int64)
    at = left[order]
    out[order[at] - n_r] = hit[at]
    late = (out >= 0) & (f_t - r_t[np.maximum(out, 0)] > max_ns)
    out[late] = -1
    return out


def assemble_exchanges(
    rx: pd.DataFrame, tx: pd.DataFrame, *, max_exchange_ns: int = DEFAULT_MAX_EXCHANGE_NS
) -> pd.DataFrame:
    """Return one row per complete exchange, columns :data:`EXCHANGE_COLUMNS`, ordered by t_ns.

    ``t_ns`` is the FINAL line's host time; the six timestamps are raw 40-bit ticks
    (int64). FINALs without their tag extras, or without a POLL and RESP of the same
    (anchor, tag, seq) in the window before them, are dropped and counted in the log.
    The whole log is :class:`ExchangeStream` fed one window.
    """
    stream = ExchangeStream(max_exchange_ns)
    out = stream.push(rx, tx)
    stream.report()
    return out


class ExchangeStream:
    """DS-TWR exchanges assembled window by window, as :func:`assemble_exchanges` does at once.

    A FINAL matches POLLs and RESPs at most ``max_exchange_ns`` older, so the stream carries
    the POLL and RESP lines of that span before the window's end, and the (anchor, tag, seq,
    poll_rx) of the exchanges already handed out whose POLL is still carried (a repeated
    FINAL of one of them is dropped, as the whole log drops it). Windows come in host-time
    order; what is carried is a few exchanges per anchor and tag.
    """

    def __init__(self, max_exchange_ns: int = DEFAULT_MAX_EXCHANGE_NS) -> None:
        self.max_exchange_ns = int(max_exchange_ns)
        self._names = _Names()
        self._polls: _Lines | None = None
        self._resps: _Lines | None = None
        #: (anchor, tag, seq, poll_rx, t_poll_ns) of the exchanges whose POLL is carried.
        self._used = np.empty((0, 5), dtype=np.int64)
        #: FINAL lines seen, and exchanges handed out.
        self.finals = 0
        self.exchanges = 0

    def push(self, rx: pd.DataFrame, tx: pd.DataFrame, end_ns: int | None = None
             ) -> pd.DataFrame:
        """Return the exchanges completed by the FINALs of this window (rx and tx rows after
        those of the windows before, in host time), columns :data:`EXCHANGE_COLUMNS`;
        ``end_ns`` the window's end (None: the last one, nothing is carried)."""
        _need(rx, _RX_NEEDS, "rx")
        _need(tx, _TX_NEEDS, "tx")
        tags = ["poll_tx_ts", "resp_rx_ts", "final_tx_ts"]
        power = [c for c in ("rxp_dbm", "fpp_dbm") if c in rx.columns]
        finals = _frames(rx, "FINAL", "src", tags + power, self._names)
        polls = _carried(self._polls, _frames(rx, "POLL", "src", [], self._names))
        resps = _carried(self._resps, _frames(tx, "RESP", "dst", [], self._names))
        k_f, k_p, k_r = _keys(finals, polls, resps)
        ip = _match(finals["t_ns"], k_f, polls["t_ns"], k_p, self.max_exchange_ns)
        ir = _match(finals["t_ns"], k_f, resps["t_ns"], k_r, self.max_exchange_ns)
        extras = [np.asarray(finals[c], dtype=np.float64) for c in tags]
        ok = (ip >= 0) & (ir >= 0)
        ok &= np.logical_and.reduce([np.isfinite(x) & (x >= 0) for x in extras])
        t_poll, t_resp = polls["t_ns"][np.maximum(ip, 0)], resps["t_ns"][np.maximum(ir, 0)]
        ok &= t_poll <= t_resp
        rows = np.flatnonzero(ok)
        poll_rx = polls["ts"][ip[rows]]
        key = np.column_stack([finals["anchor"][rows], finals["tag"][rows], finals["seq"][rows],
                               poll_rx, t_poll[rows]])
        rows, key = self._first(rows, key)
        self.finals += len(finals["t_ns"])
        self.exchanges += len(rows)
        if end_ns is not None:  # what a FINAL at or after end_ns can still match
            horizon = int(end_ns) - self.max_exchange_ns
            self._polls = _since(polls, horizon)
            self._resps = _since(resps, horizon)
            used = np.concatenate([self._used, key])
            self._used = used[used[:, 4] >= horizon]
        out = {"t_ns": finals["t_ns"][rows], "anchor": self._names.strings(finals["anchor"][rows]),
               "tag": self._names.strings(finals["tag"][rows]), "seq": finals["seq"][rows],
               "poll_tx": extras[0][rows].astype(np.int64),
               "resp_rx": extras[1][rows].astype(np.int64),
               "final_tx": extras[2][rows].astype(np.int64),
               "poll_rx": polls["ts"][ip[rows]], "resp_tx": resps["ts"][ir[rows]],
               "final_rx": finals["ts"][rows]}
        for col in ("rxp_dbm", "fpp_dbm"):
            out[col] = (np.asarray(finals[col], dtype=np.float64)[rows] if col in finals
                        else np.full(len(rows), np.nan))
        return pd.DataFrame(out, columns=list(EXCHANGE_COLUMNS))

    def _first(self, rows: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the rows (and keys) whose exchange no earlier FINAL took, this window's
        or a carried one's (the first FINAL of an exchange wins)."""
        both = np.concatenate([self._used, key])
        if not len(both):
            return rows, key
        ids = _group_ids(both[:, :4])
        first = np.full(int(ids.max()) + 1, len(both))
        np.minimum.at(first, ids, np.arange(len(both)))
        keep = (first[ids] == np.arange(len(both)))[len(self._used):]
        return rows[keep], key[keep]

    def report(self) -> None:
        """Log how many FINALs gave no exchange (incomplete or repeated)."""
        if self.exchanges < self.finals:
            log.info("exchanges: %d of %d FINALs incomplete or repeated",
                     self.finals - self.exchanges, self.finals)


def _carried(kept: _Lines | None, new: _Lines) -> _Lines:
    """Return the carried lines then the window's (both in host-time order)."""
    if kept is None or not len(kept["t_ns"]):
        return new
    return {k: np.concatenate([kept[k], new[k]]) for k in new}


def _since(lines: _Lines, t_ns: int) -> _Lines:
    """Return the lines at or after ``t_ns``."""
    keep = lines["t_ns"] >= t_ns
    return {k: v[keep] for k, v in lines.items()}


def exchange_ranges(
    exchanges: pd.DataFrame,
    *,
    scheme: Scheme | str = Scheme.ASYMMETRIC,
    sigma_m: float = 0.05,
) -> pd.DataFrame:
    """Return the ranges table (t_ns, tag, anchor, range_m, var_m2, plus seq) of exchanges.

    ``var_m2`` is ``sigma_m`` squared for every range: a DS-TWR range's noise comes
    from its timestamps (RADIO.md: sigma 2-10 cm in LOS), not from anything in the
    line. Exchanges whose intervals are implausible are dropped.
    """
    if not np.isfinite(sigma_m) or sigma_m <= 0:
        raise TwrError(f"sigma_m must be a positive number of metres, got {sigma_m!r}")
    poll_tx, resp_rx, final_tx, poll_rx, resp_tx, final_rx = (
        exchanges[c].to_numpy(np.int64) for c in _TS_COLS)
    range_m = twr_range_m(poll_tx, resp_rx, final_tx, poll_rx, resp_tx, final_rx, scheme=scheme)
    out = pd.DataFrame(
        {
            "t_ns": exchanges["t_ns"].to_numpy(np.int64),
            "tag": exchanges["tag"].to_numpy(),
            "anchor": exchanges["anchor"].to_numpy(),
            "range_m": range_m,
            "var_m2": np.full(len(exchanges), sigma_m**2),
            "seq": exchanges["seq"].to_numpy(np.int64),
        }
    )
    out = out[np.isfinite(range_m)].reset_index(drop=True)
    for col in ("tag", "anchor"):
        out[col] = out[col].astype("category")
    return out
