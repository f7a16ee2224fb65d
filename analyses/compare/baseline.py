"""Baselines of a corpus run, and the regression decision against one.

A baseline file (JSON) holds, per log and run label: the method, variant file, its full
configuration, the package version, the metrics row, and every frame's fix compactly
(``tag, seq, t_ns`` key, ok, error, residual and position; float32, zip-deflated, base64).

:func:`compare_to_baseline` pairs each new run with its baseline entry frame by frame
(same key) and, per gated metric, bootstraps the change: the paired frames are resampled
together in circular blocks (block length from the autocorrelation of the per-fix
differences: clock-model errors persist over many fixes, and resampling them as if
independent would make the interval too narrow), seeded, so a rerun gives the same
interval. A metric regresses when its change is worse than the tolerance *and* the
confidence interval excludes no change; noise alone moves the change inside the interval.
Logs without truth are gated on the fixes' residuals and the availability.
"""

from __future__ import annotations

import base64
import binascii
import enum
import io
import json
import logging
import math
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analyses.compare.run import CompareResult, LogResult, MethodRun, join_fixes, plain
from analyses.metrics.accuracy import cep_m, mean_m, median_m, pct_within, rmse_m
from workbench import __version__
from workbench.model.errors import WorkbenchError
from workbench.pipelines.config import as_dict

log = logging.getLogger(__name__)

FORMAT = "uwb-compare-baseline"
FORMAT_VERSION = 1
#: Per-frame columns kept in a baseline (besides the key), as float32.
STORED_FLOATS = ("err_m", "residual_rms_m", "x_m", "y_m", "z_m")


class BaselineError(WorkbenchError):
    """A baseline file that is missing, not JSON, of another format or version, or damaged."""


@dataclass(frozen=True)
class Tolerance:
    """How much worse a metric may get, and how the bootstrap decides.

    A length metric regresses beyond max(abs_m, rel x baseline value); a percentage
    beyond pct_points. ``confidence`` is the two-sided level of the interval.
    """

    abs_m: float = 0.005
    rel: float = 0.02
    pct_points: float = 1.0
    confidence: float = 0.95
    n_boot: int = 1000
    seed: int = 0
    #: Fewer frames in common than this (or than half the shorter run): compare unpaired.
    min_pairs: int = 20

    def __post_init__(self) -> None:
        if not (self.abs_m >= 0 and self.rel >= 0 and self.pct_points >= 0):
            raise BaselineError("tolerances must be >= 0")
        if not 0 < self.confidence < 1:
            raise BaselineError(f"confidence must be in (0, 1), got {self.confidence}")
        if self.n_boot < 100:
            raise BaselineError(f"the bootstrap needs at least 100 resamples, got {self.n_boot}")

    def threshold(self, unit: str, base_value: float) -> float:
        """Return the allowed change of a metric in ``unit`` ("m" or "%") from ``base_value``."""
        if unit == "%":
            return self.pct_points
        return max(self.abs_m, self.rel * abs(base_value)) if math.isfinite(base_value) else self.abs_m


@dataclass(frozen=True)
class Gate:
    """A gated metric: the per-frame column it reads, its statistic, and which way is better."""

    name: str
    column: str
    stat: Callable[[np.ndarray], float]
    higher_is_better: bool
    unit: str
    #: Over every frame (no fix = missing) rather than over the fixes both runs have.
    frames: bool = False


def _pct_true(ok: np.ndarray) -> float:
    return 100.0 * float(np.mean(ok)) if len(ok) else math.nan


TRUTH_GATES = (
    Gate("rmse_m", "err_m", rmse_m, False, "m"),
    Gate("mean_m", "err_m", mean_m, False, "m"),
    Gate("cep50_m", "err_m", median_m, False, "m"),
    Gate("cep95_m", "err_m", lambda e: cep_m(e, 95.0), False, "m"),
    Gate("within_10cm_pct", "err_m", lambda e: pct_within(e, 0.10), True, "%", frames=True),
    Gate("within_20cm_pct", "err_m", lambda e: pct_within(e, 0.20), True, "%", frames=True),
    Gate("availability_pct", "ok", _pct_true, True, "%", frames=True),
)
NO_TRUTH_GATES = (
    Gate("residual_median_m", "residual_rms_m", median_m, False, "m"),
    Gate("residual_mean_m", "residual_rms_m", mean_m, False, "m"),
    Gate("availability_pct", "ok", _pct_true, True, "%", frames=True),
)


