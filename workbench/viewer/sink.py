"""Rerun output of replays: to an .rrd file, a running viewer, or a spawned one (docs/rerun.md).

``log_replay`` is the library entry point; ``add_rerun_arguments`` and ``run_sinks`` are
what ``uwb-replay`` calls. What is logged is built by :mod:`workbench.viewer.entities`
and laid out by :mod:`workbench.viewer.blueprint`; these three are the only modules that
talk to Rerun.
"""

from __future__ import annotations

import hashlib
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import pandas as pd
import rerun as rr

from workbench.model.errors import WorkbenchError
from workbench.model.survey import Survey
from workbench.viewer import blueprint as bp
from workbench.viewer.allan import allan_frame, allan_items
from workbench.viewer.columns import Item
from workbench.viewer.entities import method_items, survey_items
from workbench.viewer.options import DEFAULT_CONNECT_URL, DEFAULT_THIN_HYPERBOLAE_MAX
from workbench.viewer.series import gateway_items
from workbench.viewer.trace import MethodTrace, sync_map, trace_of
from workbench.viewer.tracks import track_items

log = logging.getLogger(__name__)

APP_ID = "uwb-workbench"
#: The headless viewer's start-up notices stay on screen about this long, s.
_NOTICE_S = 6.0
_FLUSH_TIMEOUT_S = 120.0
_NAMESPACE = uuid.UUID("5b0f3c2e-8a61-4d8e-9f0e-2f6d1c7a9b41")


class RerunSinkError(WorkbenchError):
    """A Rerun sink cannot be opened or written (no display, no viewer listening, bad path)."""


@dataclass(frozen=True, slots=True)
class SinkReport:
    """What was written: where to, under which recording id, and how much.

    ``fixes_logged`` counts fixes per method (always the whole estimates table);
    ``hyperbola_step`` is the thinning step per method (1: every fix has its
    hyperbolae or range circles; k: every k-th fix of each tag).
    """

    recording_id: str
    rrd_path: Path | None
    connect_url: str | None
    spawned: bool
    methods: tuple[str, ...]
    fixes_logged: dict[str, int]
    hyperbola_step: dict[str, int]
    entities: int
    elapsed_s: float


# --------------------------------------------------------------------------- the recording


def log_replay(
    results: Sequence[Any] | Any,
    log_: Any,
    *,
    rrd_path: str | Path | None = None,
    connect_url: str | None = None,
    spawn: bool = False,
    recording_id: str | None = None,
    thin_hyperbolae_max: int | None = DEFAULT_THIN_HYPERBOLAE_MAX,
) -> SinkReport:
    """Return what was logged after sending replays of one log to an .rrd file and/or viewers.

    ``results``: one ReplayResult (or :class:`MethodTrace`) or several, each logged
    under its own entity root ``/METHOD``. ``log_``: the replayed log (its survey,
    gateway status, and table times for the recording id). ``thin_hyperbolae_max``:
    at most this many fixes per tag get hyperbolae (None: every fix); fixes,
    ellipses and series are never thinned. Raises RerunSinkError when a sink
    cannot be opened.
    """
    started = time.perf_counter()
    traces = _traces(results)
    survey = traces[0].survey or getattr(log_, "survey", None)
    if survey is None:
        raise RerunSinkError("neither the replay nor the log has a survey to draw a floor plan")
    methods = tuple(t.method for t in traces)
    items, steps = _items(traces, log_, survey, thin_hyperbolae_max)
    rid = recording_id or recording_id_for(log_, methods, survey)
    path = Path(rrd_path) if rrd_path is not None else None
    rec = rr.RecordingStream(APP_ID, recording_id=rid, send_properties=False)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    blueprint = bp.build_blueprint(_layout(items, survey))
    url = _open_sinks(rec, path, connect_url, spawn, blueprint)
    try:
        _write(rec, items, traces, methods)
    finally:
        rec.disconnect()
    fixes = {t.method: len(t.estimates) for t in traces}
    report = SinkReport(rid, path, url, spawn, methods, fixes, steps, len(items),
                        time.perf_counter() - started)
    log.info("rerun: %d entities of %s in %.2f s", len(items), ", ".join(methods),
             report.elapsed_s)
    return report


