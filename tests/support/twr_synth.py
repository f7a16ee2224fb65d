"""Seeded DS-TWR exchanges for the TWR tests: rx/tx tables as the log reader returns them.

A tag ranges round robin with every anchor: POLL at a true time, the anchor's RESP
``reply_b_s`` after receiving it, the tag's FINAL ``reply_a_s`` after the RESP.
Each node's 40-bit counter starts at a random value and runs at (1 + skew); each RX
timestamp gets Gaussian noise ``sigma_ts_s`` (a reported TX time is exact, RADIO.md)
and every timestamp is rounded to a tick. A flight to
anchor k lasts (scale_k * d + bias_k) / c: the per-anchor bias and scale that
calibration must find.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from workbench.model.constants import C_AIR_M_S, TICK_S, TS_MASK, TS_WRAP

if TYPE_CHECKING:
    from workbench.logformat.reader import Log
    from workbench.model.survey import Survey


@dataclass(frozen=True)
class TwrWorld:
    """A DS-TWR setup: anchors {id: (x, y, z)}, clock skews, per-anchor bias and scale."""

    anchors: dict[str, tuple[float, float, float]]
    tag: str = "T1"
    period_s: float = 0.1
    gap_s: float = 0.004
    reply_a_s: float = 0.0005
    reply_b_s: float = 0.0005
    sigma_ts_s: float = 0.0
    skew_ppm: dict[str, float] = field(default_factory=dict)
    bias_m: dict[str, float] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)
    loss: float = 0.0


@dataclass(frozen=True)
class TwrTables:
    """The generated rx, tx and truth tables, and the true position at each FINAL (n, 3)."""

    rx: pd.DataFrame
    tx: pd.DataFrame
    truth: pd.DataFrame
    final_xyz_m: np.ndarray


def _clock(rng: np.random.Generator, skew_ppm: float) -> Callable[[np.ndarray], np.ndarray]:
    start = int(rng.integers(0, TS_WRAP))

    def read(t_s: np.ndarray, noise: np.ndarray) -> np.ndarray:
        ticks = np.rint((t_s * (1 + skew_ppm * 1e-6) + noise) / TICK_S).astype(np.int64)
        return (ticks + start) & TS_MASK

    return read


def _cat(values: list[str] | np.ndarray) -> pd.Categorical:
    return pd.Categorical(np.asarray(values, dtype=object).astype(str))


def generate(world: TwrWorld, position: Callable[[np.ndarray], np.ndarray], n_rounds: int,
             seed: int, t0_ns: int = 1_700_000_000_000_000_000) -> TwrTables:
    """Return the tables of ``n_rounds`` rounds; ``position(t_s (n,)) -> (n, 3)`` is the path."""
    rng = np.random.default_rng(seed)
    ids = list(world.anchors)
    k = len(ids)
    n = n_rounds * k
    j = np.tile(np.arange(k), n_rounds)
    t_poll = np.repeat(np.arange(n_rounds) * world.period_s, k) + j * world.gap_s
    p = position(t_poll)
    a = np.array([world.anchors[i] for i in ids])[j]
    d = np.linalg.norm(p - a, axis=1)
    scale = np.array([world.scale.get(i, 1.0) for i in ids])[j]
    bias = np.array([world.bias_m.get(i, 0.0) for i in ids])[j]
    tof = (scale * d + bias) / C_AIR_M_S
    t = {"poll_tx": t_poll}
    t["poll_rx"] = t["poll_tx"] + tof
    t["resp_tx"] = t["poll_rx"] + world.reply_b_s
    t["resp_rx"] = t["resp_tx"] + tof
    t["final_tx"] = t["resp_rx"] + world.reply_a_s
    t["final_rx"] = t["final_tx"] + tof
    tag_clock = _clock(rng, world.skew_ppm.get(world.tag, 0.0))
    clocks = {i: _clock(rng, world.skew_ppm.get(i, 0.0)) for i in ids}
    noise = {name: rng.normal(0.0, world.sigma_ts_s, n)
             if world.sigma_ts_s > 0 and name.endswith("_rx") else np.zeros(n) for name in t}
    ts = {name: tag_clock(t[name], noise[name]) for name in ("poll_tx", "resp_rx", "final_tx")}
    for name in ("poll_rx", "resp_tx", "final_rx"):
        ts[name] = np.zeros(n, dtype=np.int64)
        for c, i in enumerate(ids):
            m = j == c
            ts[name][m] = clocks[i](t[name][m], noise[name][m])
    seq = np.arange(n) % 256
    host = {name: t0_ns + np.rint((t[name] + 0.002) * 1e9).astype(np.int64) for name in t}
    keep = {name: rng.random(n) >= world.loss for name in ("poll_rx", "resp_tx", "final_rx")}
    node = np.array(ids, dtype=object)[j]
    rx = _rx_rows(world.tag, node, seq, host, ts, keep)
    mk = keep["resp_tx"]
    tx = pd.DataFrame({
        "t_ns": host["resp_tx"][mk], "gateway": _cat(node[mk]), "node": _cat(node[mk]),
        "lseq": np.arange(mk.sum()), "frame": _cat(["RESP"] * int(mk.sum())),
        "dst": _cat([world.tag] * int(mk.sum())), "seq": seq[mk], "ts": ts["resp_tx"][mk],
    })
    truth = pd.DataFrame({"t_ns": host["final_rx"], "tag": _cat([world.tag] * n),
                          "x_m": p[:, 0], "y_m": p[:, 1], "z_m": p[:, 2]})
    return TwrTables(rx, tx.sort_values("t_ns").reset_index(drop=True), truth, p)


def _rx_rows(tag: str, node: np.ndarray, seq: np.ndarray, host: dict[str, np.ndarray],
             ts: dict[str, np.ndarray], keep: dict[str, np.ndarray]) -> pd.DataFrame:
    parts = []
    for frame, name in (("POLL", "poll_rx"), ("FINAL", "final_rx")):
        m = keep[name]
        cnt = int(m.sum())
        final = frame == "FINAL"
        parts.append(pd.DataFrame({
            "t_ns": host[name][m], "node": node[m], "frame": [frame] * cnt, "src": [tag] * cnt,
            "seq": seq[m], "ts": ts[name][m], "rxp_dbm": np.full(cnt, -75.0),
            "fpp_dbm": np.full(cnt, -76.0), "cfo_ppm": np.full(cnt, np.nan),
            "sync_tx_ts": np.full(cnt, -1, dtype=np.int64),
            "poll_tx_ts": ts["poll_tx"][m] if final else np.full(cnt, -1, dtype=np.int64),
            "resp_rx_ts": ts["resp_rx"][m] if final else np.full(cnt, -1, dtype=np.int64),
            "final_tx_ts": ts["final_tx"][m] if final else np.full(cnt, -1, dtype=np.int64),
        }))
    rx = pd.concat(parts).sort_values("t_ns", kind="stable").reset_index(drop=True)
    rx.insert(1, "gateway", _cat(rx["node"].to_numpy()))
    rx.insert(3, "lseq", np.arange(len(rx)))
    for col in ("node", "frame", "src"):
        rx[col] = _cat(rx[col].to_numpy())
    return rx


def static(xyz: tuple[float, float, float]) -> Callable[[np.ndarray], np.ndarray]:
    """Return a path that stays at ``xyz``."""
    return lambda t_s: np.tile(np.asarray(xyz, dtype=np.float64), (len(t_s), 1))


def circle(centre: tuple[float, float, float], radius_m: float, speed_m_s: float
           ) -> Callable[[np.ndarray], np.ndarray]:
    """Return a path around a horizontal circle at constant speed."""
    def path(t_s: np.ndarray) -> np.ndarray:
        ang = t_s * speed_m_s / radius_m
        c = np.asarray(centre, dtype=np.float64)
        return np.column_stack([c[0] + radius_m * np.cos(ang), c[1] + radius_m * np.sin(ang),
                                np.full(len(t_s), c[2])])
    return path


def survey_of(world: TwrWorld, dims: int = 2) -> Survey:
    """Return a survey holding the world's anchors."""
    from workbench.model.events import Role
    from workbench.model.survey import Survey, SurveyNode

    nodes = tuple(SurveyNode(i, Role.ANCHOR, tuple(map(float, xyz)))  # type: ignore[arg-type]
                  for i, xyz in world.anchors.items())
    return Survey(name="synthetic", frame="room", dimensions=dims, nodes=nodes)