@dataclass(frozen=True)
class BaselineEntry:
    """One log and run label of a baseline."""

    log: str
    label: str
    method: str
    variant: str
    config: dict[str, Any]
    log_sha256: str
    dims: int
    has_truth: bool
    metrics: dict[str, Any]
    fixes: pd.DataFrame


@dataclass(frozen=True)
class Baseline:
    """A loaded baseline file."""

    path: str
    workbench_version: str
    window_s: list[float] | None
    entries: tuple[BaselineEntry, ...]

    def find(self, log_name: str, label: str, method: str) -> BaselineEntry | None:
        """Return the entry of (log, label), else the log's only entry of ``method``, else None."""
        mine = [e for e in self.entries if e.log == log_name]
        exact = [e for e in mine if e.label == label]
        if exact:
            return exact[0]
        same_method = [e for e in mine if e.method == method]
        return same_method[0] if len(same_method) == 1 else None


def encode_fixes(fixes: pd.DataFrame) -> dict[str, Any]:
    """Return a run's per-frame table as JSON data: tags, and an npz blob in base64."""
    tags, codes = np.unique(fixes["tag"].astype(str).to_numpy(), return_inverse=True)
    arrays = {
        "t_ns_delta": np.diff(fixes["t_ns"].to_numpy(dtype=np.int64), prepend=np.int64(0)),
        "seq_delta": np.diff(fixes["seq"].to_numpy(dtype=np.int64), prepend=np.int64(0)),
        "tag_code": codes.astype(np.int32), "ok": fixes["ok"].to_numpy(dtype=bool),
        **{c: fixes[c].to_numpy(dtype=np.float32) for c in STORED_FLOATS},
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return {"n": len(fixes), "tags": [str(t) for t in tags],
            "npz_base64": base64.b64encode(buf.getvalue()).decode("ascii")}


def decode_fixes(data: dict[str, Any], where: str) -> pd.DataFrame:
    """Return the per-frame table of :func:`encode_fixes` data; raises BaselineError if damaged."""
    try:
        raw = np.load(io.BytesIO(base64.b64decode(data["npz_base64"], validate=True)),
                      allow_pickle=False)
        cols = {
            "t_ns": np.cumsum(raw["t_ns_delta"]), "tag": np.asarray(data["tags"])[raw["tag_code"]],
            "seq": np.cumsum(raw["seq_delta"]), "ok": raw["ok"],
            **{c: raw[c] for c in STORED_FLOATS},
        }
        n = int(data["n"])
    except (KeyError, IndexError, TypeError, ValueError, binascii.Error, zipfile.BadZipFile) as err:
        raise BaselineError(f"{where}: the stored fixes are damaged ({type(err).__name__}: {err})") \
            from err
    if any(len(v) != n for v in cols.values()):
        raise BaselineError(f"{where}: the stored fixes do not have n = {n} rows")
    return pd.DataFrame(cols)


def _entry_json(r: LogResult, m: MethodRun, config: dict[str, Any], metrics: dict[str, Any]
                ) -> dict[str, Any]:
    return {"log": r.name, "label": m.label, "method": m.method, "variant": m.source,
            "config": config, "log_sha256": r.sha256, "dims": r.dims, "has_truth": m.has_truth,
            "metrics": metrics, "fixes": encode_fixes(m.fixes)}


def baseline_json(result: CompareResult) -> dict[str, Any]:
    """Return the baseline of a corpus run as JSON data (entries in log, run order)."""
    configs = {r.label: as_dict(r.config) for r in result.runs}
    rows = {(row["log"], row["method"]): row for row in result.table.to_dict(orient="records")}
    entries = [_entry_json(r, m, configs.get(m.label, {}), rows[(r.name, m.label)])
               for r in result.results for m in r.runs]
    w = result.window
    return plain({"format": FORMAT, "format_version": FORMAT_VERSION,
                  "workbench_version": __version__,
                  "window_s": None if w is None else [w.start_s, w.end_s],
                  "failures": [asdict(f) for f in result.failures], "entries": entries})


def save_baseline(result: CompareResult, path: str | Path) -> Path:
    """Return ``path`` after writing the baseline of ``result`` there."""
    p = Path(path)
    if p.parent != Path(""):
        p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(baseline_json(result), indent=1, allow_nan=False), encoding="utf-8")
    return p


