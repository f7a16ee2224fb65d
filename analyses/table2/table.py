"""The paper's Table II, reproduced: % of fixes within 20 cm and 10 cm per method and SYNC interval.

Each method runs over the paper-room samples (data_samples/paper-tdoa-{100,300,500}ms.mcap:
three anchors, a static tag at (0, 2), each RANGE 99/299/499 ms after the last SYNC).
Beside the paper's numbers each row has two bounds for that geometry:

* ``crb_m``: the Cramer-Rao bound with perfectly known clocks, only the RANGE timestamps'
  noise (RADIO.md; sigma = timestamp noise x c per arrival, R = sigma^2 (I + 1 1^T));
* ``causal_bound_m``: the same bound with each anchor's arrival variance increased by the
  steady-state prediction variance of the optimal causal clock estimator (the Kalman filter
  of RADIO.md's oscillator model, per anchor: its own oscillator and its SYNC RX stamps; the
  sync node's wander is common to all anchors and cancels in every difference);
* ``offline_bound_m``: the same with the steady-state variance of the two-sided
  (Rauch-Tung-Striebel) smoother instead, every SYNC before and after the RANGE known: the
  bound of ``tdoa-rts`` (analyses/table2/bounds.py).

Percentages follow analyses.metrics.accuracy: over all RANGE frames, a frame without a fix counts
as outside (the paper's "points out of 1000"); the ``*_of_fixes`` columns are over solved
fixes only.

    uwb-table2 [--samples data_samples] [--methods tdoa,tdoa-kf,...] [--fast]
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.linalg import solve_discrete_are

from analyses.metrics.accuracy import summarize
from analyses.table2.bounds import clock_variances_ticks2
from workbench.clocks.base import ClockParams, process_noise_ticks
from workbench.model.constants import TICK_M, TICK_S
from workbench.model.errors import WorkbenchError
from workbench.pipelines.config import SolverKind
from workbench.pipelines.registry import configure, get_method
from workbench.replay.run import replay
from workbench.solvers.crb import crb_tdoa

#: Sync interval (ms) -> sample file.
SAMPLES = {100: "paper-tdoa-100ms.mcap", 300: "paper-tdoa-300ms.mcap", 500: "paper-tdoa-500ms.mcap"}
#: The paper's Table II: (row, sync ms) -> (% within 20 cm, % within 10 cm).
PAPER = {
    ("No filter", 100): (91.8, 58.1),
    ("No filter", 300): (84.8, 47.6),
    ("No filter", 500): (60.0, 30.0),
    ("With filter", 100): (91.8, 58.2),
    ("With filter", 300): (90.5, 57.0),
    ("With filter", 500): (65.0, 30.0),
}
#: The paper's row each method reproduces.
PAPER_ROW = {"tdoa": "No filter", "tdoa-kf": "With filter", "tdoa-kf-trf": "With filter"}
DEFAULT_METHODS = ("tdoa", "tdoa-kf", "tdoa-lps", "tdoa-chan", "tdoa-rts")


class Table2Error(WorkbenchError):
    """A sample is missing or does not describe the paper's experiment."""


@dataclass(frozen=True)
class Experiment:
    """What a sample's scenario configured: SYNC interval, RANGE delay, timestamp noise."""

    sync_ms: float
    range_delay_ms: float
    timestamp_noise_ps: float


@dataclass(frozen=True)
class Row:
    """One row of the table (percentages in %, lengths in metres)."""

    method: str
    sync_ms: int
    frames: int
    fixes: int
    within_20cm: float
    within_10cm: float
    within_20cm_of_fixes: float
    within_10cm_of_fixes: float
    rmse_m: float
    crb_m: float
    causal_bound_m: float
    offline_bound_m: float
    paper_row: str
    paper_20cm: float
    paper_10cm: float

    @property
    def rmse_over_crb(self) -> float:
        """Return RMSE / CRB (perfect clocks)."""
        return self.rmse_m / self.crb_m

    @property
    def rmse_over_causal(self) -> float:
        """Return RMSE / the causal-clock bound."""
        return self.rmse_m / self.causal_bound_m

    @property
    def rmse_over_offline(self) -> float:
        """Return RMSE / the offline (smoothed) clock bound."""
        return self.rmse_m / self.offline_bound_m


