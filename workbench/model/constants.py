"""Physical and protocol constants of DW1000-class radios (see PROTOCOL.md, RADIO.md)."""

from __future__ import annotations

#: Speed of light in air, m/s.
C_AIR_M_S: float = 299_702_547.0
#: One device-time tick, seconds: 1 / (128 * 499.2 MHz).
TICK_S: float = 1.0 / (128 * 499.2e6)
#: Distance light travels in one tick, metres (about 4.69 mm).
TICK_M: float = TICK_S * C_AIR_M_S
#: Timestamp counters are 40 bits wide.
TS_BITS: int = 40
TS_WRAP: int = 1 << TS_BITS
TS_MASK: int = TS_WRAP - 1
#: Line counter (lseq) range and over-the-air frame sequence range.
LSEQ_WRAP: int = 65536
SEQ_WRAP: int = 256
#: A line is at most this many bytes including the trailing CR LF.
MAX_LINE_BYTES: int = 255
PROTOCOL_VERSION: int = 1
#: Nominal antenna delay at 64 MHz PRF, ticks each way.
NOMINAL_ANT_DELAY_TICKS: int = 16436