def _parse_entry(raw: dict[str, Any], where: str) -> BaselineEntry:
    try:
        return BaselineEntry(
            str(raw["log"]), str(raw["label"]), str(raw["method"]), str(raw.get("variant", "")),
            dict(raw.get("config", {})), str(raw.get("log_sha256", "")), int(raw["dims"]),
            bool(raw["has_truth"]), dict(raw["metrics"]), decode_fixes(raw["fixes"], where))
    except (KeyError, TypeError, ValueError) as err:
        raise BaselineError(f"{where}: missing or bad field {err}") from err


def load_baseline(path: str | Path) -> Baseline:
    """Return the baseline in the file at ``path``; raises BaselineError naming what is wrong."""
    p = Path(path)
    try:
        raw = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BaselineError(f"baseline {p} does not exist (write one with --save-baseline)") from None
    except (OSError, UnicodeDecodeError) as err:
        raise BaselineError(f"cannot read baseline {p}: {err}") from err
    except json.JSONDecodeError as err:
        raise BaselineError(f"baseline {p} is not JSON: {err}") from err
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise BaselineError(f"{p} is not a uwb-compare baseline (no format = {FORMAT!r})")
    if raw.get("format_version") != FORMAT_VERSION:
        raise BaselineError(f"{p}: baseline format version {raw.get('format_version')!r} is not "
                            f"supported (this version reads {FORMAT_VERSION})")
    entries = raw.get("entries")
    if not isinstance(entries, list):
        raise BaselineError(f"{p}: entries must be a list")
    return Baseline(str(p), str(raw.get("workbench_version", "")), raw.get("window_s"),
                    tuple(_parse_entry(e, f"{p} entry {i}") for i, e in enumerate(entries)))


class Verdict(enum.StrEnum):
    """The outcome of one gated metric."""

    SAME = "same"  # within tolerance, or not distinguishable from no change
    IMPROVED = "improved"
    REGRESSED = "regressed"
    FAILED = "failed"  # the run failed on a log the baseline has
    UNDECIDED = "undecided"  # too few values on one side to compute the metric


@dataclass(frozen=True)
class Check:
    """One gated metric of one log and run against its baseline entry."""

    log: str
    label: str
    baseline_label: str
    metric: str
    unit: str
    base: float
    new: float
    delta: float
    ci_low: float
    ci_high: float
    threshold: float
    n: int
    paired: bool
    verdict: Verdict
    note: str = ""

    def describe(self) -> str:
        """Return one line naming the log, run, metric, the change and its interval."""
        if self.verdict is Verdict.FAILED:
            return f"{self.log} {self.label}: the run failed ({self.note})"
        vs = "" if self.baseline_label == self.label else f" vs {self.baseline_label}"
        return (f"{self.log} {self.label}{vs} {self.metric}: {self.base:.4g} -> {self.new:.4g} "
                f"{self.unit} ({self.delta:+.4g}, CI {self.ci_low:+.4g}..{self.ci_high:+.4g}, "
                f"tolerance {self.threshold:.4g}, {self.n} {'paired' if self.paired else 'unpaired'})")


