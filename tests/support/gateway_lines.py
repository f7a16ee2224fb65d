"""Test support: synthetic gateway lines with known truth, and a serve -> record harness."""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from workbench.gateway.codec import format_payload
from workbench.sim.link import GatewayStream, LinkConfig, deliver
from workbench.sim.pty import ServeReport, Transport, serve_pty

START_NS = 1_700_000_000_000_000_000
RECORDER = [sys.executable, "-m", "workbench.cli.record"]

#: Lines a node emits that its gateway must reject, by the class they must be counted in.
FOREIGN = {
    "bad_version": lambda k: format_payload("A9", 60000 + k, "HB", ["1", "20.0", "0", "0"], "2"),
    "unknown_kind": lambda k: format_payload("A9", 60000 + k, "LOG", ["hello"]),
    "bad_field": lambda k: format_payload("A9", 60000 + k, "TX", ["SYNC", "*", "7", "XYZ"]),
    "too_long": lambda k: format_payload("A9", 60000 + k, "HB", ["1" * 300, "", "", ""]),
}


@dataclass(frozen=True)
class NodeLines:
    """One node's lines with the truth: class per line, boot run and position in that run."""

    node: str
    t_ns: np.ndarray
    lines: list[bytes]
    cls: np.ndarray  # "ok" or a FOREIGN key
    run: np.ndarray  # boot run of an ok line (0, 1, ...), -1 for foreign lines
    pos: np.ndarray  # position in its run (the BOOT line is 0 and lseq == pos), -1 foreign


def _ok_line(node: str, lseq: int, k: int) -> bytes:
    if lseq == 0:
        return format_payload(node, 0, "BOOT", ["fw1.0", "anchor", "16436"])
    if k % 3 == 0:
        return format_payload(node, lseq, "HB", [str(k), "31.5", str(k), "0"])
    if k % 3 == 1:
        return format_payload(node, lseq, "TX", ["SYNC", "*", str(k % 256), f"{k * 977:010X}"])
    return format_payload(node, lseq, "RX", ["RANGE", "T1", str(k % 256), f"{k * 911:010X}",
                                             "-80.5", "-81.0", "1.250"])


