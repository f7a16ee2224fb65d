"""DS-TWR exchanges from a log's rx/tx tables, and the ranges table they give.

One anchor's gateway reports all six timestamps of an exchange with a tag
(PROTOCOL.md): RX POLL (poll_rx), TX RESP (resp_tx) and RX FINAL (final_rx, with
the tag's poll_tx_ts, resp_rx_ts and final_tx_ts as extras). The three lines
share (anchor, tag, seq); the 8-bit seq wraps every 256 exchanges of a tag, so
host time decides: a FINAL takes the latest POLL and RESP of the same key no
older than ``max_exchange_ns``. One ``merge_asof`` per frame does it for the whole
log at once.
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


def _frames(
    df: pd.DataFrame, frame: str, peer: str, ts_name: str, extra: list[str]
) -> pd.DataFrame:
    sel = df[df["frame"].astype(str) == frame]
    out = pd.DataFrame(
        {
            "t_ns": sel["t_ns"].to_numpy(np.int64),
            "anchor": sel["node"].astype(str).to_numpy(object),
            "tag": sel[peer].astype(str).to_numpy(object),
            "seq": sel["seq"].to_numpy(np.int64),
            ts_name: sel["ts"].to_numpy(np.int64),
        }
    )
    for col in extra:
        out[col] = sel[col].to_numpy()
    return out.sort_values("t_ns", kind="stable").reset_index(drop=True)


def _match(left: pd.DataFrame, right: pd.DataFrame, max_ns: int) -> pd.DataFrame:
    right = right.rename(columns={"t_ns": "t_match_ns"})
    return pd.merge_asof(
        left,
        right,
        left_on="t_ns",
        right_on="t_match_ns",
        by=["anchor", "tag", "seq"],
        direction="backward",
        tolerance=max_ns,
        allow_exact_matches=True,
    )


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
        self._polls: pd.DataFrame | None = None
        self._resps: pd.DataFrame | None = None
        self._used: pd.DataFrame | None = None
        #: FINAL lines seen, and exchanges handed out.
        self.finals = 0
        self.exchanges = 0

    def push(self, rx: pd.DataFrame, tx: pd.DataFrame, end_ns: int | None = None
             ) -> pd.DataFrame:
        """Return the exchanges completed by the FINALs of this window (rx and tx rows in
        host-time order, after those of the windows before); ``end_ns`` the window's end
        (None: the last one, nothing is carried)."""
        _need(rx, _RX_NEEDS, "rx")
        _need(tx, _TX_NEEDS, "tx")
        extra = ["poll_tx_ts", "resp_rx_ts", "final_tx_ts"]
        power = [c for c in ("rxp_dbm", "fpp_dbm") if c in rx.columns]
        finals = _frames(rx, "FINAL", "src", "final_rx", extra + power)
        finals = finals.rename(
            columns={"poll_tx_ts": "poll_tx", "resp_rx_ts": "resp_rx", "final_tx_ts": "final_tx"}
        )
        polls = _carried(self._polls, _frames(rx, "POLL", "src", "poll_rx", []))
        resps = _carried(self._resps, _frames(tx, "RESP", "dst", "resp_tx", []))
        m = _match(finals, polls, self.max_exchange_ns).rename(columns={"t_match_ns": "t_poll_ns"})
        m = _match(m, resps, self.max_exchange_ns).rename(columns={"t_match_ns": "t_resp_ns"})
        ok = m[list(_TS_COLS)].notna().all(axis=1) & (
            m[["poll_tx", "resp_rx", "final_tx"]] >= 0).all(axis=1)
        ok &= m["t_poll_ns"] <= m["t_resp_ns"]
        out = m[ok].drop_duplicates(subset=list(_KEY), keep="first")
        out = self._unused(out)
        self.finals += len(finals)
        self.exchanges += len(out)
        if end_ns is not None:  # what a FINAL at or after end_ns can still match
            horizon = int(end_ns) - self.max_exchange_ns
            self._polls = polls[polls["t_ns"].to_numpy() >= horizon]
            self._resps = resps[resps["t_ns"].to_numpy() >= horizon]
            used = out[[*_KEY, "t_poll_ns"]]
            if self._used is not None:
                used = pd.concat([self._used, used], ignore_index=True)
            self._used = used[used["t_poll_ns"].to_numpy() >= horizon]
        return _typed(out)

    def _unused(self, out: pd.DataFrame) -> pd.DataFrame:
        """Return the exchanges whose POLL no earlier window's exchange took."""
        if self._used is None or not len(self._used) or not len(out):
            return out
        hit = out[list(_KEY)].merge(self._used[list(_KEY)].drop_duplicates(), how="left",
                                    indicator=True)["_merge"].to_numpy() == "both"
        return out[~hit]

    def report(self) -> None:
        """Log how many FINALs gave no exchange (incomplete or repeated)."""
        if self.exchanges < self.finals:
            log.info("exchanges: %d of %d FINALs incomplete or repeated",
                     self.finals - self.exchanges, self.finals)


#: What names one exchange: a repeated FINAL of it matches the same POLL.
_KEY = ("anchor", "tag", "seq", "poll_rx")


def _carried(kept: pd.DataFrame | None, new: pd.DataFrame) -> pd.DataFrame:
    """Return the carried lines then the window's (both in host-time order)."""
    if kept is None or not len(kept):
        return new
    return pd.concat([kept, new], ignore_index=True)


def _typed(out: pd.DataFrame) -> pd.DataFrame:
    """Return the exchanges in :data:`EXCHANGE_COLUMNS` with their final dtypes."""
    out = out.copy()
    for col in _TS_COLS:
        out[col] = out[col].astype(np.int64)
    for col in ("rxp_dbm", "fpp_dbm"):
        if col not in out.columns:
            out[col] = np.nan
    out = out[list(EXCHANGE_COLUMNS)].reset_index(drop=True)
    for col in ("anchor", "tag"):
        out[col] = out[col].astype("category")
    return out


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
