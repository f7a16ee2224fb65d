"""``uwb-sim``: run a scenario into an MCAP log and/or play it on pseudo-terminals.

    uwb-sim scenario.toml --out session.mcap
    uwb-sim scenario.toml --serve-pty [--speed 10] [--link-dir DIR]
    uwb-sim scenario.toml --survey-out site.toml   (with either, or alone)

Thin: parse arguments, call the library, map known errors to ``error: ...``
and a non-zero exit status.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.cli.guard import guarded
from workbench.model.errors import WorkbenchError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uwb-sim", description="Simulate a DW1000 UWB session.")
    p.add_argument("scenario", type=Path, help="scenario TOML file (docs/simulator.md)")
    p.add_argument("--out", type=Path, help="write the session log (MCAP) here")
    p.add_argument(
        "--serve-pty",
        action="store_true",
        help="play every gateway's stream on its own pseudo-terminal in real time",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="playback speed for --serve-pty (session seconds per second)",
    )
    p.add_argument("--link-dir", type=Path, help="directory for the per-gateway pty symlinks")
    p.add_argument("--survey-out", type=Path, metavar="SITE.toml",
                   help="write the scenario's site survey here (for uwb-record --survey, "
                        "--live and uwb-replay --survey)")
    return p


def _print_ports(urls: dict[str, str]) -> None:
    for gateway, url in urls.items():
        print(f"{gateway} {url}", flush=True)


def run_cli(args: argparse.Namespace) -> int:
    """Return the exit status after doing what the parsed arguments ask."""
    if args.out is None and not args.serve_pty and args.survey_out is None:
        raise WorkbenchError("nothing to do: give --out FILE, --serve-pty and/or --survey-out")
    if not args.speed > 0:
        raise WorkbenchError(f"--speed {args.speed} must be > 0")
    from workbench.sim.scenario import load_scenario
    from workbench.sim.session import deliver_world, write_log
    from workbench.sim.world import simulate

    scenario = load_scenario(args.scenario)
    if args.survey_out is not None:
        try:
            args.survey_out.write_text(scenario.survey.to_toml(), encoding="utf-8")
        except OSError as err:
            raise WorkbenchError(f"cannot write {args.survey_out}: {err.strerror}") from None
        print(f"wrote {args.survey_out}: the site survey of {len(scenario.survey.anchors)} "
              "anchors", flush=True)
        if args.out is None and not args.serve_pty:
            return 0
    world = simulate(scenario)
    streams = deliver_world(world)
    if args.out is not None:
        s = write_log(args.out, world, streams)
        print(
            f"wrote {s.path}: {s.duration_s:g} s, {s.gateways} gateways, {s.lines} lines, "
            f"{s.truth_rows} truth rows, {s.file_bytes} bytes"
        )
    if args.serve_pty:
        from workbench.sim.pty import serve_pty  # only when asked: it owns terminals

        report = serve_pty(streams, speed=args.speed, link_dir=args.link_dir, on_ready=_print_ports)
        written = sum(g.bytes_written for g in report.gateways.values())
        print(f"played {len(report.gateways)} gateways, {written} bytes in {report.wall_s:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``uwb-sim``; returns the process exit status."""
    args = _parser().parse_args(argv)
    return guarded(lambda: run_cli(args))


if __name__ == "__main__":
    sys.exit(main())