def as_log(tables: TwrTables, survey: Survey | None, ranges: pd.DataFrame | None = None) -> Log:
    """Return an in-memory Log holding the generated tables (no file behind it)."""
    from workbench.logformat.reader import Log, empty_table

    return Log(path=Path("<synthetic>"), metadata={}, survey=survey, scenario_toml=None,
               gateways={}, rx=tables.rx, tx=tables.tx, boot=empty_table("boot"),
               hb=empty_table("hb"), truth=tables.truth,
               ranges=empty_table("ranges") if ranges is None else ranges,
               tdoa=empty_table("tdoa"), status=empty_table("status"),
               rejects=empty_table("rejects"))


def write_log(path: Path, tables: TwrTables, survey: Survey, *, truth: bool = True) -> None:
    """Write the tables as the gateways' lines (through the real codec and ingest) to a log."""
    from workbench.gateway.codec import format_line
    from workbench.logformat.writer import LogWriter
    from workbench.model.events import Frame, Rx, Tx

    rows: list[tuple[int, str, object]] = []
    for r in tables.rx.itertuples(index=False):
        final = r.frame == "FINAL"
        extra = {k: int(getattr(r, k)) for k in ("poll_tx_ts", "resp_rx_ts", "final_tx_ts")} \
            if final else {}
        rows.append((int(r.t_ns), str(r.node), Rx(str(r.node), 0, Frame(str(r.frame)), str(r.src),
                                                   int(r.seq), int(r.ts), r.rxp_dbm, r.fpp_dbm,
                                                   None, **extra)))
    for r in tables.tx.itertuples(index=False):
        rows.append((int(r.t_ns), str(r.node), Tx(str(r.node), 0, Frame.RESP, str(r.dst),
                                                   int(r.seq), int(r.ts))))
    rows.sort(key=lambda x: x[0])
    # A serial port delivers bytes in chunks: one chunk per gateway per 50 ms, stamped with
    # its last line's host time (the bulk parser's cost is per chunk).
    chunks: dict[tuple[int, str], list[bytes]] = {}
    stamp: dict[tuple[int, str], int] = {}
    lseq: dict[str, int] = {}
    for t_ns, gw, ev in rows:
        n = lseq.get(gw, 0)
        lseq[gw] = n + 1
        key = (t_ns // 50_000_000, gw)
        line = format_line(replace(ev, lseq=n % 65536))  # type: ignore[type-var]
        chunks.setdefault(key, []).append(line)
        stamp[key] = t_ns
    with LogWriter(path, survey=survey, source="twr test") as w:
        for gw in sorted(lseq):
            w.add_gateway(gw, f"loop://{gw}")
        for key in sorted(chunks, key=lambda k: stamp[k]):
            w.write_raw(key[1], stamp[key], b"".join(chunks[key]))
        if truth:
            tr = tables.truth
            w.write_truth(tr["t_ns"].to_numpy(), tr["tag"].astype(str).to_numpy(),
                          tr["x_m"].to_numpy(), tr["y_m"].to_numpy(), tr["z_m"].to_numpy())
