"""Baseline files: what a corpus run stored to be gated against, and their load and save.

A baseline file (JSON) holds, per log and run label: the method, variant file, its full
configuration, the package version, the log's SHA-256, the metrics row, and every frame's
fix compactly (``tag, seq, t_ns`` key, ok, error, residual and position; float32,
zip-deflated, base64). :func:`save_baseline` writes one, :func:`load_baseline` reads one
and refuses a file that is missing, of another format or version, or damaged.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analyses.compare.run import CompareResult, LogResult, MethodRun, plain
from analyses.compare.tolerance import BaselineError
from workbench import __version__
from workbench.pipelines.config import as_dict

FORMAT = "uwb-compare-baseline"
FORMAT_VERSION = 1
#: Per-frame columns kept in a baseline (besides the key), as float32.
STORED_FLOATS = ("err_m", "residual_rms_m", "x_m", "y_m", "z_m")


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
    np.savez_compressed(buf, allow_pickle=False, **arrays)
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
        why = f"{type(err).__name__}: {err}"
        raise BaselineError(f"{where}: the stored fixes are damaged ({why})") from err
    if any(len(v) != n for v in cols.values()):
        raise BaselineError(f"{where}: the stored fixes do not have n = {n} rows")
    return pd.DataFrame(cols)


def _entry_json(r: LogResult, m: MethodRun, config: dict[str, Any], metrics: dict[Any, Any]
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
        raise BaselineError(f"baseline {p} does not exist (write one with --save-baseline)") \
            from None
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


__all__ = ["FORMAT", "FORMAT_VERSION", "STORED_FLOATS", "Baseline", "BaselineEntry",
           "BaselineError", "baseline_json", "decode_fixes", "encode_fixes", "load_baseline",
           "save_baseline"]
