"""Rerun sink: what goes into the .rrd is read back and checked against the tables it came from."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from tests.support.paths import SAMPLES
from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode
from workbench.viewer import blueprint as bp
from workbench.viewer.entities import unwrap_seq, update_rate_hz
from workbench.viewer.geometry import (
    CHI2_95_2DOF,
    ellipse_axes,
    hyperbola_branches,
    hyperbola_step,
    range_circles,
)
from workbench.viewer.options import add_rerun_arguments, default_rrd_path, run_sinks
from workbench.viewer.sink import (
    RerunSinkError,
    log_replay,
    recording_id_for,
    rerun_binary,
)
from workbench.viewer.trace import MethodTrace, sync_map

T0_NS = 1_735_732_800_000_000_000
ANCHORS = {"A1": (0.0, 0.0), "A2": (6.0, 0.0), "A3": (6.0, 5.0), "A4": (0.0, 5.0)}
#: 3-D anchor heights; they average 1.2 m.
HEIGHTS = {"A1": 0.0, "A2": 2.5, "A3": 0.3, "A4": 2.0}
#: Positions travel as float32: |x| < 8 m has a spacing below 2**-21 m, so 1e-6 m bounds it.
F32_ATOL_M = 1e-6
#: A range difference of two float32 points is off by at most 2 x 1e-6 m (the triangle inequality).
F32_DDIFF_ATOL_M = 1e-5
M = "tdoa-kf"


def _survey(dimensions: int = 2) -> Survey:
    z = HEIGHTS if dimensions == 3 else dict.fromkeys(ANCHORS, 0.0)
    nodes = [SurveyNode(a, Role.ANCHOR, (x, y, z[a])) for a, (x, y) in ANCHORS.items()]
    sync = SurveyNode("S0", Role.SYNC, (3.0, 0.0, 0.0))
    return Survey("test-room", "room", dimensions, (*nodes, sync))


@dataclass(frozen=True)
class FakeResult:
    """Shaped like workbench.replay.run.ReplayResult (the attributes the sink reads)."""

    method: str
    survey: Survey
    estimates: pd.DataFrame
    clock_traces: pd.DataFrame
    measurements: pd.DataFrame


@dataclass(frozen=True)
class FakeLog:
    """Shaped like workbench.logformat.Log (survey, status and timed tables)."""

    survey: Survey | None
    status: pd.DataFrame
    truth: pd.DataFrame


def _covariances(rng: np.random.Generator, n: int) -> np.ndarray:
    """Return (n, 3) cov_xx, cov_xy, cov_yy of randomly rotated ellipses, axis ratio up to 10."""
    th = rng.uniform(-np.pi, np.pi, n)
    l1, l2 = rng.uniform(0.002, 0.01, n), rng.uniform(1e-4, 0.002, n)
    c, s = np.cos(th), np.sin(th)
    return np.column_stack([l1 * c * c + l2 * s * s, (l1 - l2) * c * s, l1 * s * s + l2 * c * c])


def _estimates(rng: np.random.Generator, method: str, n: int,
               tags: tuple[str, ...]) -> pd.DataFrame:
    """Return fixes of tags circling the room at 10 Hz: 5 cm noise, ~8 % rejected."""
    parts = []
    for k, tag in enumerate(tags):
        i = np.arange(n)
        ang = 2 * np.pi * i / 100 + k
        truth = np.column_stack([3.0 + 2.0 * np.cos(ang), 2.5 + 1.5 * np.sin(ang)])
        xy = truth + rng.normal(0.0, 0.05, truth.shape)
        status = np.where(rng.random(n) < 0.08, "residual_gate", "ok")
        status[0] = "clock_not_ready"
        xy[status != "ok"] = np.nan
        cov = np.where((status == "ok")[:, None], _covariances(rng, n), np.nan)
        parts.append(pd.DataFrame({
            "t_ns": T0_NS + i * 100_000_000 + k * 7_000_000, "tag": tag, "seq": (i + 250) % 256,
            "method": method, "x_m": xy[:, 0], "y_m": xy[:, 1], "z_m": np.nan,
            "cov_xx_m2": cov[:, 0], "cov_xy_m2": cov[:, 1], "cov_yy_m2": cov[:, 2],
            "n_anchors": 4, "residual_rms_m": np.abs(rng.normal(0, 0.02, n)), "status": status,
            "truth_x_m": truth[:, 0], "truth_y_m": truth[:, 1], "truth_z_m": np.nan,
            "err_m": np.hypot(*(xy - truth).T)}))
    est = pd.concat(parts, ignore_index=True).sort_values("t_ns", kind="stable")
    est = est.reset_index(drop=True)
    return est.astype({"tag": "category", "status": "category", "method": "category"})


def _measurements(est: pd.DataFrame, survey: Survey) -> pd.DataFrame:
    """Return exact |p - b| - |p - a| at the truth, A1 against each other anchor; A4 gated."""
    truth = est[["truth_x_m", "truth_y_m", "truth_z_m"]].to_numpy()
    truth[:, 2] = np.nan_to_num(truth[:, 2])
    pos = {n.id: np.array(n.position_m) for n in survey.nodes}
    rows = [pd.DataFrame({"fix": np.arange(len(est)), "anchor_a": "A1", "anchor_b": b,
                          "ddiff_m": np.linalg.norm(truth - pos[b], axis=1)
                          - np.linalg.norm(truth - pos["A1"], axis=1),
                          "gated": b == "A4"})
            for b in ("A2", "A3", "A4")]
    meas = pd.concat(rows, ignore_index=True).sort_values("fix", kind="stable")
    return meas.reset_index(drop=True)


def _clock(rng: np.random.Generator, n_sync: int) -> pd.DataFrame:
    """Return a 10 Hz clock trace per anchor: random-walk skew, residuals, 1-sigma bands.

    The SYNCs start 50 ms before T0, at sync time 3.25 s.
    """
    t = T0_NS - 50_000_000 + np.arange(n_sync) * 100_000_000
    return pd.concat([pd.DataFrame({
        "t_ns": t, "anchor": a, "t_sync_s": np.arange(n_sync) * 0.1 + 3.25,
        "skew_ppm": 4.0 * j - 6.0 + np.cumsum(rng.normal(0, 0.01, n_sync)),
        "offset_resid_ns": rng.normal(0, 0.2, n_sync), "innovation_ns": rng.normal(0, 0.3, n_sync),
        "sigma_offset_ns": np.full(n_sync, 0.2), "sigma_skew_ppm": np.full(n_sync, 0.02)})
        for j, a in enumerate(ANCHORS)], ignore_index=True)


def _status(n_rows: int) -> pd.DataFrame:
    """Return cumulative gateway counters once a second for two gateways."""
    t = T0_NS + np.arange(n_rows) * 1_000_000_000
    k = np.repeat(np.arange(n_rows), 2)
    return pd.DataFrame({"t_ns": np.repeat(t, 2), "gateway": np.tile(["A1", "S0"], n_rows),
                         "connected": True, "bad_crc": k, "bad_syntax": 1, "lseq_gaps": 0,
                         "lines_lost": k // 3, "reboots": 0, "reconnects": 0})


def make_replay(method: str = M, n: int = 150, seed: int = 7, dimensions: int = 2,
                tags: tuple[str, ...] = ("T1", "T2")) -> tuple[FakeResult, FakeLog]:
    """Return a seeded ReplayResult-shaped replay and its log."""
    rng = np.random.default_rng(seed)
    est = _estimates(rng, method, n, tags)
    survey = _survey(dimensions)
    if dimensions == 3:
        est = est.assign(z_m=np.where(est["status"] == "ok", 1.2, np.nan), truth_z_m=1.2)
    truth = est[["t_ns", "tag"]].assign(x_m=0.0, y_m=0.0, z_m=0.0)
    return (FakeResult(method, survey, est, _clock(rng, n + 5), _measurements(est, survey)),
            FakeLog(survey, _status(n // 10), truth))


# ----------------------------------------------------------------------------- reading back

Recording = dict[str, list[pa.RecordBatch]]


def _recording(path: Path) -> Recording:
    """Return the record batches of the recording store, by entity path."""
    out: Recording = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file saved by a server has no footer
        for chunk in RrdReader(path).stream():
            out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _temporal(rec: Recording, entity: str, column: str) -> tuple[np.ndarray, list[Any]]:
    """Return (log time ns, values) of a component's temporal rows, in time order."""
    t: list[int] = []
    v: list[Any] = []
    for rb in rec[entity]:
        if column in rb.schema.names and "log_time" in rb.schema.names:
            t += rb.column("log_time").cast(pa.int64()).to_pylist()
            v += rb.column(column).to_pylist()
    order = np.argsort(t, kind="stable")
    return np.asarray(t, dtype=np.int64)[order], [v[i] for i in order]


