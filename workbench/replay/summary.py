"""The replay summary ``uwb-replay`` prints, tallied a batch of estimates at a time.

A whole-log replay adds its estimates table once, a streamed one (``--stream``) adds each
window's, and both print the same lines from the same figures: the fixes and their
rejections, the update rate, the gated counts and, where the log has truth, the errors.
What is kept is bounded whatever the log's length (:class:`ErrorTally` holds the errors
exactly up to a million fixes, then as a histogram), so the summary of a streamed replay
of any length is that of the whole-log replay, to the histogram's 0.1 % past a million
fixes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from analyses.metrics.accuracy import ErrorTally

#: Rejection counters of the pipelines and how the summary names them.
_GATED = (
    ("samples_gated_physical", "samples by the physical gate"),
    ("samples_gated_residual", "samples by the residual gate"),
    ("measurements_gated_physical", "TDoAs by the physical gate"),
    ("range_reports_nlos", "NLOS RANGE receptions"),
    ("sync_receptions_nlos", "NLOS SYNC receptions"),
)
#: The radii of the summary's "within" lines, metres.
WITHIN_M = (0.10, 0.20)


@dataclass
class FixTally:
    """The summary's figures over the estimates added so far (see the module docstring)."""

    fixes: int = 0
    ok: int = 0
    #: Rejected fixes per status, in the order first seen.
    rejected: dict[str, int] = field(default_factory=dict)
    tags: set[str] = field(default_factory=set)
    t_min_ns: int | None = None
    t_max_ns: int | None = None
    #: Whether the estimates carry truth columns (err_m).
    has_truth: bool = False
    #: The errors of the ok fixes with truth.
    errors: ErrorTally = field(default_factory=ErrorTally)
    #: Per radius of WITHIN_M, the ok fixes within it.
    within: list[int] = field(default_factory=lambda: [0] * len(WITHIN_M))
    #: 3-D estimates (a z covariance): the sums of squares of the horizontal and vertical
    #: errors of the ok fixes with truth, and how many each sums.
    three_d: bool = False
    sq_xy: float = 0.0
    n_xy: int = 0
    sq_z: float = 0.0
    n_z: int = 0

    def add(self, est: pd.DataFrame) -> None:
        """Count one batch of estimates (rows of an estimates table, docs/methods.md)."""
        if not len(est):
            return
        codes, names = _codes(est["status"])
        ok = codes == (names.index("ok") if "ok" in names else -2)
        self.fixes += len(est)
        self.ok += int(ok.sum())
        seen, first, counts = np.unique(codes[~ok], return_index=True, return_counts=True)
        for k in np.argsort(first, kind="stable"):  # in the order first seen
            name = names[seen[k]] if seen[k] >= 0 else "nan"
            self.rejected[name] = self.rejected.get(name, 0) + int(counts[k])
        tag_codes, tag_names = _codes(est["tag"])
        self.tags.update(tag_names[c] if c >= 0 else "nan" for c in np.unique(tag_codes))
        t = est["t_ns"].to_numpy()
        lo, hi = int(t.min()), int(t.max())
        self.t_min_ns = lo if self.t_min_ns is None else min(self.t_min_ns, lo)
        self.t_max_ns = hi if self.t_max_ns is None else max(self.t_max_ns, hi)
        if "err_m" not in est.columns:
            return
        self.has_truth = True
        err = est["err_m"].to_numpy()[ok]
        self.errors.add(err)
        with np.errstate(invalid="ignore"):
            self.within = [n + int(np.count_nonzero(err <= r)) for n, r in zip(self.within,
                                                                              WITHIN_M)]
        if "cov_zz_m2" in est.columns:
            self.three_d = True
            dx, dy, dz = (est[c].to_numpy()[ok] - est[f"truth_{c}"].to_numpy()[ok]
                          for c in ("x_m", "y_m", "z_m"))
            h, v = dx**2 + dy**2, dz**2
            self.sq_xy += float(np.nansum(h))
            self.n_xy += int(np.isfinite(h).sum())
            self.sq_z += float(np.nansum(v))
            self.n_z += int(np.isfinite(v).sum())

    def rate_hz(self) -> float:
        """Return the ok fixes per second per tag over the span of all fixes (NaN: none)."""
        if self.t_min_ns is None or self.t_max_ns is None or self.t_max_ns <= self.t_min_ns:
            return float("nan")
        return self.ok / ((self.t_max_ns - self.t_min_ns) * 1e-9) / max(len(self.tags), 1)

    def lines(self, method: str, counts: dict[str, int]) -> list[str]:
        """Return the summary's lines for ``method`` with its pipeline ``counts``."""
        bad = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items(),
                                                      key=lambda kv: -kv[1]))
        tags = len(self.tags)
        lines = [
            f"method        {method}",
            f"fixes         {self.ok} ok of {self.fixes}" + (f" (rejected: {bad})" if bad else ""),
            f"update rate   {self.rate_hz():.1f} Hz per tag ({tags} tag{'s' if tags != 1 else ''})",
        ]
        gated = ", ".join(f"{counts[k]} {what}" for k, what in _GATED if counts.get(k))
        if gated:
            lines.append(f"gated         {gated}")
        if not self.has_truth:
            return lines
        e = self.errors
        lines += [f"RMSE          {e.rmse_m():.3f} m", f"CEP50         {e.cep_m(50):.3f} m",
                  f"CEP95         {e.cep_m(95):.3f} m"]
        lines += [f"within {round(r * 100):d} cm  {self._pct(n):.1f} %"
                  for r, n in zip(WITHIN_M, self.within)]
        if self.three_d and self.ok:
            lines += [f"RMSE x-y      {_root_mean(self.sq_xy, self.n_xy):.3f} m",
                      f"RMSE z        {_root_mean(self.sq_z, self.n_z):.3f} m"]
        return lines

    def _pct(self, n: int) -> float:
        """Return ``n`` as a percentage of all fixes (a missing fix is never within)."""
        return 100.0 * n / self.fixes if self.fixes else float("nan")


def _codes(column: pd.Series) -> tuple[np.ndarray, list[str]]:
    """Return a string column as (codes, names): its categories' codes (-1: missing), or
    its distinct values' for a plain column."""
    if isinstance(column.dtype, pd.CategoricalDtype):
        return column.cat.codes.to_numpy(), [str(c) for c in column.cat.categories]
    names, codes = np.unique(column.astype(str).to_numpy(), return_inverse=True)
    return codes.ravel(), [str(n) for n in names]


def _root_mean(sum_sq: float, n: int) -> float:
    return float(np.sqrt(sum_sq / n)) if n else float("nan")
