"""What every pipeline returns: fixes in columns, plus the details behind them."""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from workbench.solvers.fixes import FixBatch

#: Columns of every estimates table (``replay.run.estimates_frame``), in order (3-D adds the z
#: covariance terms, truth adds 4); docs/methods.md, "Estimates table".
BASE_COLUMNS = (
    "t_ns",
    "tag",
    "seq",
    "method",
    "x_m",
    "y_m",
    "z_m",
    "cov_xx_m2",
    "cov_xy_m2",
    "cov_yy_m2",
)
COV_Z_COLUMNS = ("cov_xz_m2", "cov_yz_m2", "cov_zz_m2")
TAIL_COLUMNS = ("n_anchors", "residual_rms_m", "status")
TRUTH_COLUMNS = ("truth_x_m", "truth_y_m", "truth_z_m", "err_m")
#: Columns of a track's estimates (after the tail columns): its velocity.
VELOCITY_COLUMNS = ("vx_mps", "vy_mps", "vz_mps")


@dataclass(frozen=True)
class PipelineOutput:
    """Fixes of a method over a log, one row each, time-ordered.

    t_ns (n,) host time of the fix's first report (or newest sample); tag (n,) str;
    seq (n,) RANGE seq (-1 for measurement-layer fixes); fixes: the solver's FixBatch, its
    status "ok" or why the frame was rejected; n_anchors (n,); measurements: one row per
    fix per anchor pair (columns fix, anchor_a, anchor_b, ddiff_m, sigma_m, gated,
    residual_m); clock_traces: one row per anchor per SYNC (empty without clocks);
    counts: event and rejection counts; timings_s: seconds per stage; velocity_mps (n, 3)
    the track's velocity (None for snapshot fixes; z NaN in 2-D); snapshots: a track's
    accepted snapshot fixes, the ones it starts and reacquires from (:func:`snapshot_fixes`;
    None for a snapshot method).
    """

    dims: int
    t_ns: np.ndarray
    tag: np.ndarray
    seq: np.ndarray
    fixes: FixBatch
    n_anchors: np.ndarray
    measurements: pd.DataFrame
    clock_traces: pd.DataFrame
    counts: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)
    velocity_mps: np.ndarray | None = None
    snapshots: PipelineOutput | None = None


_NO_ROWS = pd.DataFrame()


def no_rows() -> pd.DataFrame:
    """Return a new empty table (a shallow copy of one: a third of building it)."""
    return _NO_ROWS.copy(deep=False)


def snapshot_fixes(out: PipelineOutput) -> PipelineOutput:
    """Return the accepted fixes of a snapshot output, without their details or counts."""
    ok = out.fixes.ok
    f = out.fixes
    fixes = FixBatch(f.xyz_m[ok], f.cov_m2[ok], f.residual_rms_m[ok], f.n_meas[ok], f.status[ok])
    return PipelineOutput(out.dims, out.t_ns[ok], out.tag[ok], out.seq[ok], fixes,
                          out.n_anchors[ok], pd.DataFrame({"fix": np.empty(0, np.int64)}),
                          out.clock_traces.iloc[:0], {})


