"""Replay a method over a log: the estimates table, clock traces and per-fix measurements.

``replay(log, "tdoa-kf")`` is what ``uwb-replay`` runs; the estimates table is
documented in docs/methods.md ("Estimates table").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from workbench.model.errors import MethodError, WorkbenchError
from workbench.model.survey import Survey, load_survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import VELOCITY_COLUMNS, PipelineOutput, str_categorical
from workbench.pipelines.registry import (
    LogTables,
    Method,
    configure,
    get_method,
    method_label,
    run_method,
)
from workbench.pipelines.solve import Progress

logger = logging.getLogger(__name__)


class EstimatesFormatError(WorkbenchError, ValueError):
    """An estimates file name with an unsupported suffix."""


@dataclass(frozen=True)
class ReplayResult:
    """A method's output over a log.

    estimates: one row per fix (docs/methods.md); clock_traces: per anchor per SYNC,
    skew_ppm, offset_resid_ns, innovation_ns, sigma_offset_ns, sigma_skew_ppm (empty for
    measurement-layer methods); measurements: per fix (``fix`` = row of estimates) per
    anchor pair, ddiff_m, sigma_m, gated, residual_m; counts: events and rejections;
    timings_s: seconds per stage; snapshots: a track method's accepted snapshot fixes (the
    ones it starts and reacquires from) in the estimates' columns, None for other methods.
    """

    method: str
    config: MethodConfig
    survey: Survey
    estimates: pd.DataFrame
    clock_traces: pd.DataFrame
    measurements: pd.DataFrame
    counts: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    snapshots: pd.DataFrame | None = None

    @property
    def has_truth(self) -> bool:
        """Return whether the estimates carry truth columns."""
        return "err_m" in self.estimates.columns


def _survey_of(log: Any, survey: Survey | str | Path | None) -> Survey:
    """Return the survey to use: the given one (or file), else the log's own."""
    if isinstance(survey, Survey):
        return survey
    if survey is not None:
        return load_survey(survey)
    own = getattr(log, "survey", None)
    if own is None:
        raise MethodError("the log has no survey attached; pass one (--survey site.toml)")
    return own


def truth_at(
    truth: pd.DataFrame, t_ns: np.ndarray, tag: np.ndarray | pd.Categorical
) -> np.ndarray:
    """Return (n, 3) truth positions interpolated at ``t_ns`` per ``tag`` (NaN outside its span).

    ``tag`` (n,): names, or a Categorical of them (as in an estimates table).
    """
    out = np.full((len(t_ns), 3), np.nan)
    if not len(truth):
        return out
    fix_tags = tag if isinstance(tag, pd.Categorical) else str_categorical(np.asarray(tag))
    fix_codes = fix_tags.codes
    truth_tags = truth["tag"].astype("category")
    # a missing truth tag reads "nan", as astype(str) spells it: code -1 picks the last name
    truth_names = np.append(np.asarray(truth_tags.cat.categories, dtype=object).astype(str), "nan")
    truth_codes = truth_tags.cat.codes.to_numpy()
    t_all = truth["t_ns"].to_numpy()
    xyz = [truth[col].to_numpy(dtype=float) for col in ("x_m", "y_m", "z_m")]
    for code, name in enumerate(fix_tags.categories):
        sel = np.flatnonzero(np.isin(truth_codes, _code_positions(truth_names, str(name))))
        if not len(sel):
            continue
        rows = np.flatnonzero(fix_codes == code)
        order = np.argsort(t_all[sel], kind="stable")
        t = t_all[sel][order]
        for j, v in enumerate(xyz):
            out[rows, j] = np.interp(t_ns[rows], t, v[sel][order], left=np.nan, right=np.nan)
    return out


def _code_positions(names: np.ndarray, name: str) -> np.ndarray:
    """Return the categorical codes whose name is ``name`` (-1 for the trailing "nan")."""
    hits = np.flatnonzero(names == name)
    return np.where(hits == len(names) - 1, -1, hits)


def _constant_categorical(value: str, n: int) -> pd.Categorical[str]:
    """Return ``pd.Categorical([value] * n)`` without building the list."""
    if not n:
        return pd.Categorical([value] * n)
    return pd.Categorical.from_codes(np.zeros(n, dtype=np.int8), categories=pd.Index([value]))