def _timeline(rec: Recording, entity: str, column: str, timeline: str) -> np.ndarray:
    """Return the values of ``timeline`` of a component's rows, in log-time order."""
    t: list[int] = []
    v: list[int] = []
    for rb in rec[entity]:
        if column in rb.schema.names:
            t += rb.column("log_time").cast(pa.int64()).to_pylist()
            v += rb.column(timeline).cast(pa.int64()).to_pylist()
    return np.asarray(v)[np.argsort(t, kind="stable")]


def _fix_rows(rec: Recording, method: str, tags: tuple[str, ...] = ("T1", "T2")) -> int:
    """Return how many fix rows the recording holds for ``method``."""
    return sum(len(_temporal(rec, bp.plan_path(method, t, "fix"), "Points2D:positions")[0])
               for t in tags if bp.plan_path(method, t, "fix") in rec)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[FakeResult, Any, Recording]:
    """Return (replay, report, recording read back) of one .rrd written from make_replay()."""
    result, lg = make_replay()
    path = tmp_path_factory.mktemp("rrd") / "one.rrd"
    report = log_replay(result, lg, rrd_path=path)
    return result, report, _recording(path)


# ----------------------------------------------------------------------------- the recording


def test_rrd_has_the_survey_fixes_series_and_gateway_entities(written: Any) -> None:
    result, report, rec = written
    expected = [f"{bp.SURVEY}/anchors", f"{bp.SURVEY}/sync", f"{bp.SURVEY}/bounds",
                bp.plan_root(M)]
    for tag in ("T1", "T2"):
        expected += [bp.plan_path(M, tag, w) for w in
                     ("fix", "track", "ellipse", "hyperbolae", "truth", "error")]
        expected += [bp.series_path(M, tag, w) for w in
                     ("err_m", "residual_rms_m", "n_anchors", "update_rate_hz")]
        expected.append(bp.rejections_path(M, tag))
    expected += [bp.clock_path(M, a, w) for a in ANCHORS
                 for w in ("skew_ppm", "offset_resid_ns", "innovation_ns")]
    expected += [bp.gateway_path(g, w) for g in ("A1", "S0") for w in ("bad_lines", "lines_lost")]
    assert [p for p in expected if p not in rec] == []
    assert report.fixes_logged == {M: len(result.estimates)}
    assert report.recording_id == recording_id_for(make_replay()[1], (M,), result.survey)