def node_lines(node: str, runs: tuple[int, ...], rate_hz: float, foreign_every: int = 0,
               t0_ns: int = START_NS) -> NodeLines:
    """Return the lines of a node that boots ``len(runs)`` times, ``runs[r]`` lines per run.

    Every ``foreign_every``-th line (0: none) is followed by one line of each
    FOREIGN class in turn. Lines are evenly spaced at ``rate_hz``.
    """
    rows: list[tuple[bytes, str, int, int]] = []  # line, class, run, position
    k = 0
    for r, n in enumerate(runs):
        for p in range(n):
            rows.append((_ok_line(node, p, k), "ok", r, p))
            k += 1
            if foreign_every and k % foreign_every == 0:
                name = list(FOREIGN)[(k // foreign_every) % len(FOREIGN)]
                rows.append((FOREIGN[name](k), name, -1, -1))
    t = t0_ns + np.arange(len(rows), dtype=np.int64) * round(1e9 / rate_hz)
    lines, cls, run, pos = zip(*rows, strict=True)
    return NodeLines(node, t, list(lines), np.array(cls), np.array(run), np.array(pos))


def expected_counts(nl: NodeLines, intact: np.ndarray) -> dict[str, int]:
    """Return the gateway counters the ingest must report, from which copies arrived intact.

    Derived from PROTOCOL.md's sequence rules: within a boot run, each maximal
    run of missing lines between received ones is one gap; after a reboot the
    sequence restarts (a received BOOT is a reboot; a lost BOOT makes the first
    received line a gap of its lseq lines); lines lost at the end of a run and
    before the first line heard are invisible.
    """
    ok = nl.cls == "ok"
    got = ok & (intact > 0)
    out = {"lines_ok": int(got.sum()), "duplicates": int((ok & (intact > 1)).sum())}
    for name in ("bad_version", "unknown_kind", "bad_field", "too_long"):
        out[name] = int(intact[nl.cls == name].sum())
    gaps = lost = reboots = 0
    heard = False
    for r in range(int(nl.run.max()) + 1):
        received = got[nl.run == r]  # ordered by position in the run
        idx = np.flatnonzero(received)
        if not idx.size:
            continue
        if heard:
            # The restart anchors the run: its lines before the first received one are a gap.
            span = np.concatenate(([True], received[: idx[-1] + 1]))
            reboots += int(received[0])
        else:
            span = received[idx[0] : idx[-1] + 1]
        heard = True
        missing = ~span
        gaps += int(np.count_nonzero(missing[1:] & ~missing[:-1]))
        lost += int(missing.sum())
    out.update(lseq_gaps=gaps, lines_lost=lost, reboots=reboots)
    return out


def stream_of(nl: NodeLines, cfg: LinkConfig, seed: int) -> GatewayStream:
    """Return the stream of ``nl`` over a link ``cfg`` (seeded)."""
    return deliver(nl.t_ns, nl.lines, cfg, np.random.default_rng(seed), start_ns=START_NS)


@dataclass
class Session:
    """What one serve -> uwb-record run produced."""

    out: Path
    report: ServeReport | None = None
    returncode: int | None = None
    stdout: str = ""
    stderr: str = ""
    killed_at_ns: int = 0
    extra: dict[str, object] = field(default_factory=dict)


def run_recording(
    streams: dict[str, GatewayStream],
    out: Path,
    *,
    transport: Transport = Transport.PTY,
    speed: float = 8.0,
    args: tuple[str, ...] = ("--quiet",),
    dump_dir: Path | None = None,
    kill_when: Callable[[Path], bool] | None = None,
    fsize_limit: int | None = None,
    timeout_s: float = 30.0,
) -> Session:
    """Return the session after serving ``streams`` to a ``uwb-record`` subprocess.

    Normally the recorder gets SIGTERM once every byte was read. With
    ``kill_when``, it gets SIGKILL as soon as ``kill_when(dump_dir)`` is true.
    """
    session = Session(out)
    procs: list[subprocess.Popen[str]] = []
    hold, stop = threading.Event(), threading.Event()

    def ready(urls: dict[str, str]) -> None:
        cmd = [*RECORDER, "--out", str(out), *args]
        for gw, url in urls.items():
            cmd += ["--port", f"{gw}={url}"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if fsize_limit is not None:
            # Writes past this size fail with EFBIG: a full disk, as the recorder sees it.
            resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (fsize_limit, fsize_limit))
        procs.append(proc)

    def played(_report: ServeReport) -> None:
        if kill_when is None and procs:
            # Ports stay open until the recorder is gone, so it sees no final disconnect.
            procs[0].send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                procs[0].wait(timeout=timeout_s)
        hold.set()

    result: dict[str, ServeReport] = {}
    server = threading.Thread(target=lambda: result.update(report=serve_pty(
        streams, speed=speed, on_ready=ready, on_played=played, hold=hold, stop=stop,
        transport=transport, dump_dir=dump_dir)))
    server.start()
    deadline = time.monotonic() + timeout_s
    try:
        _watch(procs, kill_when, dump_dir, session, deadline)
    finally:
        if procs:
            try:
                session.stdout, session.stderr = procs[0].communicate(
                    timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                procs[0].kill()
                session.stdout, session.stderr = procs[0].communicate()
            session.returncode = procs[0].returncode
        stop.set()
        server.join()
    session.report = result.get("report")
    return session


def _watch(procs: list[subprocess.Popen[str]], kill_when: Callable[[Path], bool] | None,
           dump_dir: Path | None, session: Session, deadline: float) -> None:
    """Wait for the recorder to exit, killing it with SIGKILL when ``kill_when`` says so."""
    while time.monotonic() < deadline:
        if procs and procs[0].poll() is not None:
            return
        if procs and kill_when is not None and dump_dir is not None and kill_when(dump_dir):
            session.killed_at_ns = time.time_ns()
            os.kill(procs[0].pid, signal.SIGKILL)
            procs[0].wait()
            return
        time.sleep(0.01)