def estimates_frame(out: PipelineOutput, label: str, truth: pd.DataFrame | None) -> pd.DataFrame:
    """Return the estimates table of a pipeline's output (columns: BASE, [COV_Z], TAIL, [TRUTH])."""
    f = out.fixes
    cov = f.cov_m2
    n = len(out.t_ns)
    cols: dict[str, Any] = {
        "t_ns": out.t_ns.astype(np.int64),
        "tag": str_categorical(out.tag),
        "seq": out.seq.astype(np.int64),
        "method": _constant_categorical(label, n),
        "x_m": f.xyz_m[:, 0],
        "y_m": f.xyz_m[:, 1],
        "z_m": f.xyz_m[:, 2] if out.dims == 3 else np.full(n, np.nan),
        "cov_xx_m2": cov[:, 0, 0],
        "cov_xy_m2": cov[:, 0, 1],
        "cov_yy_m2": cov[:, 1, 1],
    }
    if out.dims == 3:
        cols.update(cov_xz_m2=cov[:, 0, 2], cov_yz_m2=cov[:, 1, 2], cov_zz_m2=cov[:, 2, 2])
    cols.update(
        n_anchors=out.n_anchors.astype(np.int64),
        residual_rms_m=f.residual_rms_m,
        status=str_categorical(f.status),
    )
    if out.velocity_mps is not None:
        cols.update(zip(VELOCITY_COLUMNS, out.velocity_mps.T))
    if truth is not None and len(truth):
        p = truth_at(truth, out.t_ns, cols["tag"])
        d = f.xyz_m[:, : out.dims] - p[:, : out.dims]
        cols.update(
            truth_x_m=p[:, 0],
            truth_y_m=p[:, 1],
            truth_z_m=p[:, 2],
            err_m=np.sqrt((d * d).sum(axis=1)),
        )
    return pd.DataFrame(cols)


def resolve(
    method: str | Method, config: MethodConfig | str | Path | dict[str, Any] | None
) -> tuple[Method, MethodConfig]:
    """Return (method, config): a registered name or Method, and a config, variant file or table."""
    m = get_method(method) if isinstance(method, str) else method
    if isinstance(config, MethodConfig):
        return m, config
    return m, configure(m, config)


def replay(
    log: LogTables,
    method: str | Method,
    *,
    config: MethodConfig | str | Path | dict[str, Any] | None = None,
    tag: str | None = None,
    survey: Survey | str | Path | None = None,
    progress: Progress | None = None,
) -> ReplayResult:
    """Return the ReplayResult of ``method`` over ``log`` (a workbench.logformat.Log or alike).

    ``config``: a MethodConfig, a variant TOML path or table, or None (the defaults);
    ``survey``: overrides the log's attached survey; ``progress(stage, done, total)``.
    Raises MethodError for an unknown method, a bad config, or a log without the events
    the method needs.
    """
    m, cfg = resolve(method, config)
    site = _survey_of(log, survey)
    out = run_method(log, m, cfg, site, tag, progress)
    label = method_label(m, cfg)
    truth = getattr(log, "truth", None)
    estimates = estimates_frame(out, label, truth)
    snapshots = None if out.snapshots is None else estimates_frame(out.snapshots, label, truth)
    meas = out.measurements
    if len(meas):
        meas = meas.assign(t_ns=out.t_ns[meas["fix"].to_numpy()])
    logger.info(
        "%s: %d fixes, %d ok", label, len(estimates), int((estimates["status"] == "ok").sum())
    )
    return ReplayResult(
        label, cfg, site, estimates, out.clock_traces, meas, out.counts, out.timings_s, snapshots
    )


def estimates_format(path: str | Path) -> str:
    """Return "parquet" or "csv" from the suffix of ``path``; else EstimatesFormatError."""
    suffix = Path(path).suffix.lower()
    if suffix not in (".parquet", ".csv"):
        raise EstimatesFormatError(f"estimates file {path} must end in .parquet or .csv")
    return suffix[1:]


def write_estimates(estimates: pd.DataFrame, path: str | Path) -> Path:
    """Return ``path`` after writing the estimates table there, as Parquet or CSV by its suffix."""
    p = Path(path)
    if estimates_format(p) == "parquet":
        estimates.to_parquet(p, index=False)
    else:
        estimates.to_csv(p, index=False)
    return p