def _traces(results: Any) -> list[MethodTrace]:
    """Return the traces of one result or a sequence of them; method names must be unique."""
    seq = list(results) if isinstance(results, (list, tuple)) else [results]
    if not seq:
        raise RerunSinkError("nothing to log: no replay results")
    traces = [trace_of(r) for r in seq]
    names = [t.method for t in traces]
    if len(set(names)) != len(names):
        raise RerunSinkError(f"each method may be logged once, got {names}")
    return traces


def _items(traces: list[MethodTrace], log_: Any, survey: Survey,
           thin_max: int | None) -> tuple[list[Item], dict[str, int]]:
    """Return every entity to send (survey, each method, gateways) and each method's step."""
    items = survey_items(survey)
    steps: dict[str, int] = {}
    for k, tr in enumerate(traces):
        more, steps[tr.method] = method_items(tr, k, tr.survey or survey, thin_max)
        items += more + track_items(tr, k)
    items += gateway_items(getattr(log_, "status", None), sync_map(traces[0].clock))
    items += allan_items(allan_frame(log_, survey))
    return items, steps


def _layout(items: list[Item], survey: Survey) -> bp.Layout:
    """Return the layout listing every item's panel, with the survey's bounds (+1.5 m)."""
    lo, hi = survey.bounds_m(1.5)
    layout = bp.Layout(bounds_m=(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])))
    for item in items:
        if item.panel is not None:
            layout.add(item.panel, item.path)
        if item.accumulate:
            layout.accumulate.append(item.path)
    return layout


def _write(rec: rr.RecordingStream, items: list[Item], traces: list[MethodTrace],
           methods: tuple[str, ...]) -> None:
    """Send the recording's name and start, then every item; a stuck flush is an error."""
    rec.send_recording_name(f"replay {', '.join(methods)}")
    starts = [int(t.estimates["t_ns"].min()) for t in traces if len(t.estimates)]
    if starts:
        rec.send_recording_start_time_nanos(min(starts))
    for item in items:
        item.send(rec)
    try:
        rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
    except RuntimeError as err:
        raise RerunSinkError(f"rerun could not deliver the recording: {err}") from err


def recording_id_for(log_: Any, methods: Sequence[str], survey: Survey | None = None) -> str:
    """Return a recording id fixed by the log's content and the methods (a UUID5).

    Hashes the survey and the time columns of the log's tables, so the same file
    gives the same id wherever it lies, and any other log a different one.
    """
    h = hashlib.sha256()
    survey = survey or getattr(log_, "survey", None)
    if survey is not None:
        h.update(survey.to_toml().encode())
    for name in ("rx", "tx", "boot", "hb", "truth", "ranges", "tdoa", "status", "rejects"):
        table = getattr(log_, name, None)
        if isinstance(table, pd.DataFrame) and "t_ns" in table:
            h.update(f"{name}:{len(table)}".encode())
            h.update(np.ascontiguousarray(table["t_ns"].to_numpy(np.int64)).tobytes())
    h.update("|".join(methods).encode())
    return str(uuid.uuid5(_NAMESPACE, h.hexdigest()))


# --------------------------------------------------------------------------- sinks


def _has_display() -> bool:
    """Return whether a local viewer window could open (always assumed off Linux)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _check_listening(url: str, timeout_s: float = 1.0) -> None:
    """Raise RerunSinkError unless something accepts TCP connections at the URL's host:port."""
    parsed = urlparse(url)
    if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or parsed.path != "/proxy":
        raise RerunSinkError(f"--connect URL {url!r} must look like rerun+http://HOST:PORT/proxy")
    host = parsed.hostname or "127.0.0.1"
    port = parsed.port or (443 if parsed.scheme == "rerun+https" else 9876)
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as err:
        raise RerunSinkError(
            f"no Rerun viewer listens at {url} ({err.strerror or err}); "
            "start one with `rerun` or write a file with --rrd") from err


def _open_sinks(rec: rr.RecordingStream, rrd_path: Path | None, connect_url: str | None,
                spawn: bool, blueprint: Any) -> str | None:
    """Return the viewer URL streamed to (None: file only) after attaching every sink."""
    urls: list[str] = []
    if spawn:
        if not _has_display():
            raise RerunSinkError(
                "--spawn needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set; "
                "write a file with --rrd and open it elsewhere, or --connect to a running viewer")
        rec.spawn(connect=False)
        urls.append(DEFAULT_CONNECT_URL)
    if connect_url is not None and connect_url not in urls:
        _check_listening(connect_url)
        urls.append(connect_url)
    sinks: list[Any] = [rr.GrpcSink(u) for u in urls]
    if rrd_path is not None:
        if not rrd_path.parent.is_dir():
            raise RerunSinkError(f"cannot write {rrd_path}: {rrd_path.parent} is not a directory")
        sinks.append(rr.FileSink(str(rrd_path)))
    if not sinks:
        raise RerunSinkError("no Rerun sink: give an .rrd path, a viewer URL, or spawn a viewer")
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    return urls[-1] if urls else None