def test_every_fix_is_logged_once_with_the_tables_position(written: Any) -> None:
    result, _, rec = written
    est = result.estimates
    for tag in ("T1", "T2"):
        rows = est[est["tag"] == tag]
        t_ns, pos = _temporal(rec, bp.plan_path(M, tag, "fix"), "Points2D:positions")
        np.testing.assert_array_equal(t_ns, rows["t_ns"].to_numpy())
        ok = (rows["status"] == "ok").to_numpy()
        got = np.array([p[0] for p, good in zip(pos, ok) if good])
        np.testing.assert_allclose(got, rows.loc[ok, ["x_m", "y_m"]], rtol=0, atol=F32_ATOL_M)
    assert _fix_rows(rec, M) == len(est)


def test_rejected_fix_is_red_at_the_last_accepted_position_with_its_reason(written: Any) -> None:
    result, _, rec = written
    rows = result.estimates[result.estimates["tag"] == "T1"].reset_index(drop=True)
    path = bp.plan_path(M, "T1", "fix")
    _, labels = _temporal(rec, path, "Points2D:labels")
    _, pos = _temporal(rec, path, "Points2D:positions")
    _, colors = _temporal(rec, path, "Points2D:colors")
    assert pos[0] == [] and labels[0] == []  # rejected before any accepted fix: nothing to mark
    bad = [i for i in range(1, len(rows)) if rows.at[i, "status"] != "ok"]
    assert bad
    for i in bad:
        last_ok = max(j for j in range(i) if rows.at[j, "status"] == "ok")
        assert labels[i] == [f"T1 rejected: {rows.at[i, 'status']}"]
        assert colors[i] == [bp.rgba(bp.REJECTED_RGB)]
        np.testing.assert_allclose(pos[i][0], rows.loc[last_ok, ["x_m", "y_m"]], atol=F32_ATOL_M)
    _, text = _temporal(rec, bp.rejections_path(M, "T1"), "TextLog:text")
    assert len(text) == int((rows["status"] != "ok").sum())


