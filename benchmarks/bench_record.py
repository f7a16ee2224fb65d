"""Benchmark: uwb-record on 8 gateways driven by ``uwb-sim --serve-pty`` at ~50k lines/s in total.

A scenario of 7 anchors + 1 sync node and 15 tags at 50 Hz (about 5.1k lines/s)
is played at --speed 10: 600 s of session in 60 s of wall time. The benchmark
simulates the same (seeded) scenario itself to know exactly what uwb-sim sends,
then compares per gateway what uwb-record wrote: raw bytes (SHA-256) and lines.
The recorder's CPU use is sampled with psutil once a second over the span of
host receive times in its log.

Run: python benchmarks/bench_record.py [--stream-s 600] [--speed 10] [--tags 15]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import psutil

from workbench.logformat.reader import iter_raw, read_log
from workbench.model.events import Reject
from workbench.sim.scenario import load_scenario
from workbench.sim.session import deliver_world
from workbench.sim.world import simulate

BIN = Path(sys.executable).parent


def scenario_text(stream_s: float, n_tags: int, rate_hz: float) -> str:
    """Return a scenario with 8 gateways (A1..A7, S0) in a 20 x 20 m hall and circling tags."""
    out = [f"seed = 7\nduration_s = {stream_s}",
           '[survey]\nversion = 1\nname = "bench-hall"\nframe = "hall"\ndimensions = 3']
    corners = [(0, 0), (20, 0), (20, 20), (0, 20), (10, 0), (20, 10), (10, 20)]
    for i, (x, y) in enumerate(corners):
        out.append(f'[[survey.node]]\nid = "A{i + 1}"\nrole = "anchor"\n'
                   f"position_m = [{x}, {y}, {0.5 if i % 2 else 3.0}]")
    out.append('[[survey.node]]\nid = "S0"\nrole = "sync"\nposition_m = [10.0, 10.0, 3.5]')
    out.append('[protocol]\nkind = "tdoa-periodic"\nsync_interval_ms = 100\n'
               f"range_delay_ms = 1.0\nslot_ms = 1.5\nrate_hz = {rate_hz}")
    # The host reads every 100 ms of session time: every 10 ms of wall time at speed 10.
    out.append("[link]\nread_interval_ms = 100")
    for j in range(n_tags):
        out.append(f'[[tag]]\nid = "T{j + 1}"\ntrajectory = "circle"\n'
                   f"center_m = [10.0, 10.0, {1.0 + 0.05 * j}]\nradius_m = {2.0 + 0.4 * j}\n"
                   f"period_s = {20.0 + j}")
    return "\n\n".join(out) + "\n"


@dataclass(frozen=True)
class Sent:
    """What uwb-sim sends on one gateway: whole lines, bytes and their SHA-256."""

    lines: int
    n_bytes: int
    sha256: str


def _expected(scen: Path) -> dict[str, Sent]:
    """Return per gateway what the seeded scenario delivers (the same world uwb-sim builds)."""
    streams = deliver_world(simulate(load_scenario(scen)))
    return {gw: Sent(s.n_lines, s.n_bytes, hashlib.sha256(s.payload()).hexdigest())
            for gw, s in streams.items()}


def _start_sim(
    scen: Path, links: Path, speed: float
) -> tuple[subprocess.Popen[str], dict[str, str]]:
    sim = subprocess.Popen(
        [str(BIN / "uwb-sim"), str(scen), "--serve-pty", "--speed", str(speed),
         "--link-dir", str(links)], stdout=subprocess.PIPE, text=True)
    urls: dict[str, str] = {}
    assert sim.stdout is not None
    for line in sim.stdout:
        parts = line.split()
        if len(parts) == 2 and parts[1].startswith(str(links)):
            urls[parts[0]] = parts[1]
            if len(urls) == 8:
                break
    if len(urls) != 8:
        raise SystemExit(f"uwb-sim did not offer 8 ports (rc {sim.wait()})")
    return sim, urls


class CpuSampler:
    """CPU seconds of a process sampled over time; mean and peak percent of one core."""

    def __init__(self, pid: int) -> None:
        self.proc = psutil.Process(pid)
        self.samples: list[tuple[float, float]] = []  # (time.time() s, cpu s)

    def sample(self) -> None:
        """Add one sample; ignored once the process is gone."""
        try:
            t = self.proc.cpu_times()
        except psutil.Error:
            return
        self.samples.append((time.time(), t.user + t.system))

    def figures(self, t0_s: float, t1_s: float) -> tuple[float, float]:
        """Return (mean, peak over 1 s) CPU use in percent of one core within [t0_s, t1_s]."""
        inside = [x for x in self.samples if t0_s <= x[0] <= t1_s] or self.samples
        (w0, c0), (w1, c1) = inside[0], inside[-1]
        steps = [(b[1] - a[1]) / (b[0] - a[0]) for a, b in pairwise(inside)] or [0.0]
        return 100 * (c1 - c0) / max(w1 - w0, 1e-9), 100 * max(steps)


def _recorded(path: Path) -> tuple[dict[str, tuple[int, str]], float, float]:
    """Return gateway -> (bytes, sha256) of the raw channels, and the first/last receive time, s."""
    acc: dict[str, tuple[int, Any]] = {}
    t_first, t_last = None, 0
    for chunk in iter_raw(path):
        n, h = acc.setdefault(chunk.gateway, (0, hashlib.sha256()))
        h.update(chunk.data)
        acc[chunk.gateway] = (n + len(chunk.data), h)
        t_first = chunk.t_ns if t_first is None else min(t_first, chunk.t_ns)
        t_last = max(t_last, chunk.t_ns)
    digests = {gw: (n, h.hexdigest()) for gw, (n, h) in acc.items()}
    return digests, (t_first or 0) / 1e9, t_last / 1e9


def _final_counts(path: Path) -> dict[str, dict[str, Any]]:
    status = read_log(path, tables={"status"}).status
    last = status.groupby("gateway", observed=True).tail(1)
    return {str(r["gateway"]): r for r in last.to_dict("records")}


def _record(out: Path, sim: subprocess.Popen[str], urls: dict[str, str]) -> dict[str, Any]:
    cmd = [str(BIN / "uwb-record"), "--out", str(out), "--quiet"]
    for gw, url in urls.items():
        cmd += ["--port", f"{gw}={url}"]
    rec = subprocess.Popen(cmd)
    rec_cpu, sim_cpu = CpuSampler(rec.pid), CpuSampler(sim.pid)
    peak_rss = 0
    while sim.poll() is None:
        rec_cpu.sample()
        sim_cpu.sample()
        peak_rss = max(peak_rss, psutil.Process(rec.pid).memory_info().rss)
        time.sleep(1.0)
    rec.send_signal(signal.SIGTERM)
    rc = rec.wait(timeout=300)
    return {"rc": rc, "rec_cpu": rec_cpu, "sim_cpu": sim_cpu, "rss_mb": peak_rss / 2**20}


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stream-s", type=float, default=600.0, help="session length, s")
    ap.add_argument("--speed", type=float, default=10.0, help="playback speed")
    ap.add_argument("--tags", type=int, default=15)
    ap.add_argument("--rate", type=float, default=50.0, help="RANGE rate per tag, Hz")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        scen = tmp / "bench.toml"
        scen.write_text(scenario_text(args.stream_s, args.tags, args.rate))
        t0 = time.monotonic()
        sent = _expected(scen)
        print(f"simulated {args.stream_s:g} s of session in {time.monotonic() - t0:.0f} s")
        sim, urls = _start_sim(scen, tmp / "links", args.speed)
        run = _record(tmp / "rec.mcap", sim, urls)
        got, t_first, t_last = _recorded(tmp / "rec.mcap")
        counts = _final_counts(tmp / "rec.mcap")
    _report(args, sent, got, counts, run, t_first, t_last)


def _report(args: argparse.Namespace, sent: dict[str, Sent], got: dict[str, tuple[int, str]],
            counts: dict[str, dict[str, Any]], run: dict[str, Any], t0: float, t1: float) -> None:
    span = t1 - t0
    lines_sent = sum(s.lines for s in sent.values())
    pieces = {gw: int(c["lines_ok"] + c["duplicates"]) + sum(int(c[r.value]) for r in Reject)
              for gw, c in counts.items()}
    print(f"8 gateways, recording span {span:.1f} s wall at speed {args.speed:g}: "
          f"{lines_sent / span:.0f} lines/s in total")
    print(f"lines sent {lines_sent}  recorded {sum(pieces.values())}  "
          f"lost {lines_sent - sum(pieces.values())}")
    for gw in sorted(sent):
        s = sent[gw]
        same = "identical" if got.get(gw) == (s.n_bytes, s.sha256) else f"DIFFERENT {got.get(gw)}"
        print(f"  {gw}: {s.n_bytes} bytes, {s.lines} lines sent, {pieces.get(gw, 0)} recorded "
              f"({int(counts[gw]['lines_ok'])} accepted), raw bytes {same}")
    rec_mean, rec_peak = run["rec_cpu"].figures(t0, t1)
    sim_mean, _ = run["sim_cpu"].figures(t0, t1)
    print(f"recorder CPU {rec_mean:.0f}% of one core (peak {rec_peak:.0f}% over 1 s), "
          f"peak RSS {run['rss_mb']:.0f} MiB, exit status {run['rc']}")
    print(f"uwb-sim playback CPU {sim_mean:.0f}% of one core; "
          f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
