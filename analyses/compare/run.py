"""Accuracy tables over a corpus: every log replayed with every method or variant.

``compare(logs, runs)`` is what ``uwb-compare`` runs; each log is one task (read once,
every run replayed over it) for :func:`analyses.compare.parallel.run_parallel`.

Columns of the metrics table, per log and method (``pooled``: the same over every log):

* ``frames``: rows of the estimates table (RANGE frames, TWR exchanges or windows);
  ``fixes``: those with status ``ok``; ``availability_pct`` = 100 fixes / frames.
* ``update_rate_hz``: fixes per second per tag over the span of the frames.
* ``time_per_fix_ms``: wall time of the replay (read excluded) / fixes.
* Against truth, from :func:`analyses.metrics.accuracy.summarize` of the errors with NaN where a
  frame has no fix: ``rmse_m``, ``mean_m``, ``cep50_m``, ``cep95_m``, ``max_m`` over the
  fixes, ``within_10cm_pct``/``within_20cm_pct`` over all frames (no fix = outside).
  Pooled accuracy is over the logs that have truth.
* ``residual_median_m``: median of the fixes' residual RMS, the proxy without truth.

Without truth, :func:`track_table` compares the methods against each other: the distance
between the fixes of two methods for the same frame (key ``tag, seq, t_ns``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from analyses.compare.parallel import OnDone, run_parallel
from analyses.metrics.accuracy import cep_m, max_m, median_m, position_errors_m, rmse_m, summarize
from workbench import __version__
from workbench.model.errors import WorkbenchError
from workbench.pipelines.config import MethodConfig, as_dict, read_variant
from workbench.pipelines.registry import configure, get_method, method_label

log = logging.getLogger(__name__)

#: The key that pairs a fix of one run with the same frame's fix of another.
KEYS = ("tag", "seq", "t_ns")
#: Columns of a run's per-frame table (err_m NaN where there is no fix or no truth).
FIX_COLUMNS = ("t_ns", "tag", "seq", "ok", "x_m", "y_m", "z_m", "err_m", "residual_rms_m",
               "truth_x_m", "truth_y_m")
#: Tables read from each log (the others are not needed by any method).
READ_TABLES = frozenset({"rx", "tx", "boot", "truth", "tdoa", "ranges"})
POOLED = "pooled"
#: Metric columns: (key, header, format) in display order.
COLUMNS = (
    ("frames", "frames", "{:.0f}"), ("fixes", "fixes", "{:.0f}"),
    ("availability_pct", "avail %", "{:.1f}"), ("update_rate_hz", "rate Hz", "{:.2f}"),
    ("time_per_fix_ms", "ms/fix", "{:.3f}"), ("rmse_m", "RMSE m", "{:.3f}"),
    ("mean_m", "mean m", "{:.3f}"), ("cep50_m", "CEP50 m", "{:.3f}"),
    ("cep95_m", "CEP95 m", "{:.3f}"), ("max_m", "max m", "{:.3f}"),
    ("within_10cm_pct", "<=10cm %", "{:.1f}"), ("within_20cm_pct", "<=20cm %", "{:.1f}"),
    ("residual_median_m", "resid m", "{:.3f}"),
)
#: Columns whose values depend on the machine, not on the method (left out of equality checks).
TIMING_COLUMNS = ("time_per_fix_ms",)


class CompareError(WorkbenchError):
    """A corpus or a set of runs that cannot be compared (no runs, clashing names, bad window)."""


@dataclass(frozen=True)
class Run:
    """A method with one configuration: one row per log of the table."""

    label: str
    method: str
    config: MethodConfig
    source: str = ""  # the variant file, "" for the method's defaults


@dataclass(frozen=True)
class Window:
    """A time window, seconds from a log's first data event (half-open)."""

    start_s: float
    end_s: float

    @classmethod
    def parse(cls, text: str) -> Window:
        """Return the window of ``START:END`` (seconds); raises CompareError if malformed."""
        start, sep, end = text.partition(":")
        try:
            w = cls(float(start or 0.0), float(end) if end else math.inf)
        except ValueError:
            raise CompareError(f"window {text!r} must be START:END in seconds, e.g. 0:30") from None
        if not sep or not 0 <= w.start_s < w.end_s:
            raise CompareError(f"window {text!r} must be START:END with 0 <= START < END")
        return w


