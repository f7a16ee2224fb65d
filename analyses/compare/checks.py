"""The checks of a corpus run against a baseline, and their report.

:func:`compare_to_baseline` pairs each new run with its baseline entry frame by frame
(same ``tag, seq, t_ns`` key) and makes one :class:`Check` per gated metric with
:mod:`analyses.compare.decision`, seeded by the log and the run so that a rerun gives the
same interval. A gate must not pass on nothing: a baseline entry that no run matches is a
``missing`` check, a comparison in which nothing matches at all is refused
(:class:`NothingMatchedError`, see :func:`check_coverage`), and so is a log whose content
changed since the baseline was saved (:class:`ChangedLogError`) unless allowed.
:func:`comparison_markdown` and :func:`write_comparison` report the checks.
"""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from analyses.compare.baseline import STORED_FLOATS, Baseline, BaselineEntry
from analyses.compare.decision import (
    NO_TRUTH_GATES,
    TRUTH_GATES,
    Gate,
    Verdict,
    block_length,
    bootstrap_interval,
    decide,
)
from analyses.compare.run import CompareResult, LogResult, MethodRun, Run, join_fixes, plain
from analyses.compare.tolerance import BaselineError, Tolerance
from workbench import __version__

log = logging.getLogger(__name__)


class NothingMatchedError(BaselineError):
    """No log of the corpus is in the baseline, or no run matches any of its entries."""


class ChangedLogError(BaselineError):
    """A log's content (SHA-256) differs from the log the baseline was saved from."""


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
        if self.verdict is Verdict.MISSING:
            return f"{self.log} {self.baseline_label}: {self.note}"
        vs = "" if self.baseline_label == self.label else f" vs {self.baseline_label}"
        pairing = "paired" if self.paired else "unpaired"
        return (f"{self.log} {self.label}{vs} {self.metric}: {self.base:.4g} -> {self.new:.4g} "
                f"{self.unit} ({self.delta:+.4g}, CI {self.ci_low:+.4g}..{self.ci_high:+.4g}, "
                f"tolerance {self.threshold:.4g}, {self.n} {pairing})")


@dataclass(frozen=True)
class Comparison:
    """Every check of a run against a baseline, and notes on what could not be compared."""

    checks: tuple[Check, ...]
    notes: tuple[str, ...]
    baseline_version: str
    version: str
    #: Whether missing baseline entries are tolerated (they are still listed as checks).
    allow_missing: bool = False

    @property
    def regressions(self) -> list[Check]:
        """Return the checks that regressed or whose run failed."""
        return [c for c in self.checks if c.verdict in (Verdict.REGRESSED, Verdict.FAILED)]

    @property
    def missing(self) -> list[Check]:
        """Return the checks of baseline entries that no run matched."""
        return [c for c in self.checks if c.verdict is Verdict.MISSING]

    @property
    def failing(self) -> list[Check]:
        """Return the checks that fail the gate: regressions, and missing entries unless allowed."""
        return self.regressions + ([] if self.allow_missing else self.missing)

    def table(self) -> pd.DataFrame:
        """Return the checks as a DataFrame (one row per log, run and metric)."""
        cols = [f for f in Check.__dataclass_fields__]
        return pd.DataFrame([{**asdict(c), "verdict": c.verdict.value} for c in self.checks],
                            columns=cols)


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


def _without_values(entry: BaselineEntry, label: str, metric: str, verdict: Verdict,
                    note: str) -> Check:
    """Return a check that has no metric to compare: its run failed, or nothing ran."""
    nan = math.nan
    return Check(entry.log, label, entry.label, metric, "", nan, nan, nan, nan, nan, nan, 0,
                 False, verdict, note)


def _failure_checks(r: LogResult, runs: Sequence[Run], baseline: Baseline) -> list[Check]:
    """Return a ``failed`` check per baseline entry whose run failed (or whose log did not read)."""
    method_of = {run.label: run.method for run in runs}
    out = []
    for f in r.failures:
        labels = [f.label] if f.label else list(method_of)
        for label in labels:
            entry = baseline.find(r.name, label, method_of.get(label, ""))
            if entry is not None:
                out.append(_without_values(entry, label, "replay", Verdict.FAILED, f.error))
    return out


