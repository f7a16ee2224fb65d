"""Benchmark: the live pipeline's cost per run, without the recorder: where a fix's time goes.

The session of bench_live_latency.py (8 gateways, 10 tags at 50 Hz, serial reads every 10 ms)
is simulated, and its reads are parsed and put into a :class:`LiveFeed` in host-time order
(with the quiet gateways' empty reads a live recorder reports); the :class:`LivePipeline`
runs once per ``--period-ms`` of session time, on one thread, with nothing else running.
Printed: per run, milliseconds to take the feed's window, to note its rows' stamps (the
stage trace, live_stages.py), to assemble the epochs, and for
the clock, measurement, solve and output stages (mean, and median / p99 over the runs); and
the latency the pipeline's own logic gives (session time of the run that publishes a fix -
host time of its first report).

``--encode`` adds the MQTT sink's encoding (``encode_fixes``, the messages' JSON) to the
publish stage, as the recorder's live process does it before queueing the messages.

Run: python benchmarks/bench_live_pipeline.py [--seconds 10] [--period-ms 10] [--config X] [--cpu]
     [--encode]
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_record import scenario_text  # noqa: E402

import workbench.pipelines.output as output  # noqa: E402
import workbench.replay.live as live  # noqa: E402
from workbench.gateway.ingest import Batch, GatewayIngest  # noqa: E402
from workbench.live.fixes import encode_fixes  # noqa: E402
from workbench.live.outputs import LiveOutputs  # noqa: E402
from workbench.model.sinks import SinkCounts  # noqa: E402
from workbench.replay.live_stages import stages_line  # noqa: E402
from workbench.sim.scenario import parse_scenario  # noqa: E402
from workbench.sim.session import deliver_world  # noqa: E402
from workbench.sim.world import simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--period-ms", type=float, default=10.0)
    ap.add_argument("--config", type=Path)
    ap.add_argument("--cpu", action="store_true",
                    help="time in this thread's CPU time, steadier than wall time under load")
    ap.add_argument("--encode", action="store_true",
                    help="encode each fix's MQTT message in the publish stage")
    args = ap.parse_args()
    clock = time.thread_time if args.cpu else time.perf_counter
    if args.cpu:  # the stages' timer too
        output.time = types.SimpleNamespace(perf_counter=time.thread_time)  # type: ignore[assignment]
    sc = parse_scenario(scenario_text(args.seconds, 10, 50.0).replace(
        "read_interval_ms = 100", "read_interval_ms = 10"))
    streams = deliver_world(simulate(sc))
    reads = sorted((t, gw, data) for gw, s in streams.items() for t, data in s.chunks)
    ingest = {gw: GatewayIngest(gw, gw) for gw in streams}
    feed = live.LiveFeed()
    sinks = [_EncodingSink()] if args.encode else []
    pipe = live.LivePipeline(sc.survey, ["tdoa-kf"], LiveOutputs(sinks), args.config)
    run = pipe.runs[0]
    session_ns = [0]
    live.time.time_ns = lambda: session_ns[0]  # type: ignore[attr-defined]  # publish: session time
    period = int(args.period_ms * 1e6)
    due = reads[0][0] + period
    cost: dict[str, list[float]] = {"window": [], "trace": [], "run": []}
    per_stage: dict[str, list[float]] = {}
    for t, gw, data in reads:
        while t >= due:
            session_ns[0] = due
            c0 = clock()
            tables, end = feed.window()
            c1 = clock()
            pipe.stages.note_window(tables["rx"], feed.stamps, due, due - period)
            c2 = clock()
            before = dict(run.timer.seconds)
            pipe.push(tables["rx"], tables["tx"], tables["boot"], end)
            cost["window"].append(c1 - c0)
            cost["trace"].append(c2 - c1)
            cost["run"].append(clock() - c2)
            for stage, total in run.timer.seconds.items():
                per_stage.setdefault(stage, [0.0] * (len(cost["run"]) - 1)).append(
                    total - before.get(stage, 0.0))
            for values in per_stage.values():  # a stage this run did not enter
                values += [0.0] * (len(cost["run"]) - len(values))
            due += period
        feed.put(ingest[gw].feed(t, data))
        for other in ingest:  # the others' reads found nothing until now
            if other != gw:
                feed.put(Batch(other, t, {}))
    lat = pipe.latency_ms()
    n = len(cost["run"])
    print(f"{args.seconds:.0f} s session, {n} runs (one per {args.period_ms:g} ms), "
          f"{len(lat)} fixes")
    for name, values in cost.items():
        ms = np.array(values) * 1e3
        print(f"  {name}: median {np.median(ms):.1f} ms, p99 {np.percentile(ms, 99):.1f} ms")
    print("  per run, ms: " + ", ".join(f"{k} {v / n * 1e3:.1f}"
                                        for k, v in run.timer.seconds.items()))
    print("  per run, median / p99 ms: " + ", ".join(
        f"{k} {np.median(v) * 1e3:.2f} / {np.percentile(v, 99) * 1e3:.2f}"
        for k, v in per_stage.items()))
    print(f"  latency of the pipeline's logic (session time): p50 {np.percentile(lat, 50):.0f} "
          f"ms, p99 {np.percentile(lat, 99):.0f} ms, max {lat.max():.0f} ms")
    print("  " + stages_line(pipe.stages.ms()).replace("live stages", "stages (session time)"))


class _EncodingSink:
    """A sink that encodes each fix's MQTT message (the JSON) and sends it nowhere."""

    name = "encode only"

    def __init__(self) -> None:
        self.sent = 0

    def offer(self, estimates: object) -> None:
        self.sent += len(encode_fixes(estimates))  # type: ignore[arg-type]

    def counts(self) -> SinkCounts:
        return SinkCounts(self.name, self.sent, 0, 0, True)

    def close(self, timeout_s: float) -> SinkCounts:
        return self.counts()


if __name__ == "__main__":
    main()
