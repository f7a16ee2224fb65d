"""Pictures of a corpus run: error CDFs, error over time, floor-plan error maps, and index.md.

Figures are drawn on matplotlib ``Figure`` objects with the Agg canvas (no pyplot, no
display, safe in a worker thread). Per log: ``<log>-cdf.png`` (the CDF of the fixes'
errors per method), ``<log>-time.png`` (error against time since the log's first fix),
``<log>-map.png`` (one floor plan per method: each fix drawn where the tag truly was,
coloured by its error, anchors as triangles); plus ``pooled-cdf.png``. A log without
truth gets the same pictures of the fixes' residual RMS, and its map shows the tracks.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from analyses.compare.run import (
    POOLED,
    TABLE_COLUMNS,
    TRACK_COLUMNS,
    CompareResult,
    LogResult,
    MethodRun,
    markdown_table,
)
from analyses.metrics.accuracy import cep_m
from workbench import __version__

DPI = 100


def slug(name: str) -> str:
    """Return ``name`` made safe as a file name stem."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def _quantity(runs: Sequence[MethodRun]) -> tuple[str, str]:
    """Return (column, axis label): errors when the runs have truth, else residuals."""
    if any(r.has_truth for r in runs):
        return "err_m", "position error (m)"
    return "residual_rms_m", "residual RMS (m)"


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def cdf_figure(curves: dict[str, np.ndarray], xlabel: str, title: str) -> Figure:
    """Return a figure of the empirical CDF of each array (metres; NaN left out) by label."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    for label, values in curves.items():
        v = np.sort(values[np.isfinite(values)])
        if v.size:
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post",
                    label=f"{label} (n={v.size}, 50% {cep_m(v, 50):.3f} m)")
    ax.set(xlabel=xlabel, ylabel="fraction of fixes", title=title, ylim=(0, 1.02))
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    return fig


def time_figure(runs: Sequence[MethodRun], title: str) -> Figure:
    """Return a figure of each run's error (or residual) against time since the first frame."""
    column, ylabel = _quantity(runs)
    t0 = min((int(r.fixes["t_ns"].min()) for r in runs if len(r.fixes)), default=0)
    fig = Figure(figsize=(9, 4))
    ax = fig.add_subplot()
    for r in runs:
        t_s = (r.fixes["t_ns"].to_numpy() - t0) * 1e-9
        ax.plot(t_s, r.fixes[column].to_numpy(), ".", ms=2, alpha=0.6, label=r.label)
    ax.set(xlabel="time since the first frame (s)", ylabel=ylabel, title=title)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", markerscale=4)
    fig.tight_layout()
    return fig


def _anchors(ax: Axes, result: LogResult) -> None:
    for name, x, y in result.anchors:
        ax.plot([x], [y], "k^", ms=8)
        ax.annotate(name, (x, y), xytext=(4, 4), textcoords="offset points", fontsize=8)


def map_figure(result: LogResult) -> Figure:
    """Return the floor plan: per run, fixes at the true position coloured by error (or tracks)."""
    runs = [r for r in result.runs if r.fixes["ok"].any()]
    truth = any(r.has_truth for r in runs)
    cols = 1 if not truth else min(3, max(1, len(runs)))
    rows = 1 if not truth else math.ceil(max(1, len(runs)) / cols)
    fig = Figure(figsize=(4.5 * cols + 1, 4.2 * rows))
    errs = np.concatenate([r.fixes["err_m"].to_numpy() for r in runs]) if runs else np.empty(0)
    vmax = cep_m(errs, 95.0) if np.isfinite(errs).any() else 1.0
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for i, ax in enumerate(axes):
        if truth and i >= len(runs):
            ax.set_axis_off()
            continue
        shown = runs if not truth else [runs[i]]
        for r in shown:
            f = r.fixes[r.fixes["ok"]]
            if truth:
                sc = ax.scatter(f["truth_x_m"], f["truth_y_m"], c=f["err_m"], s=6, cmap="viridis",
                                vmin=0, vmax=vmax)
                fig.colorbar(sc, ax=ax, label="error (m)")
            else:
                ax.plot(f["x_m"], f["y_m"], ".", ms=2, label=r.label)
        _anchors(ax, result)
        ax.set(xlabel="x (m)", ylabel="y (m)", aspect="equal",
               title=shown[0].label if truth and shown else result.name)
        if not truth and runs:
            ax.legend(fontsize="small", markerscale=4)
    fig.suptitle(f"{result.name}: {'error at the true position' if truth else 'tracks'}")
    fig.tight_layout()
    return fig


def _log_figures(r: LogResult, out: Path) -> list[Path]:
    if not r.runs:
        return []
    column, label = _quantity(r.runs)
    stem = slug(Path(r.name).stem)
    curves = {m.label: m.fixes[column].to_numpy() for m in r.runs}
    return [_save(cdf_figure(curves, label, r.name), out / f"{stem}-cdf.png"),
            _save(time_figure(r.runs, r.name), out / f"{stem}-time.png"),
            _save(map_figure(r), out / f"{stem}-map.png")]


def _pooled_figure(result: CompareResult, out: Path) -> Path | None:
    curves: dict[str, np.ndarray] = {}
    for run in result.runs:
        mine = [m for r in result.results for m in r.runs if m.label == run.label and m.has_truth]
        if mine:
            curves[run.label] = np.concatenate([m.fixes["err_m"].to_numpy() for m in mine])
    if not curves:
        return None
    return _save(cdf_figure(curves, "position error (m)", "all logs with truth"),
                 out / "pooled-cdf.png")


def write_report(result: CompareResult, out_dir: str | Path,
                 comparison_md: str | None = None) -> Path:
    """Return the path of ``index.md`` after writing it and every PNG into ``out_dir``.

    ``comparison_md``: a markdown section (the baseline comparison) to include.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = result.table
    md = [f"# uwb-compare report (workbench {__version__})", "",
          f"Runs: {', '.join(r.label for r in result.runs)}.", "", "## All logs", "",
          markdown_table(table[table["log"] == POOLED], TABLE_COLUMNS), ""]
    pooled = _pooled_figure(result, out)
    if pooled is not None:
        md += [f"![error CDF, all logs]({pooled.name})", ""]
    if comparison_md:
        md += [comparison_md, ""]
    for r in result.results:
        md += [f"## {r.name}", ""]
        if r.runs:
            md += [markdown_table(table[table["log"] == r.name], TABLE_COLUMNS), ""]
            tracks = result.tracks[result.tracks["log"] == r.name]
            if not tracks.empty and not any(m.has_truth for m in r.runs):
                md += [markdown_table(tracks, TRACK_COLUMNS), ""]
            md += [f"![{p.stem}]({p.name})" for p in _log_figures(r, out)] + [""]
        md += [f"* skipped {f.label or 'log'}: {f.error}" for f in r.failures]
        md += [""] if r.failures else []
    index = out / "index.md"
    index.write_text("\n".join(md).rstrip("\n") + "\n", encoding="utf-8")
    return index


__all__ = ["cdf_figure", "map_figure", "slug", "time_figure", "write_report"]
