"""Reading an importer's input file, with the one-line errors every importer gives."""

from __future__ import annotations

from pathlib import Path

from workbench.model.errors import ImportFormatError


def read_input(path: str | Path) -> bytes:
    """Return the bytes of the input file ``path``; raises ImportFormatError naming it."""
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise ImportFormatError(f"{p} does not exist") from None
    except OSError as err:
        raise ImportFormatError(f"cannot read {p}: {err.strerror}") from err
