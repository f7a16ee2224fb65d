"""Benchmark: live localisation latency, from a RANGE line's arrival at the recorder to its fix
being published, and to its arrival at an MQTT subscriber, with 8 gateways and 10 tags at 50 Hz.

The scenario of bench_record.py (7 anchors + 1 sync node, one gateway each) with 10 tags
at 50 Hz is played in real time (--speed 1: the recorder's host clock must run with the
devices' clocks) on ptys, serial reads every 10 ms. ``uwb-record --live tdoa-kf --mqtt``
records it and publishes each fix to an amqtt broker started here; a subscriber stamps
each message on arrival. The headline is the issue's measure, from the recorder's summary:
arrival -> published = the live process's ``publish()`` of a fix - the host time of the
frame's first report (the read that brought its first RANGE line in); beside it the
subscriber's (arrival at the subscriber - the same first report). Also printed: where a
fix's time goes (the recorder's stage line, workbench/replay/live_stages.py), the CPU of
the recorder and of its child process (the live process; psutil, sampled once a second),
the load average, and whether every byte sent is in the log. ``--code DIR`` runs the
recorder of another checkout (e.g. a worktree of an older commit) on the same session.

Run: python benchmarks/bench_live_latency.py [--seconds 30] [--tags 10] [--rate 50]
     [--config VARIANT.toml] [--code DIR]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_record import scenario_text  # noqa: E402

from tests.support.broker import Subscriber, running_broker  # noqa: E402
from workbench.logformat.reader import iter_raw  # noqa: E402
from workbench.sim.pty import serve_pty  # noqa: E402
from workbench.sim.scenario import parse_scenario  # noqa: E402
from workbench.sim.session import deliver_world  # noqa: E402
from workbench.sim.world import simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--tags", type=int, default=10)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--method", default="tdoa-kf")
    ap.add_argument("--config", type=Path, help="a variant for the live method (e.g. a shorter "
                    "[epochs] frame_gap_ms)")
    ap.add_argument("--code", type=Path, help="run the recorder of this checkout instead")
    args = ap.parse_args()
    env, cwd = dict(os.environ), None
    if args.code is not None:  # python -m puts the working directory first on the path
        cwd = str(args.code.resolve())
        env["PYTHONPATH"] = cwd
    load0 = os.getloadavg()[0]
    text = scenario_text(args.seconds, args.tags, args.rate).replace(
        "read_interval_ms = 100", "read_interval_ms = 10")
    sc = parse_scenario(text)
    print(f"simulating {args.seconds:.0f} s: 8 gateways, {args.tags} tags at {args.rate:.0f} Hz")
    streams = deliver_world(simulate(sc))
    with tempfile.TemporaryDirectory() as tmp_s, running_broker(Path(tmp_s)) as broker:
        tmp = Path(tmp_s)
        survey = tmp / "site.toml"
        survey.write_text(sc.survey.to_toml(), encoding="utf-8")
        out = tmp / "live.mcap"
        arrivals: list[tuple[int, int]] = []
        sub = Subscriber(broker.port, "uwb/#")
        sub.wait_subscribed()
        original = sub._on_message

        def stamped(client: object, userdata: object, msg: object) -> None:
            original(client, userdata, msg)  # type: ignore[arg-type]
            arrivals.append((time.time_ns(), sub.messages[-1][1]["t_ns"]))

        sub._client.on_message = stamped
        procs: list[subprocess.Popen[str]] = []
        cpu: list[float] = []
        child_cpu: list[float] = []
        own_cpu: list[float] = []  # this process: the ptys' server, the broker, the subscriber
        children: dict[int, psutil.Process] = {}
        hold, stop = threading.Event(), threading.Event()

        def ready(urls: dict[str, str]) -> None:
            cmd = [sys.executable, "-m", "workbench.cli.record", "--out", str(out),
                   "--survey", str(survey), "--live", args.method, "--mqtt", broker.url]
            if args.config is not None:
                cmd += ["--config", str(args.config.resolve())]
            for gw, url in urls.items():
                cmd += ["--port", f"{gw}={url}"]
            procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          text=True, env=env, cwd=cwd))

        def played(_report: object) -> None:
            procs[0].send_signal(2)
            procs[0].wait(timeout=120)
            hold.set()

        server = threading.Thread(target=lambda: serve_pty(
            streams, speed=1.0, on_ready=ready, on_played=played, hold=hold, stop=stop))
        server.start()
        while not procs:
            time.sleep(0.01)
        ps, me = psutil.Process(procs[0].pid), psutil.Process()
        ps.cpu_percent(None)
        me.cpu_percent(None)
        while server.is_alive():
            time.sleep(1.0)
            try:
                own_cpu.append(me.cpu_percent(None))
                cpu.append(ps.cpu_percent(None))
                child_cpu.append(_children_cpu(ps, children))
            except psutil.NoSuchProcess:
                break
        server.join()
        stdout, stderr = procs[0].communicate()
        time.sleep(0.5)
        sub.close()
        lost = {gw: len(s.payload()) - sum(len(c.data) for c in iter_raw(out, gw))
                for gw, s in streams.items()}
    lat = np.array([(a - t) * 1e-6 for a, t in arrivals])
    print(f"recorder {args.code or 'of this checkout'}; load average {load0:.1f} -> "
          f"{os.getloadavg()[0]:.1f}")
    print(f"recorder exit status {procs[0].returncode}; bytes missing from the log per gateway: "
          f"{sum(lost.values())} ({'none lost' if not any(lost.values()) else lost})")
    published = re.search(r"first report -> published\): p50 (\d+) ms, p99 (\d+) ms, "
                          r"max (\d+) ms", stdout)
    sub_text = (f"p50 {np.percentile(lat, 50):.0f}, p99 {np.percentile(lat, 99):.0f}, "
                f"max {lat.max():.0f} ms ({len(lat)} fixes)" if len(lat) else "no fix received")
    if published:
        p50, p99, top = published.groups()
        print(f"arrival -> published: p50 {p50} ms, p99 {p99} ms, max {top} ms "
              f"(goal: p99 <= 20 ms); -> subscriber: {sub_text}")
    else:
        print(f"arrival -> published: not in the recorder's summary; -> subscriber: {sub_text}")
    if cpu:
        print(f"CPU, % of one core (mean / max): recorder {np.mean(cpu):.0f} / "
              f"{np.max(cpu):.0f}, live process {np.mean(child_cpu[1:] or [0.0]):.0f} / "
              f"{np.max(child_cpu[1:] or [0.0]):.0f}; this benchmark (simulated gateways, "
              f"broker, subscriber) {np.mean(own_cpu):.0f} / {np.max(own_cpu):.0f}")
    print("recorder summary:", *[ln for ln in stdout.splitlines() if ln.startswith("live")],
          sep="\n  ")
    if stderr.strip():
        print("recorder stderr:", stderr.strip().splitlines()[-1])


def _children_cpu(ps: psutil.Process, seen: dict[int, psutil.Process]) -> float:
    """Return the CPU of ``ps``'s child processes since the last call, % of one core
    (a child first seen now counts from the next call)."""
    total = 0.0
    for child in ps.children():
        if child.pid not in seen:
            seen[child.pid] = child
            child.cpu_percent(None)
            continue
        try:
            total += seen[child.pid].cpu_percent(None)
        except psutil.NoSuchProcess:
            pass
    return total


if __name__ == "__main__":
    main()