def experiment_of(scenario_toml: str | None, source: str) -> Experiment:
    """Return the experiment a sample's scenario describes; raises Table2Error if it is not one."""
    if scenario_toml is None:
        raise Table2Error(f"{source}: the log carries no scenario; it is not a simulator sample")
    try:
        raw = tomllib.loads(scenario_toml)
        proto, radio = raw.get("protocol", {}), raw.get("radio", {})
        if proto.get("kind") != "tdoa-periodic":
            kind = proto.get("kind")
            raise Table2Error(f"{source}: protocol {kind!r} is not periodic TDoA")
        return Experiment(
            float(proto["sync_interval_ms"]),
            float(proto["range_delay_ms"]),
            float(radio.get("timestamp_noise_ps", ClockParams().sigma_ts_ps)),
        )
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, AttributeError) as err:
        msg = f"{source}: the scenario does not describe the experiment: {err}"
        raise Table2Error(msg) from err


def causal_sigma_m(exp: Experiment, params: ClockParams) -> float:
    """Return the 1-sigma of one anchor's arrival, metres, under the optimal causal clock.

    Steady state of the per-anchor Kalman filter (own oscillator, one RX stamp per SYNC;
    the discrete algebraic Riccati equation), predicted from the last SYNC to the RANGE,
    plus the RANGE's own RX stamp.
    """
    one = ClockParams(
        sigma_ts_ps=exp.timestamp_noise_ps,
        h0=params.h0,
        hm2=params.hm2,
        clock_pair_factor=1.0,
        sync_var_factor=1.0,
    )
    r, dt = one.sync_var_ticks2, exp.sync_ms * 1e-3 / TICK_S
    f = np.array([[1.0, dt], [0.0, 1.0]])
    prior = solve_discrete_are(
        f.T, np.array([[1.0], [0.0]]), process_noise_ticks(np.array(dt), one), np.array([[r]])
    )
    gain = prior[:, 0] / (prior[0, 0] + r)
    post = prior - np.outer(gain, prior[0])
    lead = exp.range_delay_ms * 1e-3 / TICK_S
    fl = np.array([[1.0, lead], [0.0, 1.0]])
    pred = fl @ post @ fl.T + process_noise_ticks(np.array(lead), one)
    return math.sqrt(pred[0, 0] + one.rx_var_ticks2) * TICK_M


def offline_sigma_m(exp: Experiment, params: ClockParams) -> float:
    """Return the 1-sigma of one anchor's arrival, metres, under the optimal offline clock.

    The steady-state smoother variance at the RANGE (own oscillator, one RX stamp per SYNC,
    SYNCs on both sides), plus the RANGE's own RX stamp.
    """
    _, smoothed = clock_variances_ticks2(
        exp.sync_ms * 1e-3, exp.range_delay_ms * 1e-3, params.h0, params.hm2, exp.timestamp_noise_ps
    )
    rx = (exp.timestamp_noise_ps * 1e-12 / TICK_S) ** 2
    return math.sqrt(smoothed + rx) * TICK_M


def _truth_point(truth: pd.DataFrame) -> np.ndarray:
    """Return the static tag's mean position (3,)."""
    return truth[["x_m", "y_m", "z_m"]].to_numpy(dtype=float).mean(axis=0)


