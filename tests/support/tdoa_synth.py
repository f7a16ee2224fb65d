"""A small seeded forward-TDoA log for the pipeline tests: known geometry, clocks and noise.

Every node's counter reads c0 + (t (1 + e) + drift t^2 / 2) / tick, wrapped to 40 bits,
with c0 random over the whole counter range; each RX timestamp gets Gaussian noise
(``sigma_ts_ps``), TX timestamps get ``sigma_tx_ps``. The sync node broadcasts a SYNC
every ``sync_interval_s``; each tag sends a RANGE ``range_delay_s`` after each SYNC
(tags 2 ms apart). Host times are the true times plus 1-3 ms of gateway latency.
The clocks have no oscillator noise here: the clock models' noise behaviour is tested
in tests/workbench/clocks with a two-state oscillator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from workbench.model.constants import C_AIR_M_S, TICK_S, TS_MASK, TS_WRAP
from workbench.model.survey import Survey, parse_survey

#: The paper's room: anchors A, B, C and the sync node S (2-D).
PAPER_ANCHORS = {"A": (5.2, 4.3, 0.0), "B": (0.0, 0.0, 0.0), "C": (0.0, 4.3, 0.0)}
SQUARE_ANCHORS = {
    "A": (0.0, 0.0, 0.0),
    "B": (6.0, 0.0, 0.0),
    "C": (6.0, 5.0, 0.0),
    "D": (0.0, 5.0, 0.0),
}
SYNC_M = (2.0, 0.0, 0.0)
START_NS = 1_700_000_000_000_000_000

Position = tuple[float, float, float] | Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class SynthLog:
    """The tables of a generated log (the attributes a Log has that replay reads)."""

    rx: pd.DataFrame
    tx: pd.DataFrame
    truth: pd.DataFrame
    survey: Survey
    tdoa: pd.DataFrame = field(
        default_factory=lambda: pd.DataFrame(
            columns=["t_ns", "tag", "anchor_a", "anchor_b", "ddiff_m", "var_m2"]
        )
    )
    skews_ppm: dict[str, float] = field(default_factory=dict)


def survey_of(
    anchors: dict[str, tuple[float, float, float]],
    sync_m: tuple[float, float, float],
    dims: int = 2,
) -> Survey:
    """Return a survey with the anchors and one sync node ``S``."""
    lines = ["version = 1", 'name = "synth"', 'frame = "room"', f"dimensions = {dims}"]
    for node_id, pos, role in [
        *((k, v, "anchor") for k, v in anchors.items()),
        ("S", sync_m, "sync"),
    ]:
        lines += ["[[node]]", f'id = "{node_id}"', f'role = "{role}"', f"position_m = {list(pos)}"]
    return parse_survey("\n".join(lines) + "\n")


class _Clock:
    """A node counter: random start, rate error, optional linear frequency drift and a reboot."""

    def __init__(
        self,
        rng: np.random.Generator,
        skew_ppm: float,
        drift_ppm_per_s: float,
        reboot_s: float | None = None,
    ) -> None:
        self.c0 = float(rng.integers(0, TS_WRAP))
        self.c1 = float(rng.integers(0, TS_WRAP))  # the counter's start after the reboot
        self.skew = skew_ppm * 1e-6
        self.drift = drift_ppm_per_s * 1e-6
        self.reboot_s = np.inf if reboot_s is None else reboot_s

    def ticks(self, t_s: np.ndarray) -> np.ndarray:
        before = t_s < self.reboot_s
        t = np.where(before, t_s, t_s - self.reboot_s)
        run = (t * (1.0 + self.skew) + 0.5 * self.drift * t**2) / TICK_S
        return np.where(before, self.c0, self.c1) + run


def _stamp(rng: np.random.Generator, clock: _Clock, t_s: np.ndarray, sigma_ps: float) -> np.ndarray:
    """Return 40-bit integer timestamps of true times ``t_s`` with timestamp noise."""
    exact = clock.ticks(t_s) + rng.standard_normal(len(t_s)) * (sigma_ps * 1e-12 / TICK_S)
    return np.rint(exact).astype(np.int64) & TS_MASK


def _positions(pos: Position, t_s: np.ndarray) -> np.ndarray:
    if callable(pos):
        return np.asarray(pos(t_s), dtype=float)
    return np.tile(np.asarray(pos, dtype=float), (len(t_s), 1))


def _rx_rows(
    node: str,
    src: str,
    frame: str,
    seq: np.ndarray,
    ts: np.ndarray,
    t_s: np.ndarray,
    rng: np.random.Generator,
    extra: np.ndarray | None = None,
) -> pd.DataFrame:
    n = len(ts)
    return pd.DataFrame(
        {
            "t_ns": START_NS + np.rint(t_s * 1e9 + rng.uniform(1e6, 3e6, n)).astype(np.int64),
            "gateway": node,
            "node": node,
            "lseq": -1,
            "frame": frame,
            "src": src,
            "seq": seq.astype(np.int64),
            "ts": ts,
            "rxp_dbm": rng.uniform(-85, -70, n),
            "fpp_dbm": np.nan,
            "cfo_ppm": np.nan,
            "sync_tx_ts": np.full(n, -1, dtype=np.int64) if extra is None else extra,
            "poll_tx_ts": -1,
            "resp_rx_ts": -1,
            "final_tx_ts": -1,
        }
    )


def _finish(df: pd.DataFrame, cats: tuple[str, ...]) -> pd.DataFrame:
    df = df.sort_values("t_ns", kind="stable").reset_index(drop=True)
    for rows in df.groupby("node", sort=False).indices.values():
        df.loc[rows, "lseq"] = np.arange(len(rows)) % 65536
    for col in cats:
        df[col] = df[col].astype("category")
    return df


def make_log(
    seed: int,
    *,
    anchors: dict[str, tuple[float, float, float]] | None = None,
    tags: dict[str, Position] | None = None,
    sync_interval_s: float = 0.1,
    range_delay_s: float = 0.099,
    duration_s: float = 20.0,
    sigma_ts_ps: float = 150.0,
    sigma_tx_ps: float = 0.0,
    skews_ppm: dict[str, float] | None = None,
    drift_ppm_per_s: float = 0.0,
    loss_prob: float = 0.0,
    with_tx_lines: bool = True,
    with_sync_extra: bool = True,
    reboots: dict[str, float] | None = None,
) -> SynthLog:
    """Return a seeded forward-TDoA log in the paper's room (or over ``anchors``).

    ``reboots`` maps a node to the time (s) its counter restarts at a new random value
    (no BOOT line is written: the pipeline must see the jump itself).
    """
    rng = np.random.default_rng(seed)
    anchors = PAPER_ANCHORS if anchors is None else anchors
    tags = {"T1": (0.0, 2.0, 0.0)} if tags is None else tags
    names = [*anchors, "S"]
    skews = skews_ppm or {n: float(rng.uniform(-20, 20)) for n in names}
    reboots = reboots or {}
    clocks = {
        n: _Clock(rng, skews[n], drift_ppm_per_s if n != "S" else 0.0, reboots.get(n))
        for n in names
    }
    t_sync = np.arange(0.05, duration_s, sync_interval_s)
    seq_sync = np.arange(len(t_sync)) % 256
    tx_ts = _stamp(rng, clocks["S"], t_sync, sigma_tx_ps)
    rx_parts, truth_parts = [], []
    for a, pos in anchors.items():
        heard = rng.random(len(t_sync)) >= loss_prob
        t_rx = t_sync + np.linalg.norm(np.subtract(pos, SYNC_M)) / C_AIR_M_S
        extra = tx_ts[heard] if with_sync_extra else None
        rx_parts.append(
            _rx_rows(
                a,
                "S",
                "SYNC",
                seq_sync[heard],
                _stamp(rng, clocks[a], t_rx[heard], sigma_ts_ps),
                t_rx[heard],
                rng,
                extra,
            )
        )
    for j, (tag, where) in enumerate(tags.items()):
        t_tx = t_sync + range_delay_s + 0.002 * j
        p = _positions(where, t_tx)
        t_truth = np.arange(0.0, duration_s + 0.5, 0.01)  # 100 Hz, past the last report
        pt = _positions(where, t_truth)
        truth_parts.append(
            pd.DataFrame(
                {
                    "t_ns": START_NS + np.rint(t_truth * 1e9).astype(np.int64),
                    "tag": tag,
                    "x_m": pt[:, 0],
                    "y_m": pt[:, 1],
                    "z_m": pt[:, 2],
                }
            )
        )
        seq = np.arange(len(t_tx)) % 256
        for a, pos in anchors.items():
            heard = rng.random(len(t_tx)) >= loss_prob
            t_rx = t_tx + np.linalg.norm(p - np.asarray(pos), axis=1) / C_AIR_M_S
            rx_parts.append(
                _rx_rows(
                    a,
                    tag,
                    "RANGE",
                    seq[heard],
                    _stamp(rng, clocks[a], t_rx[heard], sigma_ts_ps),
                    t_rx[heard],
                    rng,
                )
            )
    tx = pd.DataFrame(
        {
            "t_ns": START_NS
            + np.rint(t_sync * 1e9 + rng.uniform(1e6, 3e6, len(t_sync))).astype(np.int64),
            "gateway": "S",
            "node": "S",
            "lseq": -1,
            "frame": "SYNC",
            "dst": "*",
            "seq": seq_sync.astype(np.int64),
            "ts": tx_ts,
        }
    )
    if not with_tx_lines:
        tx = tx.iloc[:0]
    return SynthLog(
        rx=_finish(pd.concat(rx_parts, ignore_index=True), ("gateway", "node", "frame", "src")),
        tx=_finish(tx, ("gateway", "node", "frame", "dst")),
        truth=pd.concat(truth_parts, ignore_index=True).sort_values("t_ns", kind="stable"),
        survey=survey_of(anchors, SYNC_M),
        skews_ppm=skews,
    )