def test_skews_and_sigma_bands_equal_the_clock_trace(written: Any) -> None:
    result, _, rec = written
    clock = result.clock_traces
    for anchor in ANCHORS:
        rows = clock[clock["anchor"] == anchor]
        path = bp.clock_path(M, anchor, "skew_ppm")
        t_ns, vals = _temporal(rec, path, "Scalars:scalars")
        np.testing.assert_array_equal(t_ns, rows["t_ns"].to_numpy())
        v = np.array(vals)
        skew, sigma = rows["skew_ppm"].to_numpy(), rows["sigma_skew_ppm"].to_numpy()
        np.testing.assert_array_equal(v[:, 0], skew)  # scalars travel as float64
        np.testing.assert_array_equal(v[:, 1:], np.column_stack([skew + sigma, skew - sigma]))
        sync = _timeline(rec, path, "Scalars:scalars", bp.SYNC_TIME)
        expected = np.round(rows["t_sync_s"].to_numpy() * 1e9).astype(np.int64)
        np.testing.assert_array_equal(sync, expected)


def test_fix_timelines_carry_log_time_unwrapped_frame_and_sync_time(written: Any) -> None:
    result, _, rec = written
    rows = result.estimates[result.estimates["tag"] == "T2"]
    path = bp.plan_path(M, "T2", "fix")
    frame = _timeline(rec, path, "Points2D:positions", bp.FRAME)
    np.testing.assert_array_equal(frame, 250 + np.arange(len(rows)))  # seq wraps 255 -> 0
    sync = _timeline(rec, path, "Points2D:positions", bp.SYNC_TIME)
    # one SYNC per 100 ms of both clocks, the first 50 ms before T0 at sync time 3.25 s
    expected = 3.25e9 + (rows["t_ns"].to_numpy() - (T0_NS - 50_000_000))
    np.testing.assert_array_equal(sync, expected.astype(np.int64))


def check_ellipses(rec: Recording, path: str, xy_m: np.ndarray, cov_m2: np.ndarray) -> None:
    """Assert that entity ``path`` holds the 95 % contours of ``cov_m2`` (n, 3: xx, xy, yy)
    centred at ``xy_m`` (n, 2), in time order."""
    _, trans = _temporal(rec, path, "Transform3D:translation")
    _, quat = _temporal(rec, path, "Transform3D:quaternion")
    _, half = _temporal(rec, path, "Ellipses2D:half_sizes")
    half_ok = np.array([h[0] for h in half if h])
    assert len(trans) == len(half_ok) == len(xy_m)
    q = np.array(quat)[:, 0]
    angle = 2 * np.arctan2(q[:, 2], q[:, 3])  # rotation about z
    t = np.linspace(0, 2 * np.pi, 16)
    local = np.stack([np.cos(t), np.sin(t)], -1)[None] * half_ok[:, None, :]
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    offset = np.stack([c * local[..., 0] - s * local[..., 1],
                       s * local[..., 0] + c * local[..., 1]], -1)
    cov = np.asarray(cov_m2)[:, [0, 1, 1, 2]].reshape(-1, 2, 2)
    maha = np.einsum("nki,nij,nkj->nk", offset, np.linalg.inv(cov), offset)
    # float32 half sizes (6e-8 relative) and angle (6e-8 rad): an angle error d moves the
    # Mahalanobis distance by at most d (a/b - b/a) relative, under 1e-6 for a/b <= 10
    np.testing.assert_allclose(maha, CHI2_95_2DOF, rtol=1e-5)
    np.testing.assert_allclose(np.array(trans)[:, 0, :2], xy_m, atol=F32_ATOL_M)


def test_ellipse_outline_is_the_95_percent_contour_of_the_tables_covariance(written: Any) -> None:
    result, _, rec = written
    est = result.estimates
    rows = est[(est["tag"] == "T1") & (est["status"] == "ok")]
    check_ellipses(rec, bp.plan_path(M, "T1", "ellipse"), rows[["x_m", "y_m"]].to_numpy(),
                   rows[["cov_xx_m2", "cov_xy_m2", "cov_yy_m2"]].to_numpy())