def evaluate(
    path: Path,
    methods: Sequence[str],
    fast: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[Row]:
    """Return one Row per method for the sample at ``path``."""
    from workbench.logformat.reader import read_log

    lg = read_log(path, tables={"rx", "tx", "boot", "truth"})
    if lg.survey is None or not len(lg.truth):
        raise Table2Error(f"{path}: a Table II sample needs a survey and truth")
    exp = experiment_of(lg.scenario_toml, str(path))
    anchors = lg.survey.positions(lg.survey.anchors)
    p = _truth_point(lg.truth)
    dims = lg.survey.dimensions
    crb = float(crb_tdoa(anchors, p, exp.timestamp_noise_ps * 1e-12 / TICK_S * TICK_M, dims))
    causal = float(crb_tdoa(anchors, p, causal_sigma_m(exp, ClockParams()), dims))
    offline = float(crb_tdoa(anchors, p, offline_sigma_m(exp, ClockParams()), dims))
    rows = []
    for name in methods:
        if progress is not None:
            progress(f"{path.name}: {name}")
        method = get_method(name)
        trf = method.config.solver.kind is SolverKind.TRF
        config = configure(method, {"solver": {"kind": "gn"}} if fast and trf else None)
        est = replay(lg, method, config=config).estimates
        ok = (est["status"] == "ok").to_numpy()
        err = np.where(ok, est["err_m"].to_numpy(), np.nan)
        s, s_fix = summarize(err), summarize(err[ok])
        label = PAPER_ROW.get(name, "")
        paper = PAPER.get((label, int(exp.sync_ms)), (float("nan"), float("nan")))
        rows.append(
            Row(
                name,
                int(exp.sync_ms),
                len(est),
                int(ok.sum()),
                s.pct_within_20cm,
                s.pct_within_10cm,
                s_fix.pct_within_20cm,
                s_fix.pct_within_10cm,
                s.rmse_m,
                crb,
                causal,
                offline,
                label,
                *paper,
            )
        )
    return rows


def table2(
    samples: str | Path = "data_samples",
    methods: Sequence[str] = DEFAULT_METHODS,
    fast: bool = False,
    progress: Callable[[str], None] | None = None,
) -> pd.DataFrame:
    """Return Table II: one row per method per SYNC interval (columns of :class:`Row` + ratios)."""
    rows: list[Row] = []
    for _, name in sorted(SAMPLES.items()):
        path = Path(samples) / name
        if not path.exists():
            raise Table2Error(f"sample {path} does not exist (make samples writes it)")
        rows += evaluate(path, methods, fast, progress)
    df = pd.DataFrame([asdict(r) for r in rows])
    df["rmse_over_crb"] = [r.rmse_over_crb for r in rows]
    df["rmse_over_causal"] = [r.rmse_over_causal for r in rows]
    df["rmse_over_offline"] = [r.rmse_over_offline for r in rows]
    order = df["method"].map({m: i for i, m in enumerate(methods)})
    return df.iloc[np.lexsort((df["sync_ms"].to_numpy(), order.to_numpy()))].reset_index(drop=True)


def format_table(df: pd.DataFrame) -> str:
    """Return the table as text, the paper's numbers beside each row it reproduces."""
    head = (
        f"{'method':<11} {'sync':>6} {'<=20cm':>7} {'<=10cm':>7} {'(of fixes)':>13}  "
        f"{'paper':>11}  {'RMSE m':>7} {'CRB m':>6} {'RMSE/CRB':>8} {'causal m':>8} "
        f"{'RMSE/causal':>11} {'offline m':>9} {'RMSE/offl':>9}"
    )
    lines = [head, "-" * len(head)]
    for r in df.itertuples():
        paper = f"{r.paper_20cm:5.1f}/{r.paper_10cm:<5.1f}" if r.paper_row else f"{'':11}"
        lines.append(
            f"{r.method:<11} {r.sync_ms:>4}ms {r.within_20cm:7.1f} {r.within_10cm:7.1f} "
            f"{r.within_20cm_of_fixes:6.1f}/{r.within_10cm_of_fixes:<6.1f}  {paper}  "
            f"{r.rmse_m:7.3f} {r.crb_m:6.3f} {r.rmse_over_crb:8.2f} {r.causal_bound_m:8.3f} "
            f"{r.rmse_over_causal:11.2f} {r.offline_bound_m:9.3f} {r.rmse_over_offline:9.2f}"
        )
    return "\n".join(lines)