@dataclass(frozen=True)
class MethodRun:
    """One run over one log: its per-frame table (:data:`FIX_COLUMNS`) and replay time."""

    label: str
    method: str
    source: str
    seconds: float
    fixes: pd.DataFrame

    @property
    def has_truth(self) -> bool:
        """Return whether any fix has an error against truth."""
        return bool(np.isfinite(self.fixes["err_m"].to_numpy()).any())


@dataclass(frozen=True)
class Failure:
    """A log that could not be read (``label`` "") or a run that failed on it."""

    log: str
    label: str
    error: str


@dataclass(frozen=True)
class LogResult:
    """Every run over one log, the log's identity, and what failed."""

    name: str
    path: str
    sha256: str
    dims: int
    anchors: tuple[tuple[str, float, float], ...]  # (id, x_m, y_m) for floor plans
    runs: tuple[MethodRun, ...]
    failures: tuple[Failure, ...]
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class Task:
    """What a worker needs for one log: its path, the runs, the window."""

    path: str
    runs: tuple[Run, ...]
    window: Window | None = None


@dataclass(frozen=True)
class CompareResult:
    """A corpus run: per-log results, the metrics table, the track distances, the failures."""

    runs: tuple[Run, ...]
    results: tuple[LogResult, ...]
    table: pd.DataFrame
    tracks: pd.DataFrame
    window: Window | None = None

    @property
    def failures(self) -> list[Failure]:
        """Return every failure of every log."""
        return [f for r in self.results for f in r.failures]


def build_runs(methods: Sequence[str], configs: Sequence[str | Path] = ()) -> list[Run]:
    """Return the runs: each method with its defaults, then each variant file.

    A variant that names its method (``method = "tdoa-kf"``) runs with that method only;
    one that does not runs with every given method. Raises CompareError when there is
    nothing to run or two runs get the same label; MethodError for a bad method or file.
    """
    runs = [Run(m, m, get_method(m).config) for m in dict.fromkeys(methods)]
    for path in configs:
        named = read_variant(path).get("method")
        targets = [named] if named else list(dict.fromkeys(methods))
        if not targets:
            raise CompareError(f"{path} names no method (method = ...) and no --method is given")
        for name in targets:
            method = get_method(name)
            config = configure(method, path)
            label = method_label(method, config)
            if label in {r.label for r in runs}:
                label = f"{name}:{Path(path).stem}"
            if label in {r.label for r in runs}:
                raise CompareError(f"two runs are both labelled {label!r}; give the variants names")
            runs.append(Run(label, name, config, str(path)))
    if not runs:
        raise CompareError("nothing to run: give --method NAME or --config VARIANT.toml")
    return runs


def log_start_ns(lg: Any) -> int | None:
    """Return the host time of the log's first data event (rx, tdoa or ranges), or None."""
    starts = [int(t["t_ns"].min()) for t in (lg.rx, lg.tdoa, lg.ranges) if len(t)]
    return min(starts) if starts else None


def window_log(lg: Any, window: Window | None) -> Any:
    """Return the log with every time-stamped table cut to ``window`` (the log if None)."""
    start = log_start_ns(lg)
    if window is None or start is None:
        return lg
    lo = start + window.start_s * 1e9
    hi = start + window.end_s * 1e9 if math.isfinite(window.end_s) else math.inf
    cut = {}
    for f in dataclasses.fields(lg):
        table = getattr(lg, f.name)
        if isinstance(table, pd.DataFrame) and "t_ns" in table.columns:
            t = table["t_ns"].to_numpy()
            cut[f.name] = table[(t >= lo) & (t < hi)].reset_index(drop=True)
    return dataclasses.replace(lg, **cut)