def _check_strips_solve(meas: pd.DataFrame, est: pd.DataFrame, rec: Recording, method: str,
                        survey: Survey, plane_z_m: float) -> int:
    """Return how many strips of T1 were checked to have their pair's range difference.

    A strip labelled ``A/B`` belongs to the measurement (fix, A, B).
    """
    pos = {n.id: np.array(n.position_m) for n in survey.nodes}
    fixes = np.nonzero((est["tag"] == "T1").to_numpy())[0]
    path = bp.plan_path(method, "T1", "hyperbolae")
    _, strips = _temporal(rec, path, "LineStrips2D:strips")
    _, labels = _temporal(rec, path, "LineStrips2D:labels")
    assert len(strips) == len(fixes)
    checked = 0
    for fix, fix_strips, fix_labels in zip(fixes, strips, labels):
        for strip, label in zip(fix_strips, fix_labels):
            a, b = label.split()[0].split("/")
            pair = (meas["fix"] == fix) & (meas["anchor_a"] == a) & (meas["anchor_b"] == b)
            d = meas.loc[pair, "ddiff_m"].iloc[0]
            p = np.column_stack([np.array(strip), np.full(len(strip), plane_z_m)])
            g = np.linalg.norm(p - pos[b], axis=1) - np.linalg.norm(p - pos[a], axis=1)
            np.testing.assert_allclose(g, d, atol=F32_DDIFF_ATOL_M)
            checked += 1
    return checked


def test_hyperbola_points_have_their_pairs_range_difference(written: Any) -> None:
    result, _, rec = written
    n_t1 = int((result.estimates["tag"] == "T1").sum())
    checked = _check_strips_solve(result.measurements, result.estimates, rec, M, result.survey, 0.0)
    assert checked == 3 * n_t1  # in 2-D every pair of every fix has exactly one branch
    _, labels = _temporal(rec, bp.plan_path(M, "T1", "hyperbolae"), "LineStrips2D:labels")
    assert labels[5] == ["A1/A2", "A1/A3", "A1/A4 gated"]


def test_3d_hyperbolae_are_cut_at_the_fix_height(tmp_path: Path) -> None:
    result, lg = make_replay(n=40, dimensions=3)
    path = tmp_path / "3d.rrd"
    log_replay(result, lg, rrd_path=path)
    # every fix is at z = 1.2 m; rejected ones (no z) are cut at the anchors' mean, also 1.2 m
    checked = _check_strips_solve(result.measurements, result.estimates, _recording(path), M,
                                  result.survey, 1.2)
    assert checked >= 2 * int((result.estimates["tag"] == "T1").sum())


def test_gateway_health_sums_the_bad_line_classes(written: Any) -> None:
    _, _, rec = written
    t_ns, vals = _temporal(rec, bp.gateway_path("A1", "bad_lines"), "Scalars:scalars")
    np.testing.assert_array_equal(np.array(vals)[:, 0], np.arange(len(t_ns)) + 1.0)


def test_the_file_carries_a_blueprint(tmp_path: Path) -> None:
    result, lg = make_replay(n=30)
    path = tmp_path / "bp.rrd"
    log_replay(result, lg, rrd_path=path)
    assert len(RrdReader(path).blueprints()) == 1


# ----------------------------------------------------------------------------- methods, determinism


def test_two_methods_go_under_their_own_roots_in_one_recording(tmp_path: Path) -> None:
    a, lg = make_replay("tdoa")
    b, _ = make_replay(M, seed=8)
    path = tmp_path / "two.rrd"
    report = log_replay([a, b], lg, rrd_path=path)
    rec = _recording(path)
    assert len(RrdReader(path).recordings()) == 1
    assert _fix_rows(rec, "tdoa") == len(a.estimates) and _fix_rows(rec, M) == len(b.estimates)
    assert report.methods == ("tdoa", M)


def _content(path: Path) -> list[tuple[str, str]]:
    """Return the recording's rows as sorted (entity, row) strings, without row ids."""
    rows = []
    for entity, batches in _recording(path).items():
        for rb in batches:
            names = [k for k in rb.schema.names if k != "rerun.controls.RowId"]
            cols = {k: rb.column(k).to_pylist() for k in names}
            rows += [(entity, repr(sorted((k, v[i]) for k, v in cols.items())))
                     for i in range(rb.num_rows)]
    return sorted(rows)


