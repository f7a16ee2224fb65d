"""Typed access to one TOML table of a scenario, with errors that name the dotted key.

Every getter records the key it read; :meth:`Table.finish` then rejects any key
nobody asked for, so a typo (``timestamp_noise_pss``) is an error, not a
silently ignored setting.
"""

from __future__ import annotations

import math
from typing import Any

from workbench.model.errors import ScenarioError

_MISSING = object()


class Table:
    """A TOML table (a dict) plus its dotted path, for reading and validating keys."""

    def __init__(self, raw: Any, path: str, source: str) -> None:
        if not isinstance(raw, dict):
            where = path or "the top level"
            raise ScenarioError(f"{source}: {where} must be a table")
        self.raw: dict[str, Any] = raw
        self.path = path
        self.source = source
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        """Return the dotted name of ``name`` in this table, for messages."""
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, message: str) -> ScenarioError:
        """Return a ScenarioError that names the key ``name``."""
        return ScenarioError(f"{self.source}: {self.key(name)} {message}")

    def has(self, name: str) -> bool:
        """Return whether the table sets ``name`` (and mark it read)."""
        self._seen.add(name)
        return name in self.raw

    def _get(self, name: str, default: Any) -> Any:
        self._seen.add(name)
        if name in self.raw:
            return self.raw[name]
        if default is _MISSING:
            raise self.error(name, "is required")
        return default

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        min_value: float | None = None,
        max_value: float | None = None,
        positive: bool = False,
    ) -> float:
        """Return a finite float; raises naming the key when it is not one or out of range."""
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(name, f"must be finite, got {value!r}")
        if positive and value <= 0:
            raise self.error(name, f"must be > 0, got {value!r}")
        if min_value is not None and value < min_value:
            raise self.error(name, f"must be >= {min_value:g}, got {value!r}")
        if max_value is not None and value > max_value:
            raise self.error(name, f"must be <= {max_value:g}, got {value!r}")
        return value

    def optional_number(self, name: str, **limits: Any) -> float | None:
        """Return a float like :meth:`number`, or None when the key is absent."""
        return self.number(name, **limits) if self.has(name) else None

    def integer(self, name: str, default: Any = _MISSING, *, min_value: int | None = None) -> int:
        """Return an int; raises naming the key when it is not an integer or too small."""
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"must be an integer, got {value!r}")
        if min_value is not None and value < min_value:
            raise self.error(name, f"must be >= {min_value}, got {value!r}")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        """Return a bool; raises naming the key otherwise."""
        value = self._get(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"must be true or false, got {value!r}")
        return value

    def string(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] = ()) -> str:
        """Return a str (one of ``choices`` when given); raises naming the key otherwise."""
        value = self._get(name, default)
        if not isinstance(value, str):
            raise self.error(name, f"must be a string, got {value!r}")
        if choices and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def vector(
        self, name: str, default: Any = _MISSING, *, sizes: tuple[int, ...] = (2, 3)
    ) -> tuple[float, ...]:
        """Return a list of finite numbers of one of ``sizes`` as a tuple of floats."""
        value = self._get(name, default)
        if not isinstance(value, list) or len(value) not in sizes:
            counts = " or ".join(str(s) for s in sizes)
            raise self.error(name, f"must be a list of {counts} numbers, got {value!r}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise self.error(name, f"must hold finite numbers, got {v!r}")
            out.append(float(v))
        return tuple(out)

    def point3(self, name: str, default: Any = _MISSING) -> tuple[float, float, float]:
        """Return a position [x, y] or [x, y, z] in metres as (x, y, z); z defaults to 0."""
        v = self.vector(name, default)
        return (v[0], v[1], v[2] if len(v) == 3 else 0.0)

    def points3(self, name: str, min_count: int = 1) -> list[tuple[float, float, float]]:
        """Return a list of positions ([x, y] or [x, y, z] each), at least ``min_count``."""
        value = self._get(name, _MISSING)
        if not isinstance(value, list) or len(value) < min_count:
            raise self.error(name, f"must be a list of at least {min_count} points")
        pts = []
        for i, p in enumerate(value):
            sub = Table({"p": p}, self.key(f"{name}[{i}]"), self.source)
            pts.append(sub.point3("p"))
        return pts

    def table(self, name: str) -> Table:
        """Return the sub-table ``name`` (an empty one when absent)."""
        value = self._get(name, {})
        return Table(value, self.key(name), self.source)

    def tables(self, name: str) -> list[Table]:
        """Return the array of tables ``name`` ([[name]]), empty when absent."""
        value = self._get(name, [])
        if not isinstance(value, list):
            raise self.error(name, "must be an array of tables ([[...]])")
        return [Table(v, f"{self.key(name)}[{i}]", self.source) for i, v in enumerate(value)]

    def raw_value(self, name: str, default: Any = _MISSING) -> Any:
        """Return the untyped value of ``name`` (for tables handed on to other parsers)."""
        return self._get(name, default)

    def finish(self) -> None:
        """Raise naming the first key of this table that no getter read."""
        for name in self.raw:
            if name not in self._seen:
                raise self.error(name, "is not a known key")
