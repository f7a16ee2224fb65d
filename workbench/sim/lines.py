"""Fast formatting of many gateway lines from columns, equal to ``codec.format_line``.

One tight loop per homogeneous group (all BOOTs, all HBs, all TX of one frame,
all RX of one frame of a node); tests check byte equality with the codec's
event-by-event formatter.
"""

from __future__ import annotations

from binascii import crc_hqx
from dataclasses import dataclass

import numpy as np

from workbench.model.constants import TS_MASK
from workbench.model.events import RX_EXTRAS, Frame


def finish(payloads: list[str]) -> list[bytes]:
    """Return complete wire lines (``$``, CRC, CR LF) for payloads between ``$`` and ``*``."""
    out: list[bytes] = []
    append = out.append
    for text in payloads:
        p = text.encode("ascii")
        append(b"$%s*%04X\r\n" % (p, crc_hqx(p, 0xFFFF)))
    return out


@dataclass(frozen=True, slots=True)
class TxGroup:
    """TX lines of one frame type: arrays (n,)."""

    frame: Frame
    dst: list[str]
    seq: np.ndarray
    ts: np.ndarray


@dataclass(frozen=True, slots=True)
class RxGroup:
    """RX lines of one frame type: arrays (n,); ``extras`` in RX_EXTRAS[frame] order."""

    frame: Frame
    src: list[str]
    seq: np.ndarray
    ts: np.ndarray
    rxp_dbm: np.ndarray
    fpp_dbm: np.ndarray
    cfo_ppm: np.ndarray
    extras: tuple[np.ndarray, ...] = ()


@dataclass(frozen=True, slots=True)
class HbGroup:
    """HB lines: arrays (n,)."""

    uptime_ms: np.ndarray
    temp_c: np.ndarray
    rx_ok: np.ndarray
    rx_err: np.ndarray


@dataclass(frozen=True, slots=True)
class BootGroup:
    """BOOT lines (one per power-up): ``n`` copies of the same fields."""

    n: int
    fw: str
    role: str
    ant_delay_ticks: int


def boot_payloads(node: str, lseq: list[int], g: BootGroup) -> list[str]:
    """Return BOOT payloads."""
    tail = f",BOOT,{g.fw},{g.role},{g.ant_delay_ticks}"
    return [f"UWB,1,{node},{q}{tail}" for q in lseq]


def hb_payloads(node: str, lseq: list[int], g: HbGroup) -> list[str]:
    """Return HB payloads."""
    head = f"UWB,1,{node},"
    return [
        f"{head}{q},HB,{u},{c:.1f},{ok},{err}"
        for q, u, c, ok, err in zip(
            lseq, g.uptime_ms.tolist(), g.temp_c.tolist(), g.rx_ok.tolist(), g.rx_err.tolist()
        )
    ]


def tx_payloads(node: str, lseq: list[int], g: TxGroup) -> list[str]:
    """Return TX payloads."""
    head = f"UWB,1,{node},"
    mid = f",TX,{g.frame.value},"
    ts = (g.ts & TS_MASK).tolist()
    return [
        f"{head}{q}{mid}{d},{s},{t:010X}" for q, d, s, t in zip(lseq, g.dst, g.seq.tolist(), ts)
    ]


def rx_payloads(node: str, lseq: list[int], g: RxGroup) -> list[str]:
    """Return RX payloads, extras (timestamps) appended in wire order."""
    head = f"UWB,1,{node},"
    mid = f",RX,{g.frame.value},"
    cols = zip(
        lseq,
        g.src,
        g.seq.tolist(),
        (g.ts & TS_MASK).tolist(),
        g.rxp_dbm.tolist(),
        g.fpp_dbm.tolist(),
        g.cfo_ppm.tolist(),
    )
    base = [
        f"{head}{q}{mid}{s},{n},{t:010X},{p:.1f},{f:.1f},{c:.3f}" for q, s, n, t, p, f, c in cols
    ]
    if len(g.extras) != len(RX_EXTRAS[g.frame]):
        raise ValueError(f"{g.frame} needs extras {RX_EXTRAS[g.frame]}, got {len(g.extras)}")
    if not g.extras:
        return base
    extra = [(e & TS_MASK).tolist() for e in g.extras]
    if len(extra) == 1:
        return [f"{b},{a:010X}" for b, a in zip(base, extra[0])]
    return [f"{b},{a:010X},{c:010X},{d:010X}" for b, a, c, d in zip(base, *extra)]
