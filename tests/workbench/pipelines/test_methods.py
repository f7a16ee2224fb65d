"""The method registry and variant configs: every choice by name, every bad key named."""

from __future__ import annotations

from pathlib import Path

import pytest

from workbench.clocks.base import KfBackend
from workbench.clocks.registry import ClockModel
from workbench.model.errors import MethodError
from workbench.pipelines.catalog import CATALOG, listing
from workbench.pipelines.config import LossKind, SolverKind
from workbench.pipelines.registry import METHODS, Layer, configure, get_method, method_label


def test_the_required_methods_are_registered_with_a_summary() -> None:
    required = {"tdoa", "tdoa-kf", "tdoa-rts", "tdoa-lps", "tdoa-chan", "tdoa-kf-trf", "tdoa-meas",
                "twr-closed", "twr-powell", "twr-bfgs", "twr-lsq", "twr-ekf", "twr-meas"}
    assert required <= set(METHODS)
    for m in METHODS.values():
        assert m.summary and "\n" not in m.summary


def test_the_catalogue_lists_every_registered_method_in_order() -> None:
    assert [name for name, _ in CATALOG] == list(METHODS)
    assert listing().splitlines()[1].split()[0] == "tdoa-kf"


def test_methods_pick_their_layers() -> None:
    assert METHODS["tdoa"].config.clock_model is ClockModel.TWO_SYNC
    assert METHODS["tdoa-kf"].config.clock_model is ClockModel.KF
    assert METHODS["tdoa-kf"].config.solver.kind is SolverKind.GN
    assert METHODS["tdoa-kf-trf"].config.solver.kind is SolverKind.TRF
    assert METHODS["twr-ekf"].layer is Layer.TWR
    assert METHODS["twr-meas"].layer is Layer.RANGES
    assert METHODS["tdoa-rts"].config.clock_model is ClockModel.RTS
    assert METHODS["tdoa-lps"].config.clock_model is ClockModel.LPS
    assert METHODS["tdoa-chan"].config.solver.kind is SolverKind.CHAN
    assert METHODS["tdoa-meas"].layer is Layer.TDOA
    assert METHODS["tdoa-meas"].config.solver.loss is LossKind.SOFT_L1


def test_unknown_method_names_the_choices() -> None:
    with pytest.raises(MethodError, match="unknown method 'tdoa-xyz'; methods: tdoa, "):
        get_method("tdoa-xyz")


def test_a_variant_file_changes_parameters_without_code(tmp_path: Path) -> None:
    f = tmp_path / "robust.toml"
    f.write_text(
        'name = "robust"\nmethod = "tdoa-kf"\nclock_model = "rts"\n[clock]\nh0 = 4e-19\n'
        'backend = "filterpy"\n[solver]\nloss = "huber"\nmax_iter = 7\n[gating]\n'
        "residual_sigma = 3\n"
    )
    m = get_method("tdoa-kf")
    cfg = configure(m, f)
    assert cfg.clock.h0 == 4e-19 and cfg.clock.backend is KfBackend.FILTERPY
    assert cfg.clock_model is ClockModel.RTS
    assert cfg.solver.loss is LossKind.HUBER and cfg.solver.max_iter == 7
    assert cfg.gating.residual_sigma == 3.0
    assert method_label(m, cfg) == "tdoa-kf:robust"
    assert m.config.clock.h0 == 2e-19  # the registered defaults are untouched


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[clock]\nh00 = 1\n", r"unknown key clock\.h00"),
        ("[solverz]\nkind = 'gn'\n", r"unknown key 'solverz'"),
        ("[solver]\nkind = 'newton'\n", r"solver\.kind = 'newton': choose one of trf, gn, chan"),
        ("[solver]\nmax_iter = 'many'\n", r"solver\.max_iter = 'many': expected int"),
        ("[gating]\nphysical = 1\n", r"gating\.physical = 1: expected bool"),
        ("[clock]\nmin_syncs = 0\n", r"clock\.min_syncs is out of range"),
        ("clock = 3\n", r"\[clock\] must be a table"),
        ("method = 'tdoa-rts'\n", r"method = 'tdoa-rts' but it is applied to 'tdoa-kf'"),
        ("[clock\n", r"not valid TOML"),
    ],
)
def test_a_bad_variant_is_a_method_error_naming_the_key(
    tmp_path: Path, text: str, match: str
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(MethodError, match=match):
        configure(get_method("tdoa-kf"), f)


def test_a_missing_variant_file_is_a_method_error(tmp_path: Path) -> None:
    with pytest.raises(MethodError, match="does not exist"):
        configure(get_method("tdoa-kf"), tmp_path / "none.toml")


def test_a_variant_table_works_like_a_file() -> None:
    cfg = configure(
        get_method("tdoa-kf"), {"solver": {"kind": "gn"}, "epochs": {"frame_gap_ms": 50}}
    )
    assert cfg.solver.kind is SolverKind.GN and cfg.epochs.frame_gap_ms == 50.0


def test_a_variant_selects_the_constrained_chan_solver() -> None:
    from workbench.solvers.chan import ChanVariant

    chan = get_method("tdoa-chan")
    assert chan.config.solver.chan_variant is ChanVariant.TWO_STEP  # Chan & Ho's own steps
    cfg = configure(chan, {"solver": {"chan_variant": "constrained"}})
    assert cfg.solver.chan_variant is ChanVariant.CONSTRAINED
    with pytest.raises(MethodError, match="solver.chan_variant = 'magic': choose one of"):
        configure(chan, {"solver": {"chan_variant": "magic"}})


def test_every_ekf_tuning_key_is_a_track_key() -> None:
    """A [track] variant reaches each of the EKF's tuning fields, and a value set there
    arrives in the filter's configuration."""
    from dataclasses import fields

    from workbench.pipelines.track_params import TrackParams
    from workbench.tracks.tdoa_ekf import TrackConfig

    assert {f.name for f in fields(TrackConfig)} <= {f.name for f in fields(TrackParams)}
    cfg = configure(get_method("tdoa-track"),
                    {"track": {"model": "ca", "init_acc_sigma_m_s2": 5.0}})
    assert cfg.track.filter_config().init_acc_sigma_m_s2 == 5.0