def test_same_log_and_method_give_the_same_recording(tmp_path: Path) -> None:
    paths = []
    for i in range(2):
        result, lg = make_replay()
        paths.append(tmp_path / f"run{i}.rrd")
        log_replay(result, lg, rrd_path=paths[-1])
    assert _content(paths[0]) == _content(paths[1])
    ids = [RrdReader(p).recordings()[0].recording_id for p in paths]
    assert ids[0] == ids[1]
    _, lg = make_replay()
    assert recording_id_for(lg, (M,)) != recording_id_for(lg, ("tdoa",))
    other, lg = make_replay(seed=9)
    log_replay(other, lg, rrd_path=tmp_path / "other.rrd")
    compare = [str(rerun_binary()), "rrd", "compare"]
    assert subprocess.run([*compare, *map(str, paths)], capture_output=True).returncode == 0
    differ = subprocess.run([*compare, str(paths[0]), str(tmp_path / "other.rrd")],
                            capture_output=True)
    assert differ.returncode != 0


def test_long_logs_thin_hyperbolae_but_never_fixes(tmp_path: Path) -> None:
    result, lg = make_replay(n=100)
    path = tmp_path / "thin.rrd"
    report = log_replay(result, lg, rrd_path=path, thin_hyperbolae_max=30)
    assert report.hyperbola_step == {M: 4}
    rec = _recording(path)
    t_fix, _ = _temporal(rec, bp.plan_path(M, "T1", "fix"), "Points2D:positions")
    _, strips = _temporal(rec, bp.plan_path(M, "T1", "hyperbolae"), "LineStrips2D:strips")
    assert len(t_fix) == len(strips) == 100
    assert [i for i, s in enumerate(strips) if s] == list(range(0, 100, 4))
    assert hyperbola_step(100, None) == 1 and hyperbola_step(30, 30) == 1
    assert hyperbola_step(31, 30) == 2


# ----------------------------------------------------------------------------- geometry


