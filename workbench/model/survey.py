"""Site survey: where the anchors and sync nodes are (PROTOCOL.md, "The site survey file").

Errors name the key and the line of the file, so a user can fix a typo without
reading code.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from workbench.model.errors import SurveyError
from workbench.model.events import Role

_TOP_KEYS = {"version", "name", "frame", "dimensions", "node"}
_NODE_KEYS = {"id", "role", "position_m", "range_bias_m", "range_scale", "antenna_delay_ticks"}
_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,8}\Z")


@dataclass(frozen=True, slots=True)
class SurveyNode:
    """One surveyed node; ``position_m`` is always (x, y, z) in metres."""

    id: str
    role: Role
    position_m: tuple[float, float, float]
    range_bias_m: float = 0.0
    range_scale: float = 1.0
    antenna_delay_ticks: int | None = None


@dataclass(frozen=True, slots=True)
class Survey:
    """A site survey: node positions in one coordinate frame, and the solvers' dimension."""

    name: str
    frame: str
    dimensions: int
    nodes: tuple[SurveyNode, ...]
    version: int = 1
    _by_id: dict[str, SurveyNode] = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        self._by_id.update({n.id: n for n in self.nodes})

    def node(self, node_id: str) -> SurveyNode:
        """Return the node ``node_id``; raises SurveyError naming it when it is not surveyed."""
        try:
            return self._by_id[node_id]
        except KeyError:
            raise SurveyError(f"node {node_id!r} is not in survey {self.name!r}") from None

    def has(self, node_id: str) -> bool:
        """Return whether ``node_id`` is surveyed."""
        return node_id in self._by_id

    def ids(self, role: Role) -> list[str]:
        """Return the ids of the nodes with ``role``, in file order."""
        return [n.id for n in self.nodes if n.role is role]

    @property
    def anchors(self) -> list[str]:
        """Return the anchor ids in file order."""
        return self.ids(Role.ANCHOR)

    @property
    def sync_nodes(self) -> list[str]:
        """Return the sync node ids in file order."""
        return self.ids(Role.SYNC)

    def positions(self, ids: list[str] | tuple[str, ...]) -> np.ndarray:
        """Return positions as an array (len(ids), 3), metres."""
        return np.array([self.node(i).position_m for i in ids], dtype=float)

    def bounds_m(self, margin_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Return (low, high) corners (3,) of the infrastructure's bounding box plus a margin."""
        pos = self.positions([n.id for n in self.nodes if n.role is not Role.TAG])
        return pos.min(axis=0) - margin_m, pos.max(axis=0) + margin_m

    def with_node(self, node: SurveyNode) -> Survey:
        """Return a copy with ``node`` replacing the node of the same id."""
        nodes = tuple(node if n.id == node.id else n for n in self.nodes)
        return replace(self, nodes=nodes, _by_id={})

    def to_toml(self) -> str:
        """Return the survey in the TOML format that :func:`parse_survey` reads."""
        out = [
            f"version = {self.version}",
            f"name = {_toml_str(self.name)}",
            f"frame = {_toml_str(self.frame)}",
            f"dimensions = {self.dimensions}",
        ]
        for n in self.nodes:
            out += ["", "[[node]]", f"id = {_toml_str(n.id)}", f'role = "{n.role.value}"']
            out.append("position_m = [" + ", ".join(repr(float(v)) for v in n.position_m) + "]")
            if n.range_bias_m != 0.0:
                out.append(f"range_bias_m = {n.range_bias_m!r}")
            if n.range_scale != 1.0:
                out.append(f"range_scale = {n.range_scale!r}")
            if n.antenna_delay_ticks is not None:
                out.append(f"antenna_delay_ticks = {n.antenna_delay_ticks}")
        return "\n".join(out) + "\n"


def _toml_str(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


class _Locator:
    """Find the line of a key in the TOML text, for error messages."""

    def __init__(self, text: str, source: str) -> None:
        self._lines = text.splitlines()
        self._source = source
        self._tables = [i for i, ln in enumerate(self._lines) if ln.strip() == "[[node]]"]

    def where(self, key: str, node_index: int | None = None) -> str:
        start, stop = 0, len(self._lines)
        if node_index is not None and node_index < len(self._tables):
            start = self._tables[node_index]
            if node_index + 1 < len(self._tables):
                stop = self._tables[node_index + 1]
        elif node_index is None and self._tables:
            stop = self._tables[0]
        pattern = re.compile(rf"\s*{re.escape(key)}\s*=")
        for i in range(start, stop):
            if pattern.match(self._lines[i]):
                return f"{self._source}:{i + 1}"
        if node_index is not None and node_index < len(self._tables):
            return f"{self._source}:{self._tables[node_index] + 1}"
        return self._source


def _number(value: Any, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SurveyError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _parse_node(raw: Any, index: int, loc: _Locator) -> SurveyNode:
    here = loc.where("id", index)
    if not isinstance(raw, dict):
        raise SurveyError(f"{here}: node must be a [[node]] table")
    for key in raw:
        if key not in _NODE_KEYS:
            raise SurveyError(f"{loc.where(key, index)}: unknown key {key!r} in [[node]]")
    for key in ("id", "role", "position_m"):
        if key not in raw:
            raise SurveyError(f"{here}: [[node]] number {index + 1} is missing {key!r}")
    node_id = raw["id"]
    if not isinstance(node_id, str) or not _ID_RE.match(node_id):
        raise SurveyError(f"{here}: id {node_id!r} must be 1-8 characters of [A-Za-z0-9_-]")
    try:
        role = Role(raw["role"])
    except ValueError:
        raise SurveyError(
            f"{loc.where('role', index)}: role {raw['role']!r} of {node_id} "
            "must be anchor, sync or tag"
        ) from None
    pos = raw["position_m"]
    where_pos = loc.where("position_m", index)
    if not isinstance(pos, list) or len(pos) != 3:
        raise SurveyError(f"{where_pos}: position_m of {node_id} must be three numbers [x, y, z]")
    xyz = tuple(_number(v, "position_m", where_pos) for v in pos)
    bias = _number(raw.get("range_bias_m", 0.0), "range_bias_m", loc.where("range_bias_m", index))
    scale = _number(raw.get("range_scale", 1.0), "range_scale", loc.where("range_scale", index))
    if scale <= 0:
        raise SurveyError(f"{loc.where('range_scale', index)}: range_scale must be > 0")
    delay = raw.get("antenna_delay_ticks")
    if delay is not None and (isinstance(delay, bool) or not isinstance(delay, int)):
        raise SurveyError(
            f"{loc.where('antenna_delay_ticks', index)}: antenna_delay_ticks must be an integer"
        )
    return SurveyNode(node_id, role, xyz, bias, scale, delay)  # type: ignore[arg-type]


def parse_survey(text: str, source: str = "<survey>") -> Survey:
    """Return the survey in TOML ``text``; raises SurveyError naming the key and line."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SurveyError(f"{source}: not valid TOML: {err}") from err
    loc = _Locator(text, source)
    for key in raw:
        if key not in _TOP_KEYS:
            raise SurveyError(f"{loc.where(key)}: unknown key {key!r}")
    if raw.get("version") != 1:
        raise SurveyError(f"{loc.where('version')}: version must be 1, got {raw.get('version')!r}")
    dims = raw.get("dimensions")
    if dims not in (2, 3) or isinstance(dims, bool):
        raise SurveyError(f"{loc.where('dimensions')}: dimensions must be 2 or 3, got {dims!r}")
    raw_nodes = raw.get("node", [])
    if not isinstance(raw_nodes, list) or not raw_nodes:
        raise SurveyError(f"{source}: no [[node]] tables")
    nodes = [_parse_node(n, i, loc) for i, n in enumerate(raw_nodes)]
    seen: set[str] = set()
    for i, n in enumerate(nodes):
        if n.id in seen:
            raise SurveyError(f"{loc.where('id', i)}: duplicate id {n.id!r}")
        seen.add(n.id)
    survey = Survey(
        name=str(raw.get("name", "")),
        frame=str(raw.get("frame", "room")),
        dimensions=int(dims),
        nodes=tuple(nodes),
    )
    _check_dimensions(survey, loc)
    return survey


def _check_dimensions(survey: Survey, loc: _Locator) -> None:
    anchors = survey.anchors
    if not anchors:
        raise SurveyError(f"{loc.where('dimensions')}: the survey has no anchors")
    if survey.dimensions == 3:
        z = survey.positions(anchors)[:, 2]
        if len(anchors) >= 2 and float(np.ptp(z)) < 1e-3:
            raise SurveyError(
                f"{loc.where('dimensions')}: dimensions = 3 but every anchor has z = {z[0]:g}; "
                "a 3-D fix needs anchors at different heights (use dimensions = 2)"
            )


def load_survey(path: str | Path) -> Survey:
    """Return the survey in the TOML file at ``path``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SurveyError(f"survey file {p} does not exist") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
        raise SurveyError(f"cannot read survey file {p}: {err}") from err
    return parse_survey(text, str(p))
