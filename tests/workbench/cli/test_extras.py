"""Optional extras: a feature whose package is missing fails at once with one line naming it."""

from __future__ import annotations

import importlib.util

import pytest

from tests.support.paths import SAMPLES
from workbench.cli.compare import main

_real_find_spec = importlib.util.find_spec


def _without(missing: str):
    def find_spec(name: str, *args, **kwargs):
        return None if name.split(".")[0] == missing else _real_find_spec(name, *args, **kwargs)
    return find_spec


@pytest.mark.parametrize(("flag", "module", "extra"), [
    (["--scheduler", "tcp://127.0.0.1:8786"], "dask", "cluster"),
    (["--report", "REPORT"], "matplotlib", "report"),
])
def test_a_missing_extra_is_one_line_naming_it_before_any_replay(
        tmp_path, monkeypatch, capsys, flag, module, extra) -> None:
    monkeypatch.setattr(importlib.util, "find_spec", _without(module))
    args = [str(SAMPLES / "paper-tdoa-100ms.mcap"), "--method", "tdoa",
            *[str(tmp_path / a) if a == "REPORT" else a for a in flag]]
    assert main(args) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {flag[0]}{' (a Dask cluster)' if module == 'dask' else ''} needs "
                   f"{module}, which is not installed: pip install 'uwb-workbench[{extra}]'"]
