"""Rerun column plumbing: an entity to send (:class:`Item`) and its rows as whole columns.

Builders hand pyarrow arrays straight to ``send_columns`` (strings, line strips) and send a
time series in one call, so a recording costs per entity, not per row.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from workbench.viewer import blueprint as bp
from workbench.viewer.geometry import (
    Strips,
)

_STRIP = rr.LineStrips2D.descriptor_strips()


_STRIP_TYPE = rr.components.LineStrip2DBatch._ARROW_DATATYPE


Sender = Callable[[rr.RecordingStream], None]


@dataclass(frozen=True, slots=True)
class Item:
    """One entity to send: its path, the panel it belongs to, and how to send it."""

    path: str
    panel: str | None
    send: Sender
    accumulate: bool = False


class _ArrowBatch:
    """A ready-made arrow array as a component batch (skips per-element Python conversion)."""

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        """Return the wrapped array."""
        return self._array


def text_column(descriptor: Any, text: np.ndarray, per_row: np.ndarray) -> rr.ComponentColumn:
    """Return a string column (one string per instance, ``per_row`` instances per row)."""
    array = pa.array(text.astype(object), type=pa.string())
    return rr.ComponentColumn(descriptor, _ArrowBatch(array), lengths=per_row)


def strip_column(strips: Strips, per_row: np.ndarray) -> rr.ComponentColumn:
    """Return a LineStrips2D strips column: ``per_row[i]`` strips in row i, in order."""
    offsets = np.zeros(len(strips.lengths) + 1, dtype=np.int32)
    np.cumsum(strips.lengths, out=offsets[1:])
    flat = pa.array(strips.points.astype(np.float32).reshape(-1), type=pa.float32())
    inner = pa.FixedSizeListArray.from_arrays(flat, type=_STRIP_TYPE.value_type)
    array = pa.ListArray.from_arrays(pa.array(offsets), inner, type=_STRIP_TYPE)
    return rr.ComponentColumn(_STRIP, _ArrowBatch(array), lengths=per_row)


def sender(path: str, times: bp.Times, columns: Any, static: Any = None) -> Sender:
    """Return a sender of one entity: optional static styling, then all rows in one call."""

    def run(rec: rr.RecordingStream) -> None:
        if static is not None:
            rec.log(path, static, static=True)
        rec.send_columns(path, indexes=times.columns(), columns=columns)

    return run


def scalar_item(path: str, panel: str, times: bp.Times, values: np.ndarray,
                 names: list[str], rgbs: list[tuple[int, int, int]]) -> Item | None:
    """Return a time series: values (n,) or (n, k) with k names; NaN rows (first column) dropped
    (None: no row left)."""
    if not len(values):
        return None
    v = values.reshape(len(values), -1)
    keep = np.isfinite(v[:, 0])
    if not keep.any():
        return None
    colors = np.array([bp.rgba(c) for c in rgbs], dtype=np.uint32)
    style = rr.SeriesLines(names=names, colors=colors, widths=[1.5] + [0.75] * (len(names) - 1))
    cols = rr.Scalars.columns(scalars=v[keep] if v.shape[1] > 1 else v[keep, 0])
    return Item(path, panel, sender(path, times.take(keep), cols, style))