def fix_table(estimates: pd.DataFrame) -> pd.DataFrame:
    """Return the per-frame table (:data:`FIX_COLUMNS`) of a replay's estimates table."""
    n = len(estimates)
    ok = (estimates["status"] == "ok").to_numpy(dtype=bool)
    nan = np.full(n, np.nan)

    def col(name: str) -> np.ndarray:
        return estimates[name].to_numpy(dtype=float) if name in estimates.columns else nan

    return pd.DataFrame({
        "t_ns": estimates["t_ns"].to_numpy(dtype=np.int64),
        "tag": estimates["tag"].astype(str).to_numpy(),
        "seq": estimates["seq"].to_numpy(dtype=np.int64),
        "ok": ok,
        "x_m": col("x_m"), "y_m": col("y_m"), "z_m": col("z_m"),
        "err_m": np.where(ok, col("err_m"), np.nan),
        "residual_rms_m": np.where(ok, col("residual_rms_m"), np.nan),
        "truth_x_m": col("truth_x_m"), "truth_y_m": col("truth_y_m"),
    })


def evaluate_log(lg: Any, name: str, runs: Sequence[Run]) -> tuple[list[MethodRun], list[Failure]]:
    """Return (the runs that worked, the failures) of replaying every run over ``lg``."""
    from workbench.replay.run import replay

    done: list[MethodRun] = []
    failures: list[Failure] = []
    for run in runs:
        start = time.perf_counter()
        try:
            result = replay(lg, run.method, config=run.config)
        except WorkbenchError as err:
            failures.append(Failure(name, run.label, str(err)))
            log.info("%s: %s failed: %s", name, run.label, err)
            continue
        except Exception as err:  # a crash on one log must not end a corpus run
            log.exception("%s: %s crashed", name, run.label)
            failures.append(Failure(name, run.label, f"internal error {type(err).__name__}: {err}"))
            continue
        done.append(MethodRun(run.label, run.method, run.source, time.perf_counter() - start,
                              fix_table(result.estimates)))
    return done, failures