def test_ellipse_axes_follow_the_eigenvectors() -> None:
    th = np.deg2rad(30.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    half, angle = ellipse_axes((rot @ np.diag([0.09, 0.01]) @ rot.T)[None])
    np.testing.assert_allclose(half[0], np.sqrt(5.991464547107979 * np.array([0.09, 0.01])),
                               rtol=1e-12)
    np.testing.assert_allclose(angle[0], th, atol=1e-12)
    m = np.random.default_rng(3).normal(size=(200, 2, 2))
    covs = m @ m.transpose(0, 2, 1)
    half, angle = ellipse_axes(covs)
    lam, vec = np.linalg.eigh(covs)  # the reference: numpy's eigen-decomposition
    np.testing.assert_allclose(half, np.sqrt(CHI2_95_2DOF * lam[:, ::-1]), rtol=1e-9)
    major = np.column_stack([np.cos(angle), np.sin(angle)])
    np.testing.assert_allclose(np.abs((major * vec[:, :, 1]).sum(1)), 1.0, atol=1e-9)


@pytest.mark.parametrize("d_m", [-4.5, -1.0, 0.0, 0.3, 4.9])
def test_planar_branch_points_have_the_range_difference(d_m: float) -> None:
    a, b = np.array([[1.0, 2.0, 0.0]]), np.array([[5.0, -1.0, 0.0]])  # 5 m apart
    strips = hyperbola_branches(a, b, np.array([d_m]), np.zeros(1), r_max_m=30.0)
    p = strips.points
    assert len(strips.lengths) == 1 and len(p) > 10
    g = np.linalg.norm(p - b[0, :2], axis=1) - np.linalg.norm(p - a[0, :2], axis=1)
    np.testing.assert_allclose(g, d_m, atol=1e-9)
    assert np.linalg.norm(p - a[0, :2], axis=1).max() <= 30.0 + 1e-9


def test_no_branch_when_the_difference_exceeds_the_baseline() -> None:
    a, b = np.array([[0.0, 0.0, 0.0]]), np.array([[3.0, 0.0, 0.0]])
    assert len(hyperbola_branches(a, b, np.array([3.2]), np.zeros(1), 20.0).lengths) == 0


def test_sliced_branch_points_solve_the_3d_equation_in_their_plane() -> None:
    a = np.array([[0.0, 0.0, 2.5], [1.0, 1.0, 0.2]])
    b = np.array([[6.0, 1.0, 0.3], [4.0, 5.0, 2.8]])
    d, z = np.array([1.2, -0.7]), np.array([1.0, 1.5])
    strips = hyperbola_branches(a, b, d, z, r_max_m=25.0)
    assert set(strips.owner) == {0, 1}
    start = np.concatenate([[0], np.cumsum(strips.lengths)])
    for k, owner in enumerate(strips.owner):
        p2 = strips.points[start[k]:start[k + 1]]
        p = np.column_stack([p2, np.full(len(p2), z[owner])])
        g = np.linalg.norm(p - b[owner], axis=1) - np.linalg.norm(p - a[owner], axis=1)
        np.testing.assert_allclose(g, d[owner], atol=1e-7)


def test_range_circles_cut_the_sphere_at_the_fix_height() -> None:
    c = np.array([[1.0, 1.0, 2.0], [0.0, 0.0, 0.0]])
    strips = range_circles(c, np.array([2.5, 0.5]), np.array([0.5, 1.0]))
    assert list(strips.owner) == [0]  # the second sphere misses the plane z = 1
    r = np.linalg.norm(strips.points - c[0, :2], axis=1)
    np.testing.assert_allclose(r, np.sqrt(2.5**2 - 1.5**2), atol=1e-12)


def test_helpers_unwrap_sequences_rate_and_sync_time() -> None:
    np.testing.assert_array_equal(unwrap_seq(np.array([254, 255, 0, 3])), [254, 255, 256, 259])
    rate = update_rate_hz(np.arange(0, 3_000_000_000, 100_000_000))
    assert rate[-1] == 10.0 and rate[0] == 1.0
    to_sync = sync_map(pd.DataFrame({"t_ns": [1000, 2000], "t_sync_s": [5.0, 5.000001]}))
    assert to_sync is not None
    np.testing.assert_array_equal(to_sync(np.array([500, 1500, 2500])),
                                  [4_999_999_500, 5_000_000_500, 5_000_001_500])


# ----------------------------------------------------------------------------- sinks and CLI


def test_spawn_without_a_display_says_so_instead_of_hanging(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    result, lg = make_replay(n=10)
    with pytest.raises(RerunSinkError, match="needs a display, but neither DISPLAY nor WAYLAND"):
        log_replay(result, lg, spawn=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_connect_to_a_port_nobody_listens_on_fails_at_once() -> None:
    result, lg = make_replay(n=10)
    start = time.monotonic()
    with pytest.raises(RerunSinkError, match="no Rerun viewer listens at"):
        log_replay(result, lg, connect_url=f"rerun+http://127.0.0.1:{_free_port()}/proxy")
    assert time.monotonic() - start < 3.0


@pytest.mark.parametrize("url", ["http://127.0.0.1:9876/proxy", "rerun+http://127.0.0.1:9876/"])
def test_connect_url_must_be_a_rerun_proxy_url(url: str) -> None:
    result, lg = make_replay(n=10)
    with pytest.raises(RerunSinkError, match="must look like rerun\\+http://HOST:PORT/proxy"):
        log_replay(result, lg, connect_url=url)


def test_bad_inputs_are_refused_with_a_reason(tmp_path: Path) -> None:
    result, lg = make_replay(n=10)
    with pytest.raises(RerunSinkError, match="is not a directory"):
        log_replay(result, lg, rrd_path=tmp_path / "no" / "such.rrd")
    with pytest.raises(RerunSinkError, match="each method may be logged once"):
        log_replay([result, result], lg, rrd_path=tmp_path / "x.rrd")
    with pytest.raises(RerunSinkError, match="no replay results"):
        log_replay([], lg, rrd_path=tmp_path / "x.rrd")
    with pytest.raises(RerunSinkError, match="no Rerun sink"):
        log_replay(result, lg)
    with pytest.raises(RerunSinkError, match="nor the log has a survey"):
        log_replay(MethodTrace("m", result.estimates), FakeLog(None, lg.status, lg.truth),
                   rrd_path=tmp_path / "x.rrd")


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_rerun_arguments(p)
    return p.parse_args(argv)


def test_cli_with_no_sink_named_writes_the_default_file(tmp_path: Path) -> None:
    result, lg = make_replay(n=20)
    default = default_rrd_path(tmp_path / "session.mcap", ["tdoa", M])
    assert default == tmp_path / "session.tdoa+tdoa-kf.rrd"
    assert default_rrd_path("logs/a.mcap", ["m"], tmp_path / "est.parquet") == tmp_path / "a.m.rrd"
    assert run_sinks(_parse([]), [result], lg, default) == default
    assert default.stat().st_size > 0
    assert run_sinks(_parse(["--no-rerun"]), [result], lg, default) is None
    own = tmp_path / "own.rrd"
    assert run_sinks(_parse(["--rrd", str(own), "--thin-hyperbolae", "0"]), result, lg,
                     default) == own
    args = _parse(["--connect"])
    assert args.connect == "rerun+http://127.0.0.1:9876/proxy" and not args.spawn
    with pytest.raises(SystemExit):
        _parse(["--thin-hyperbolae", "-1"])


@pytest.mark.slow
def test_streams_to_a_rerun_server_on_loopback(tmp_path: Path) -> None:
    result, lg = make_replay(n=60)
    port = _free_port()
    saved = tmp_path / "received.rrd"
    server = subprocess.Popen(
        [str(rerun_binary()), "--bind", "127.0.0.1", "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for_port(port, server, deadline=time.monotonic() + 15)
        report = log_replay(result, lg, connect_url=f"rerun+http://127.0.0.1:{port}/proxy")
        assert report.connect_url == f"rerun+http://127.0.0.1:{port}/proxy"
        assert report.rrd_path is None
        assert _wait_for_fixes(saved, len(result.estimates), time.monotonic() + 15) == 120
    finally:
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)


def _wait_for_port(port: int, server: subprocess.Popen[bytes], deadline: float) -> None:
    while time.monotonic() < deadline:
        assert server.poll() is None, "the rerun server exited"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"rerun server not listening on {port}")


def _wait_for_fixes(saved: Path, expected: int, deadline: float) -> int:
    """Return the number of fix rows the server saved, once it is ``expected`` or time is up."""
    n = 0
    while time.monotonic() < deadline and n != expected:
        time.sleep(0.2)
        try:
            n = _fix_rows(_recording(saved), M)
        except (OSError, ValueError):
            n = 0  # the server has not written a readable file yet
    return n


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_a_simulated_log_replayed_with_two_methods_reads_back_as_its_tables(
        tmp_path: Path) -> None:
    from workbench.logformat.reader import read_log
    from workbench.replay.run import replay
    from workbench.sim.session import run

    sample = SAMPLES / "paper-tdoa-100ms.toml"
    scenario = tmp_path / "short.toml"
    scenario.write_text(sample.read_text().replace("duration_s = 120.0", "duration_s = 6.0"))
    run(scenario, tmp_path / "short.mcap")
    lg = read_log(tmp_path / "short.mcap")
    results = [replay(lg, m) for m in ("tdoa", "tdoa-kf")]
    path = tmp_path / "short.rrd"
    log_replay(results, lg, rrd_path=path)
    rec = _recording(path)
    for r in results:
        est = r.estimates
        assert _fix_rows(rec, r.method, ("T1",)) == len(est) > 40
        _, pos = _temporal(rec, bp.plan_path(r.method, "T1", "fix"), "Points2D:positions")
        ok = (est["status"] == "ok").to_numpy()
        got = np.array([p[0] for p, good in zip(pos, ok) if good])
        np.testing.assert_allclose(got, est.loc[ok, ["x_m", "y_m"]], atol=F32_ATOL_M)
        for anchor in ("A1", "A2", "A3"):
            rows = r.clock_traces[r.clock_traces["anchor"] == anchor]
            skew = rows["skew_ppm"].to_numpy()
            _, vals = _temporal(rec, bp.clock_path(r.method, anchor, "skew_ppm"), "Scalars:scalars")
            np.testing.assert_array_equal(np.array(vals)[:, 0], skew[np.isfinite(skew)])
        assert _check_strips_solve(r.measurements, est, rec, r.method, r.survey, 0.0) > 40
    assert bp.gateway_path("A1", "bad_lines") in rec
