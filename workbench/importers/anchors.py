"""Loco Positioning anchor files -> anchor positions and a 3-D survey.

Three files say where the anchors are; :func:`read_anchors` tells them apart by content:

* Bitcraze's ``anchor_positions.yaml``: per anchor an integer key and its ``x``, ``y``,
  ``z`` in metres, in block style (``0:`` then indented ``x: 1.5`` lines) or flow style
  (``0: {x: 1.5, y: 2.0, z: 0.2}``).
* A UTIL survey text (``anchor_constN_survey.txt``): a line ``an0_p,x,y,z`` gives anchor
  0's position in metres; every other line (the raw survey points ``anchor0_1``, the
  antenna points ``anchorAnt0``, the orientations ``an0_quat``) is ignored.
* The text's numpy twin ``anchor_constN.npz``: ``an_pos`` (N, 3), metres, row i being
  anchor i (``an_quat``, the orientations, is not needed).

Anchor id ``i`` (0..255, the firmware's uint8) becomes survey node ``A{i}``.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path

import numpy as np

from workbench.importers.files import read_input
from workbench.model.errors import ImportFormatError
from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode

#: Anchor id -> (x, y, z) in metres.
Anchors = dict[int, tuple[float, float, float]]

_YAML_KEY = re.compile(r"""(?P<q>['"]?)(?P<id>\d{1,3})(?P=q)\s*:\s*(#.*)?\Z""")
_YAML_FLOW = re.compile(
    r"""(?P<q>['"]?)(?P<id>\d{1,3})(?P=q)\s*:\s*\{(?P<body>[^{}]*)\}\s*(#.*)?\Z"""
)
_YAML_AXIS = re.compile(r"\s+(?P<axis>[xyz])\s*:\s*(?P<value>\S+)\s*(#.*)?\Z")
_FLOW_ITEM = re.compile(r"\s*(?P<axis>[xyz])\s*:\s*(?P<value>[^,\s]+)\s*\Z")
_UTIL_POSITION = re.compile(r"\s*an(?P<id>\d+)_p\s*,(?P<rest>.*)\Z", re.IGNORECASE)
_NPZ_MAGIC = b"PK\x03\x04"
_AXES = ("x", "y", "z")


def anchor_id(firmware_id: int) -> str:
    """Return the survey id of a Loco Positioning anchor id: 3 -> "A3"."""
    return f"A{firmware_id}"


def crazyflie_survey(anchors: Anchors, name: str) -> Survey:
    """Return the 3-D survey of the anchors (ids "A0".., in id order)."""
    nodes = tuple(SurveyNode(anchor_id(i), Role.ANCHOR, xyz) for i, xyz in sorted(anchors.items()))
    return Survey(name=name, frame="lps", dimensions=3, nodes=nodes)


def _number(text: str, where: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ImportFormatError(f"{where}: {what} is not a number: {text!r}") from None
    if not np.isfinite(value):
        raise ImportFormatError(f"{where}: {what} is not finite: {text!r}")
    return value


def _new_anchor(anchors: dict[int, dict[str, float]], text: str, where: str) -> dict[str, float]:
    aid = int(text)
    if aid > 255 or aid in anchors:
        raise ImportFormatError(f"{where}: anchor id {aid} is repeated or above 255")
    anchors[aid] = {}
    return anchors[aid]


def _set_axis(xyz: dict[str, float], axis: str, value: str, where: str) -> None:
    number = _number(value, where, axis)
    if axis in xyz:
        raise ImportFormatError(f"{where}: {axis} is repeated")
    xyz[axis] = number


def parse_anchor_positions(text: str, source: str = "<anchor_positions.yaml>") -> Anchors:
    """Return anchor id -> (x, y, z) metres from the YAML of anchor_positions.yaml.

    Only that file's shapes are accepted (see the module doc); anything else raises
    ImportFormatError naming the line, so no YAML library is needed.
    """
    anchors: dict[int, dict[str, float]] = {}
    current: dict[str, float] | None = None
    for no, line in enumerate(text.splitlines(), start=1):
        where = f"{source}:{no}"
        if not line.strip() or line.lstrip().startswith("#") or line.strip() in ("---", "..."):
            continue
        key, flow, axis = _YAML_KEY.match(line), _YAML_FLOW.match(line), _YAML_AXIS.match(line)
        if key is not None:
            current = _new_anchor(anchors, key["id"], where)
        elif flow is not None:
            current = None
            xyz = _new_anchor(anchors, flow["id"], where)
            for item in flow["body"].split(","):
                m = _FLOW_ITEM.match(item)
                if m is None:
                    raise ImportFormatError(f"{where}: expected 'x: number' in {{...}}, "
                                            f"got {item.strip()!r}")
                _set_axis(xyz, m["axis"], m["value"], where)
        elif axis is not None and current is not None:
            _set_axis(current, axis["axis"], axis["value"], where)
        else:
            raise ImportFormatError(f"{where}: expected 'N:' or an indented 'x|y|z: number'")
    if not anchors:
        raise ImportFormatError(f"{source}: no anchors")
    for aid, xyz in anchors.items():
        if set(xyz) != set(_AXES):
            lack = sorted(set(_AXES) - set(xyz))
            raise ImportFormatError(f"{source}: anchor {aid} lacks {', '.join(lack)}")
    return {aid: (xyz["x"], xyz["y"], xyz["z"]) for aid, xyz in sorted(anchors.items())}


def parse_util_survey(text: str, source: str = "<survey.txt>") -> Anchors:
    """Return anchor id -> (x, y, z) metres from the ``anN_p,x,y,z`` lines of a UTIL survey."""
    anchors: Anchors = {}
    for no, line in enumerate(text.splitlines(), start=1):
        m = _UTIL_POSITION.match(line)
        if m is None:
            continue
        where = f"{source}:{no}"
        fields = [f.strip() for f in m["rest"].split(",")]
        while fields and not fields[-1]:
            fields.pop()
        if len(fields) != 3:
            raise ImportFormatError(
                f"{where}: an{m['id']}_p needs x, y, z; got {len(fields)} fields"
            )
        aid = int(m["id"])
        if aid > 255 or aid in anchors:
            raise ImportFormatError(f"{where}: anchor id {aid} is repeated or above 255")
        x, y, z = (_number(f, where, f"an{aid}_p {a}") for f, a in zip(fields, _AXES))
        anchors[aid] = (x, y, z)
    if not anchors:
        raise ImportFormatError(f"{source}: no anchor positions (lines 'anN_p,x,y,z')")
    return dict(sorted(anchors.items()))


def parse_anchor_npz(data: bytes, source: str = "<anchors.npz>") -> Anchors:
    """Return anchor id -> (x, y, z) metres from a UTIL ``anchor_constN.npz`` (row i = id i)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            if "an_pos" not in npz.files:
                raise ImportFormatError(
                    f"{source}: no 'an_pos' array (it holds {', '.join(npz.files) or 'nothing'})"
                )
            pos = np.asarray(npz["an_pos"])
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise ImportFormatError(f"{source}: not a readable .npz file ({err})") from None
    if pos.ndim != 2 or pos.shape[1] != 3 or not 0 < pos.shape[0] <= 256:
        raise ImportFormatError(f"{source}: an_pos must be (N, 3) with 1 <= N <= 256, "
                                f"got shape {pos.shape}")
    if pos.dtype.kind not in "iuf" or not np.all(np.isfinite(pos)):
        raise ImportFormatError(f"{source}: an_pos must hold finite numbers")
    return {i: (float(x), float(y), float(z)) for i, (x, y, z) in enumerate(pos.astype(float))}


def read_anchors(path: str | Path) -> Anchors:
    """Return the anchor positions in ``path``: a YAML, a UTIL survey text or a UTIL .npz."""
    p = Path(path)
    data = read_input(p)
    if data.startswith(_NPZ_MAGIC) or p.suffix.lower() == ".npz":
        return parse_anchor_npz(data, str(p))
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ImportFormatError(f"{p}: not a text anchor file ({err.reason} at byte "
                                f"{err.start})") from None
    if p.suffix.lower() in (".txt", ".csv") or any(
        _UTIL_POSITION.match(line) for line in text.splitlines()
    ):
        return parse_util_survey(text, str(p))
    return parse_anchor_positions(text, str(p))