def file_sha256(path: Path) -> str:
    """Return the hex SHA-256 of the file at ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def run_task(task: Task) -> LogResult:
    """Return the LogResult of one log: read, window, replay every run (the worker's job)."""
    from workbench.logformat.reader import read_log

    path = Path(task.path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            lg = read_log(path, tables=set(READ_TABLES))
        except WorkbenchError as err:
            failure = Failure(path.name, "", str(err))
            return LogResult(path.name, str(path), "", 0, (), (), (failure,))
        runs, failures = evaluate_log(window_log(lg, task.window), path.name, task.runs)
    survey = lg.survey
    anchors: tuple[tuple[str, float, float], ...] = ()
    if survey is not None:
        pos = survey.positions(survey.anchors)
        anchors = tuple((a, float(p[0]), float(p[1])) for a, p in zip(survey.anchors, pos))
    return LogResult(path.name, str(path), file_sha256(path), survey.dimensions if survey else 2,
                     anchors, tuple(runs), tuple(failures), tuple(str(w.message) for w in caught))


def aggregate(runs: Sequence[MethodRun]) -> dict[str, float]:
    """Return the metric columns (:data:`COLUMNS`) of one run, or pooled over several."""
    frames = pd.concat([r.fixes for r in runs], ignore_index=True)
    ok = frames["ok"].to_numpy(dtype=bool)
    n_fix = int(ok.sum())
    tag_s = sum(_span_s(r.fixes) * r.fixes["tag"].nunique() for r in runs)
    truth = [r.fixes["err_m"].to_numpy() for r in runs if r.has_truth]
    s = summarize(np.concatenate(truth) if truth else np.empty(0))
    resid = frames["residual_rms_m"].to_numpy()[ok]
    return {
        "frames": float(len(frames)), "fixes": float(n_fix),
        "availability_pct": 100.0 * n_fix / len(frames) if len(frames) else math.nan,
        "update_rate_hz": n_fix / tag_s if tag_s > 0 else math.nan,
        "time_per_fix_ms": 1e3 * sum(r.seconds for r in runs) / n_fix if n_fix else math.nan,
        "rmse_m": s.rmse_m, "mean_m": s.mean_m, "cep50_m": s.cep50_m, "cep95_m": s.cep95_m,
        "max_m": s.max_m, "within_10cm_pct": s.pct_within_10cm,
        "within_20cm_pct": s.pct_within_20cm,
        "residual_median_m": median_m(resid) if resid.size else math.nan,
    }


def _span_s(fixes: pd.DataFrame) -> float:
    t = fixes["t_ns"].to_numpy()
    return float(t.max() - t.min()) * 1e-9 if len(t) > 1 else 0.0


def metrics_table(results: Sequence[LogResult], labels: Sequence[str]) -> pd.DataFrame:
    """Return one row per log and run label, then one ``pooled`` row per label."""
    rows = [{"log": r.name, "method": m.label, "truth": m.has_truth, **aggregate([m])}
            for r in results for m in r.runs]
    for label in labels:
        mine = [m for r in results for m in r.runs if m.label == label]
        if mine:
            rows.append({"log": POOLED, "method": label, "truth": any(m.has_truth for m in mine),
                         **aggregate(mine)})
    return pd.DataFrame(rows, columns=["log", "method", "truth", *(c for c, _, _ in COLUMNS)])


def join_fixes(a: pd.DataFrame, b: pd.DataFrame,
               how: Literal["inner", "outer", "left", "right"] = "inner") -> pd.DataFrame:
    """Return the frames of two per-frame tables joined on :data:`KEYS` (suffixes _a, _b)."""
    left = a.drop_duplicates(list(KEYS)).astype({"tag": str})
    right = b.drop_duplicates(list(KEYS)).astype({"tag": str})
    return left.merge(right, on=list(KEYS), how=how, suffixes=("_a", "_b"), sort=True)


def track_distances_m(a: pd.DataFrame, b: pd.DataFrame, dims: int) -> np.ndarray:
    """Return the distances (n,) metres between the fixes of two runs for the frames both solved."""
    j = join_fixes(a[a["ok"]], b[b["ok"]])
    pa = j[["x_m_a", "y_m_a", "z_m_a"]].to_numpy(dtype=float)
    pb = j[["x_m_b", "y_m_b", "z_m_b"]].to_numpy(dtype=float)
    return position_errors_m(pa, pb, dims)


def track_table(results: Sequence[LogResult]) -> pd.DataFrame:
    """Return, per log, every run's distance to the first run's track (truth not needed)."""
    rows = []
    for r in results:
        for other in r.runs[1:]:
            d = track_distances_m(r.runs[0].fixes, other.fixes, r.dims)
            rows.append({"log": r.name, "method": other.label, "reference": r.runs[0].label,
                         "pairs": len(d), "rms_m": rmse_m(d), "median_m": median_m(d),
                         "p95_m": cep_m(d, 95.0) if len(d) else math.nan, "max_m": max_m(d)})
    return pd.DataFrame(rows, columns=["log", "method", "reference", "pairs", "rms_m", "median_m",
                                       "p95_m", "max_m"])


def unique_logs(logs: Sequence[str | Path]) -> list[Path]:
    """Return the log paths; raises CompareError for none, or two logs of one file name."""
    paths = [Path(p) for p in logs]
    if not paths:
        raise CompareError("give at least one log")
    names = [p.name for p in paths]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise CompareError(f"logs are keyed by file name and {', '.join(twice)} is given twice")
    return paths


def compare(
    logs: Sequence[str | Path],
    runs: Sequence[Run],
    *,
    window: Window | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    on_done: OnDone | None = None,
) -> CompareResult:
    """Return the CompareResult of every run over every log (in parallel; see run_parallel)."""
    tasks = [Task(str(p), tuple(runs), window) for p in unique_logs(logs)]
    results = run_parallel(run_task, tasks, jobs=jobs, scheduler=scheduler, on_done=on_done)
    return assemble(results, runs, window)


def assemble(results: Sequence[LogResult], runs: Sequence[Run],
             window: Window | None = None) -> CompareResult:
    """Return the CompareResult of per-log results (tables computed here)."""
    labels = [r.label for r in runs]
    return CompareResult(tuple(runs), tuple(results), metrics_table(results, labels),
                         track_table(results), window)


def _cell(value: Any, fmt: str) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "-"
    return fmt.format(value)


def _rows(df: pd.DataFrame, columns: Sequence[tuple[str, str, str]]) -> list[list[str]]:
    return [[_cell(row[c], f) for c, _, f in columns] for _, row in df.iterrows()]


def _aligned(cells: Sequence[str], widths: Sequence[int]) -> str:
    return "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                     for i, (c, w) in enumerate(zip(cells, widths)))


def format_text(df: pd.DataFrame, columns: Sequence[tuple[str, str, str]] | None = None) -> str:
    """Return the metrics table as aligned text, one block per log and the pooled block last."""
    cols = (("method", "method", "{}"), *(COLUMNS if columns is None else columns))
    out = []
    for name, part in df.groupby("log", sort=False):
        body = _rows(part, cols)
        widths = [max(len(h), *(len(r[i]) for r in body)) for i, (_, h, _) in enumerate(cols)]
        lines = [[h for _, h, _ in cols], *body]
        out += [f"== {name} ==", *(_aligned(cells, widths) for cells in lines), ""]
    return "\n".join(out).rstrip("\n")


def markdown_table(df: pd.DataFrame, columns: Sequence[tuple[str, str, str]]) -> str:
    """Return ``df`` as a GitHub markdown table of ``columns`` (key, header, format)."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "| " + " | ".join("---" if f == "{}" else "---:" for _, _, f in columns) + " |"
    return "\n".join([head, rule, *("| " + " | ".join(r) + " |" for r in _rows(df, columns))])


TABLE_COLUMNS = (("log", "log", "{}"), ("method", "method", "{}"), *COLUMNS)
TRACK_COLUMNS = (("log", "log", "{}"), ("method", "method", "{}"), ("reference", "vs", "{}"),
                 ("pairs", "pairs", "{:.0f}"), ("rms_m", "RMS m", "{:.4f}"),
                 ("median_m", "median m", "{:.4f}"), ("p95_m", "p95 m", "{:.4f}"),
                 ("max_m", "max m", "{:.4f}"))


def plain(value: Any) -> Any:
    """Return ``value`` with NaN/inf as None and numpy scalars as Python ones (for JSON)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def result_json(result: CompareResult) -> dict[str, Any]:
    """Return the run as plain JSON data: runs, rows, track distances, failures, warnings."""
    w = result.window
    return plain({
        "workbench_version": __version__,
        "window_s": None if w is None else [w.start_s, w.end_s],
        "runs": [{"label": r.label, "method": r.method, "variant": r.source,
                  "config": as_dict(r.config)} for r in result.runs],
        "logs": [{"name": r.name, "path": r.path, "sha256": r.sha256, "warnings": list(r.warnings)}
                 for r in result.results],
        "rows": result.table.to_dict(orient="records"),
        "tracks": result.tracks.to_dict(orient="records"),
        "failures": [dataclasses.asdict(f) for f in result.failures],
    })


def write_outputs(result: CompareResult, out_dir: str | Path) -> list[Path]:
    """Return the files written to ``out_dir``: metrics.csv, metrics.md, metrics.json."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "metrics.csv", out / "metrics.md", out / "metrics.json"]
    result.table.to_csv(paths[0], index=False)
    md = ["# Accuracy", "", markdown_table(result.table, TABLE_COLUMNS), ""]
    if len(result.tracks):
        md += ["## Distance between tracks", "", markdown_table(result.tracks, TRACK_COLUMNS), ""]
    if result.failures:
        md += ["## Skipped", "", *(f"* {f.log} {f.label}: {f.error}" for f in result.failures), ""]
    paths[1].write_text("\n".join(md), encoding="utf-8")
    paths[2].write_text(json.dumps(result_json(result), indent=1), encoding="utf-8")
    return paths


__all__ = ["COLUMNS", "FIX_COLUMNS", "KEYS", "POOLED", "CompareError", "CompareResult", "Failure",
           "LogResult", "MethodRun", "Run", "Task", "Window", "aggregate", "assemble", "build_runs",
           "compare", "evaluate_log", "fix_table", "format_text", "join_fixes", "markdown_table",
           "metrics_table", "run_task", "track_distances_m", "track_table", "window_log",
           "write_outputs"]