class StageTimer:
    """Collects wall-clock seconds per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as stage ``name`` (accumulating)."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


def measurement_frame(
    names: tuple[str, ...],
    pair_a: np.ndarray,
    pair_b: np.ndarray,
    ddiff_m: np.ndarray,
    sigma_m: np.ndarray,
    gated: np.ndarray,
    residual_m: np.ndarray,
) -> pd.DataFrame:
    """Return one row per (fix, pair) of the padded (n, P) arrays, padding dropped.

    ``names`` (K,) the anchor of each index used in pair_a / pair_b (may repeat: clock
    columns of one anchor).
    """
    cell = np.flatnonzero(pair_a >= 0)  # row-major (fix, pair) order, as np.nonzero gives
    unique = pd.Index(list(dict.fromkeys(names)))
    lut = unique.get_indexer(pd.Index(list(names))).astype(np.int64)

    def at(values: np.ndarray) -> np.ndarray:
        return np.asarray(values).reshape(-1)[cell]

    def anchor(pair: np.ndarray) -> pd.Categorical[str]:
        return pd.Categorical.from_codes(lut[at(pair)], categories=pd.Index(unique),
                                         validate=False)

    return pd.DataFrame(
        {
            "fix": cell // max(pair_a.shape[1], 1),
            "anchor_a": anchor(pair_a),
            "anchor_b": anchor(pair_b),
            "ddiff_m": at(ddiff_m),
            "sigma_m": at(sigma_m),
            "gated": at(gated),
            "residual_m": at(residual_m),
        }
    )


def str_categorical(values: np.ndarray) -> pd.Categorical:
    """Return ``pd.Categorical(values.astype(str))``, converting only the distinct values.

    ``values`` (n,) of any dtype; they are factorized first (hash for objects, a few
    whole-column comparisons for numpy strings), so the str conversion and the sort
    touch the distinct values alone.
    """
    values = np.asarray(values)
    if values.dtype == object:
        # values that are equal but print apart (None and NaN, 1 and 1.0) would merge
        plain = pd.api.types.infer_dtype(values, skipna=False) == "string"
    else:
        plain = values.dtype.kind in "Uiub"
    if not len(values) or values.ndim != 1 or not plain:
        return pd.Categorical(values.astype(str))
    if values.dtype.kind == "U":
        codes, uniques = _factorize_strings(values)
    else:
        codes, uniques = pd.factorize(values, use_na_sentinel=False)
    names = np.asarray(uniques, dtype=object).astype(str)
    categories, remap = np.unique(names, return_inverse=True)
    return pd.Categorical.from_codes(remap.ravel()[codes],
                                     dtype=_categories_dtype(tuple(categories.tolist())),
                                     validate=False)


@functools.lru_cache(maxsize=1024)
def _categories_dtype(names: tuple[str, ...]) -> pd.CategoricalDtype:
    """Return the categorical dtype of the sorted ``names``: validating a new set of
    categories costs about a millisecond, and a stream's windows repeat the same few."""
    return pd.CategoricalDtype(pd.Index(np.array(names)))


def _factorize_strings(values: np.ndarray, few: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Return (codes (n,), uniques) of a numpy string column, in order of first appearance.

    Status-like columns hold a handful of values, one of them nearly everywhere: each
    distinct value costs one comparison with what is left, which shrinks fast. Past
    ``few`` values the rest goes to pd.factorize.
    """
    codes = np.empty(len(values), dtype=np.int64)
    left, rest = np.arange(len(values)), values
    uniques: list[str] = []
    while len(rest) and len(uniques) < few:
        same = rest == rest[0]
        codes[left[same]] = len(uniques)
        uniques.append(rest[0])
        left, rest = left[~same], rest[~same]
    if len(rest):
        more_codes, more = pd.factorize(rest, use_na_sentinel=False)
        codes[left] = more_codes + len(uniques)
        uniques.extend(np.asarray(more, dtype=object).tolist())
    return codes, np.array(uniques, dtype=object)


_FIX_FIELDS = ("xyz_m", "cov_m2", "residual_rms_m", "n_meas", "status")


def concat_fixes(parts: list[FixBatch]) -> FixBatch:
    """Return the FixBatch of consecutive row chunks (an empty batch for none)."""
    if not parts:
        return FixBatch(
            np.empty((0, 3)),
            np.empty((0, 3, 3)),
            np.empty(0),
            np.empty(0, dtype=np.int64),
            np.empty(0, dtype="<U20"),
        )
    return FixBatch(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIX_FIELDS))


def concat_outputs(outs: list[PipelineOutput], dims: int) -> PipelineOutput:
    """Return the outputs of consecutive pieces of a log as one (``fix`` renumbered)."""
    if len(outs) == 1:
        return outs[0]
    offsets = np.cumsum([0] + [len(o.t_ns) for o in outs[:-1]])
    meas = pd.concat(
        [o.measurements.assign(fix=o.measurements["fix"] + off) for o, off in zip(outs, offsets)],
        ignore_index=True,
    )
    fixes = concat_fixes([o.fixes for o in outs])

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(o, name) for o in outs])

    return PipelineOutput(
        dims,
        cat("t_ns"),
        cat("tag"),
        cat("seq"),
        fixes,
        cat("n_anchors"),
        meas,
        pd.concat([o.clock_traces for o in outs], ignore_index=True),
        {},
        velocity_mps=None if any(o.velocity_mps is None for o in outs) else cat("velocity_mps"),
        snapshots=None if any(o.snapshots is None for o in outs)
        else concat_outputs([o.snapshots for o in outs if o.snapshots is not None], dims),
    )