# --------------------------------------------------------------------------- CLI helpers


# --------------------------------------------------------------------------- headless viewer


def rerun_binary() -> Path:
    """Return the bundled ``rerun`` executable (the venv's ``rerun`` script only wraps it)."""
    import rerun_cli

    name = "rerun.exe" if sys.platform.startswith("win") else "rerun"
    exe = Path(rerun_cli.__file__).parent / name
    if not exe.exists():
        raise RerunSinkError(f"the rerun viewer binary is missing at {exe}; reinstall rerun-sdk")
    return exe


def _free_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def save_screenshot(rrd_path: str | Path, png_path: str | Path, *, window_size: str = "1200x700",
                    at_fraction: float = 1.0, timeout_s: float = 60.0) -> Path:
    """Return ``png_path`` after rendering the recording in a headless viewer.

    Starts ``rerun --headless`` on a free loopback port, opens the file, waits until
    it has loaded, puts the time cursor at ``at_fraction`` of the log-time range
    (1.0: the end, so the floor plan shows the whole track), and saves the frame
    once two consecutive renders agree. Needs a Vulkan driver (Mesa's
    ``mesa-vulkan-drivers`` on a machine without a GPU). The viewer is always stopped.
    """
    from rerun.experimental import ViewerClient

    port = _free_port()
    args = [str(rerun_binary()), "--headless", "--bind", "127.0.0.1", "--port", str(port),
            "--window-size", window_size, "--hide-welcome-screen"]
    errors = tempfile.TemporaryFile()  # a pipe nobody reads would stall the chatty viewer
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=errors,
                            start_new_session=True)
    started = time.monotonic()
    try:
        _wait_listening(port, proc, errors, timeout_s)
        viewer = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
        viewer.open(str(Path(rrd_path).resolve()))
        _seek(viewer, at_fraction, time.monotonic() + timeout_s)
        Path(png_path).write_bytes(_settled_frame(viewer, not_before=started + _NOTICE_S))
        return Path(png_path)
    finally:
        _stop(proc)
        errors.close()


def _wait_listening(port: int, proc: subprocess.Popen[bytes], errors: Any,
                    timeout_s: float) -> None:
    """Return once the viewer accepts connections; raise RerunSinkError if it died or stalled."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            errors.seek(0)
            lines = errors.read().decode(errors="replace").strip().splitlines()
            why = lines[-1] if lines else f"exit status {proc.returncode}"
            raise RerunSinkError(f"the headless viewer exited: {why} "
                                 "(a machine without a GPU needs mesa-vulkan-drivers)")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    raise RerunSinkError(f"the headless viewer did not listen on port {port} in {timeout_s:g} s")


def _seek(viewer: Any, at_fraction: float, deadline: float) -> None:
    """Wait until the viewer has the recording's log-time range, then move the cursor into it."""
    while time.monotonic() < deadline:
        state = viewer.get_state()
        lines = [t for r in state.recordings for t in r.timelines if t.name == bp.LOG_TIME]
        if lines and not state.loading:
            start, end = lines[0].start, lines[0].end
            t = int(start + min(max(at_fraction, 0.0), 1.0) * (end - start))
            viewer.set_time(bp.LOG_TIME, timestamp=np.datetime64(t, "ns"), play_state="paused")
            return
        time.sleep(0.2)
    raise RerunSinkError("the headless viewer did not finish loading the recording in time")


def _settled_frame(viewer: Any, not_before: float, tries: int = 20) -> bytes:
    """Return a rendered frame once it equals the previous one (lazy chunks have arrived).

    Waits until ``not_before`` (monotonic s) first, so the viewer's start-up notices have faded.
    """
    time.sleep(max(0.0, not_before - time.monotonic()))
    previous = viewer.take_screenshot()
    for _ in range(tries):
        time.sleep(0.5)
        frame = viewer.take_screenshot()
        if frame == previous:
            break
        previous = frame
    return bytes(previous)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """Stop the viewer process group this module started, forcefully after 5 s."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