def _missing_checks(result: CompareResult, baseline: Baseline, used: set[tuple[str, str]]
                    ) -> list[Check]:
    """Return a ``missing`` check per baseline entry that no run of ``result`` matched."""
    ran = {r.name for r in result.results}
    return [_without_values(e, e.label, "entry", Verdict.MISSING,
                            "in the baseline, but no run of this comparison matches it"
                            if e.log in ran else
                            "in the baseline, but its log is not in this comparison")
            for e in baseline.entries if (e.log, e.label) not in used]


def _listed(names: Iterable[str], most: int = 4) -> str:
    """Return ``names`` (sorted, unique) as ``a, b, c and 2 more``, or ``none``."""
    unique = sorted(set(names))
    if len(unique) <= most:
        return ", ".join(unique) or "none"
    return f"{', '.join(unique[:most])} and {len(unique) - most} more"


def check_coverage(baseline: Baseline, log_names: Sequence[str], runs: Sequence[Run]) -> None:
    """Raise NothingMatchedError unless some run on some log has an entry in ``baseline``.

    Matching depends only on the log names and the runs' labels and methods, so this
    holds before any replay: a gate pointed at the wrong corpus or with renamed methods
    fails at once instead of passing on nothing.
    """
    if not {e.log for e in baseline.entries} & set(log_names):
        raise NothingMatchedError(
            f"no log of this comparison ({_listed(log_names)}) is in baseline {baseline.path}, "
            f"which holds {_listed(e.log for e in baseline.entries)}; give the logs it was "
            "saved from")
    if not any(baseline.find(name, r.label, r.method) for name in log_names for r in runs):
        raise NothingMatchedError(
            f"no run matches an entry of baseline {baseline.path}: it holds "
            f"{_listed(e.label for e in baseline.entries)}, this comparison runs "
            f"{_listed(r.label for r in runs)}; give the --method it was saved with")


def _changed_logs(result: CompareResult, baseline: Baseline, allowed: bool) -> list[str]:
    """Return the names of the logs whose SHA-256 differs from the baseline's.

    Raises ChangedLogError when there are any and they are not ``allowed``.
    """
    shas = {e.log: e.log_sha256 for e in baseline.entries if e.log_sha256}
    changed = [r.name for r in result.results
               if r.sha256 and r.name in shas and shas[r.name] != r.sha256]
    if changed and not allowed:
        raise ChangedLogError(
            f"{_listed(changed)}: not the same content (sha256) as when baseline "
            f"{baseline.path} was saved; gate the logs it was saved from, save a new "
            "baseline, or pass --allow-changed-logs")
    return changed


def _notes(result: CompareResult, baseline: Baseline, changed: Sequence[str]) -> list[str]:
    notes = [f"{name}: the log's content differs from the baseline's (sha256); compared anyway"
             for name in changed]
    w = result.window
    window = None if w is None else [w.start_s, w.end_s]
    if plain(window) != baseline.window_s:
        notes.append(f"window {window} differs from the baseline's {baseline.window_s}")
    return notes


def compare_to_baseline(result: CompareResult, baseline: Baseline,
                        tol: Tolerance | None = None, *, allow_missing: bool = False,
                        allow_changed_logs: bool = False) -> Comparison:
    """Return the Comparison of a corpus run against a baseline (see the module docstring).

    Raises NothingMatchedError when nothing of ``result`` is in the baseline, and
    ChangedLogError when a log changed since the baseline was saved, unless
    ``allow_changed_logs``. ``allow_missing`` keeps missing entries from failing the gate.
    """
    tol = tol or Tolerance()
    check_coverage(baseline, [r.name for r in result.results], result.runs)
    changed = _changed_logs(result, baseline, allow_changed_logs)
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
        failed = _failure_checks(r, result.runs, baseline)
        used |= {(c.log, c.baseline_label) for c in failed}
        checks += failed
    checks += _missing_checks(result, baseline, used)
    notes += _notes(result, baseline, changed)
    comparison = Comparison(tuple(checks), tuple(notes), baseline.workbench_version, __version__,
                            allow_missing)
    log.info("%d checks against %s, %d fail the gate", len(checks), baseline.path,
             len(comparison.failing))
    return comparison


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


__all__ = ["COMPARISON_COLUMNS", "ChangedLogError", "Check", "Comparison", "NothingMatchedError",
           "check_coverage", "check_run", "compare_to_baseline", "comparison_markdown",
           "summary_line", "write_comparison"]