@dataclass(frozen=True)
class Comparison:
    """Every check of a run against a baseline, and notes on what could not be compared."""

    checks: tuple[Check, ...]
    notes: tuple[str, ...]
    baseline_version: str
    version: str

    @property
    def regressions(self) -> list[Check]:
        """Return the checks that fail the gate (regressed, or the run failed)."""
        return [c for c in self.checks if c.verdict in (Verdict.REGRESSED, Verdict.FAILED)]

    def table(self) -> pd.DataFrame:
        """Return the checks as a DataFrame (one row per log, run and metric)."""
        cols = [f for f in Check.__dataclass_fields__]
        return pd.DataFrame([{**asdict(c), "verdict": c.verdict.value} for c in self.checks],
                            columns=cols)


def block_length(diff: np.ndarray) -> int:
    """Return the bootstrap block length of a series (n,): twice its integrated autocorrelation time.

    At least n^(1/3) (the usual rate for a block bootstrap of a mean), at most n/4;
    non-finite values are left out. The autocorrelation is summed up to its first
    non-positive lag.
    """
    d = np.asarray(diff, dtype=float)
    d = d[np.isfinite(d)]
    n = len(d)
    x = d - d.mean() if n else d
    var = float(x @ x)
    if n < 8 or var <= 0:
        return 1
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec), 2 * n)[:n] / var
    negative = np.flatnonzero(acf[1:] <= 0)
    k0 = int(negative[0]) + 1 if negative.size else n
    tau = 1.0 + 2.0 * float(acf[1:k0].sum())
    return int(min(max(math.ceil(2.0 * tau), math.ceil(n ** (1 / 3))), max(1, n // 4)))


def _resample(n: int, block: int, rng: np.random.Generator) -> np.ndarray:
    """Return n indices of a circular block bootstrap of 0..n-1."""
    starts = rng.integers(0, n, -(-n // block))
    return ((starts[:, None] + np.arange(block)) % n).ravel()[:n]


def bootstrap_interval(
    base: np.ndarray, new: np.ndarray, stat: Callable[[np.ndarray], float], *, paired: bool,
    block: int, n_boot: int, confidence: float, rng: np.random.Generator,
) -> tuple[float, float, float]:
    """Return (stat(new) - stat(base), low, high): the change and its bootstrap interval.

    Paired: ``base`` and ``new`` (n,) are the same frames, resampled together; unpaired:
    each side is resampled on its own (each with block length ``block``).
    """
    delta = stat(new) - stat(base)
    if not math.isfinite(delta):
        return delta, math.nan, math.nan
    if paired and np.array_equal(base, new, equal_nan=True):
        return 0.0, 0.0, 0.0  # every resample of identical pairs changes nothing
    boots = np.empty(n_boot)
    for b in range(n_boot):
        if paired:
            i = _resample(len(base), block, rng)
            boots[b] = stat(new[i]) - stat(base[i])
        else:
            boots[b] = (stat(new[_resample(len(new), block, rng)])
                        - stat(base[_resample(len(base), block, rng)]))
    tail = 50.0 * (1.0 - confidence)
    low, high = np.nanpercentile(boots, [tail, 100.0 - tail])
    return delta, float(low), float(high)


def decide(delta: float, low: float, high: float, threshold: float, higher_is_better: bool
           ) -> Verdict:
    """Return the verdict: worse beyond ``threshold`` with the interval excluding 0 regresses."""
    if not (math.isfinite(delta) and math.isfinite(low) and math.isfinite(high)):
        return Verdict.UNDECIDED
    worse, lo, hi = (-delta, -high, -low) if higher_is_better else (delta, low, high)
    if worse > threshold and lo > 0:
        return Verdict.REGRESSED
    if worse < -threshold and hi < 0:
        return Verdict.IMPROVED
    return Verdict.SAME


@dataclass(frozen=True)
class _Pairs:
    """The frames of a baseline entry and a new run, matched (or not) by key."""

    joined: pd.DataFrame  # outer join, time-ordered per tag; missing side: ok False, NaN values
    paired: bool
    base: pd.DataFrame
    new: pd.DataFrame


def _pairs(base: pd.DataFrame, new: pd.DataFrame, min_pairs: int) -> _Pairs:
    new = new.assign(**{c: new[c].to_numpy(dtype=np.float32) for c in STORED_FLOATS})
    joined = join_fixes(base, new, how="outer")
    joined = joined.sort_values(["tag", "t_ns"], kind="stable").reset_index(drop=True)
    both = int((joined["ok_a"].notna() & joined["ok_b"].notna()).sum())
    for side in ("a", "b"):
        joined[f"ok_{side}"] = joined[f"ok_{side}"].astype("boolean").fillna(False).astype(bool)
    paired = both >= max(min_pairs, min(len(base), len(new)) / 2)
    return _Pairs(joined, paired, base, new)


def _values(p: _Pairs, gate: Gate) -> tuple[np.ndarray, np.ndarray]:
    """Return the (base, new) arrays a gate's statistic is computed on."""
    if p.paired:
        a = p.joined[f"{gate.column}_a"].to_numpy(dtype=float)
        b = p.joined[f"{gate.column}_b"].to_numpy(dtype=float)
        if not gate.frames:
            keep = np.isfinite(a) & np.isfinite(b)
            a, b = a[keep], b[keep]
        return a, b
    a = p.base[gate.column].to_numpy(dtype=float)
    b = p.new[gate.column].to_numpy(dtype=float)
    return (a, b) if gate.frames else (a[np.isfinite(a)], b[np.isfinite(b)])


def _check_gate(p: _Pairs, gate: Gate, index: int, where: tuple[str, str, str],
                tol: Tolerance) -> Check:
    a, b = _values(p, gate)
    if p.paired:
        block = block_length(b - a)
    else:
        block = max(block_length(a), block_length(b))
    seed = [tol.seed, zlib.crc32(where[0].encode()), zlib.crc32(where[1].encode()), index]
    rng = np.random.default_rng(seed)
    n = min(len(a), len(b))
    if n < 2:
        delta, low, high = math.nan, math.nan, math.nan
    else:
        delta, low, high = bootstrap_interval(a, b, gate.stat, paired=p.paired, block=block,
                                              n_boot=tol.n_boot, confidence=tol.confidence, rng=rng)
    base_value = gate.stat(a) if len(a) else math.nan
    threshold = tol.threshold(gate.unit, base_value)
    return Check(where[0], where[1], where[2], gate.name, gate.unit, base_value,
                 gate.stat(b) if len(b) else math.nan, delta, low, high, threshold, n, p.paired,
                 decide(delta, low, high, threshold, gate.higher_is_better))


def check_run(r: LogResult, m: MethodRun, entry: BaselineEntry, tol: Tolerance) -> list[Check]:
    """Return the checks of one new run against its baseline entry."""
    p = _pairs(entry.fixes, m.fixes, tol.min_pairs)
    gates = TRUTH_GATES if entry.has_truth and m.has_truth else NO_TRUTH_GATES
    where = (r.name, m.label, entry.label)
    return [_check_gate(p, g, i, where, tol) for i, g in enumerate(gates)]


def _failed(entry: BaselineEntry, label: str, error: str) -> Check:
    nan = math.nan
    return Check(entry.log, label, entry.label, "replay", "", nan, nan, nan, nan, nan, nan, 0,
                 False, Verdict.FAILED, error)


def _failure_checks(r: LogResult, baseline: Baseline) -> list[Check]:
    out = []
    for f in r.failures:
        if not f.label:
            out += [_failed(e, e.label, f.error) for e in baseline.entries if e.log == r.name]
            continue
        method = f.label.split(":", 1)[0]
        entry = baseline.find(r.name, f.label, method)
        if entry is not None:
            out.append(_failed(entry, f.label, f.error))
    return out


def _notes(result: CompareResult, baseline: Baseline, used: set[tuple[str, str]]) -> list[str]:
    notes = []
    ran = {r.name for r in result.results}
    notes += [f"{e.log} {e.label}: in the baseline but not run now" for e in baseline.entries
              if e.log not in ran]
    notes += [f"{e.log} {e.label}: in the baseline but no run now matches it"
              for e in baseline.entries if e.log in ran and (e.log, e.label) not in used]
    shas = {e.log: e.log_sha256 for e in baseline.entries}
    notes += [f"{r.name}: the log's content differs from the baseline's (sha256)"
              for r in result.results if r.sha256 and shas.get(r.name, r.sha256) != r.sha256]
    w = result.window
    window = None if w is None else [w.start_s, w.end_s]
    if plain(window) != baseline.window_s:
        notes.append(f"window {window} differs from the baseline's {baseline.window_s}")
    return notes


def compare_to_baseline(result: CompareResult, baseline: Baseline,
                        tol: Tolerance | None = None) -> Comparison:
    """Return the Comparison of a corpus run against a baseline (see the module docstring)."""
    tol = tol or Tolerance()
    checks: list[Check] = []
    notes: list[str] = []
    used: set[tuple[str, str]] = set()
    for r in result.results:
        for m in r.runs:
            entry = baseline.find(r.name, m.label, m.method)
            if entry is None:
                notes.append(f"{r.name} {m.label}: no baseline entry to compare with")
                continue
            used.add((entry.log, entry.label))
            checks += check_run(r, m, entry, tol)
        failed = _failure_checks(r, baseline)
        used |= {(c.log, c.baseline_label) for c in failed}
        checks += failed
    notes += _notes(result, baseline, used)
    log.info("%d checks against %s, %d fail the gate", len(checks), baseline.path,
             sum(c.verdict in (Verdict.REGRESSED, Verdict.FAILED) for c in checks))
    return Comparison(tuple(checks), tuple(notes), baseline.workbench_version, __version__)


COMPARISON_COLUMNS = (
    ("log", "log", "{}"), ("label", "method", "{}"), ("baseline_label", "vs", "{}"),
    ("metric", "metric", "{}"), ("base", "base", "{:.4g}"), ("new", "new", "{:.4g}"),
    ("delta", "change", "{:+.4g}"), ("ci_low", "CI low", "{:+.4g}"),
    ("ci_high", "CI high", "{:+.4g}"), ("threshold", "tolerance", "{:.4g}"),
    ("n", "n", "{:.0f}"), ("verdict", "verdict", "{}"),
)


def comparison_markdown(comparison: Comparison) -> str:
    """Return the comparison as a markdown section: the checks table and the notes."""
    from analyses.compare.run import markdown_table

    md = [f"## Against the baseline (workbench {comparison.baseline_version} -> "
          f"{comparison.version})", "", summary_line(comparison) + ".", "",
          markdown_table(comparison.table(), COMPARISON_COLUMNS), ""]
    return "\n".join(md + [f"* {n}" for n in comparison.notes]).rstrip("\n")


def write_comparison(comparison: Comparison, out_dir: str | Path) -> list[Path]:
    """Return the files written to ``out_dir``: comparison.csv, comparison.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "comparison.csv", out / "comparison.md"]
    comparison.table().to_csv(paths[0], index=False)
    paths[1].write_text(comparison_markdown(comparison) + "\n", encoding="utf-8")
    return paths


def summary_line(comparison: Comparison) -> str:
    """Return one line counting the checks by verdict."""
    counts = {v: sum(c.verdict is v for c in comparison.checks) for v in Verdict}
    parts = ", ".join(f"{n} {v.value}" for v, n in counts.items() if n)
    return f"{len(comparison.checks)} checks against the baseline: {parts or 'none'}"


__all__ = ["FORMAT", "FORMAT_VERSION", "NO_TRUTH_GATES", "TRUTH_GATES", "Baseline", "BaselineEntry",
           "BaselineError", "Check", "Comparison", "Gate", "Tolerance", "Verdict", "baseline_json",
           "block_length", "bootstrap_interval", "check_run", "compare_to_baseline",
           "comparison_markdown", "decide",
           "decode_fixes", "encode_fixes", "load_baseline", "save_baseline", "summary_line",
           "write_comparison"]
