"""Regenerate the bundled sample logs: each ``<name>.toml`` in a folder -> ``<name>.mcap``.

    python -m workbench.cli.samples data_samples

Deterministic: the same scenario files give byte-identical logs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.model.errors import WorkbenchError
from workbench.sim.session import SessionSummary, run


def scenario_files(folder: str | Path) -> list[Path]:
    """Return the scenario files of a samples folder, sorted by name."""
    return sorted(p for p in Path(folder).glob("*.toml") if p.is_file())


def regenerate(folder: str | Path) -> list[SessionSummary]:
    """Return one summary per sample after rewriting ``<name>.mcap`` beside every scenario."""
    files = scenario_files(folder)
    if not files:
        raise WorkbenchError(f"no scenario files (*.toml) in {folder}")
    return [run(path, path.with_suffix(".mcap")) for path in files]


def main(argv: list[str] | None = None) -> int:
    """Regenerate the samples of the folder given on the command line; returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m workbench.cli.samples", description=__doc__)
    ap.add_argument("folder", type=Path, help="folder holding the sample scenario files")
    args = ap.parse_args(argv)
    try:
        for s in regenerate(args.folder):
            print(f"{s.path}: {s.duration_s:g} s, {s.lines} lines, {s.file_bytes / 1e6:.2f} MB")
    except (WorkbenchError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
