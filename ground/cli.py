"""`swarmlink ground`: watch, steer and evaluate the swarm from the ground.

    swarmlink ground ENDPOINT [ENDPOINT ...] [--foxglove [HOST:PORT]] [--record ground.mcap]
                     [--duration-s T] [--refresh-s S] [--origin LAT,LON] [--plain]
    swarmlink ground ENDPOINT ... --pause | --resume | --handback | --land [--target SYS|all]
    swarmlink ground ENDPOINT ... --set NAME=VALUE [--set ...] [--target SYS|all]
    swarmlink ground report FILE --out DIR [--rate-hz 10] [--max-age-s 3] [--diameter-m 0.5]
                     [--arena-m SIDE]

ENDPOINT in pymavlink or MAVSDK spelling (ground/endpoints.py). With a command or `--set` the
tool discovers the companions, sends, prints each one's answer and exits (0 when every target
answered yes, 1 otherwise), unless `--duration-s` asks it to keep watching. Exit codes: 2 for a
usage error (a bad endpoint, an address that cannot be bound, bad arguments), 1 for a report
that cannot be made or a command not accepted.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ground.errors import GroundError

PROG = "swarmlink ground"
COMMAND_FLAGS = ("pause", "resume", "handback", "land")


def configure(parser: argparse.ArgumentParser) -> None:
    """`ground` takes either `report FILE ...` or endpoints: both are parsed in `run`."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("words", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def _live_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="watch and steer the swarm")
    p.add_argument("endpoints", nargs="+", help="MAVLink endpoints (udpin:0.0.0.0:14550, ...)")
    p.add_argument(
        "--foxglove", nargs="?", const="", default=None, metavar="HOST:PORT",
        help="serve a live Foxglove view (default 127.0.0.1:8765)",
    )  # fmt: skip
    p.add_argument("--record", type=Path, help="write everything seen to this MCAP")
    p.add_argument("--duration-s", type=float, default=0.0, help="stop after T s (0: never)")
    p.add_argument("--refresh-s", type=float, default=1.0, help="table redraw period (0: none)")
    p.add_argument("--plain", action="store_true", help="plain lines, no screen redraw")
    p.add_argument("--origin", help="LAT,LON origin of the shared frame for GPS positions")
    p.add_argument("--arena-m", type=float, help="arena side, drawn in the Foxglove scene")
    p.add_argument("--diameter-m", type=float, default=0.5, help="drone diameter (scene)")
    group = p.add_mutually_exclusive_group()
    for name in COMMAND_FLAGS:
        group.add_argument(f"--{name}", action="store_true", help=f"{name} the target companions")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set a companion parameter (e.g. SWL_SPEED=0.4)")  # fmt: skip
    p.add_argument("--target", default="all", help="system id of one companion, or all")
    p.add_argument("--discover-s", type=float, default=10.0, help="wait for companions up to T s")
    return p


def _report_parser() -> argparse.ArgumentParser:
    from ground import report

    p = argparse.ArgumentParser(prog=f"{PROG} report", description="evaluate a recorded flight")
    p.add_argument("record", type=Path, help="MCAP written by `swarmlink ground --record`")
    p.add_argument("--out", type=Path, required=True, help="directory for report.json and PNGs")
    p.add_argument("--rate-hz", type=float, default=report.DEFAULT_RATE_HZ)
    p.add_argument("--max-age-s", type=float, default=report.DEFAULT_MAX_AGE_S)
    p.add_argument("--diameter-m", type=float, default=report.DEFAULT_DIAMETER_M)
    p.add_argument("--arena-m", type=float, help="arena side (default: the square flown)")
    p.add_argument(
        "--origin",
        help="LAT,LON of the shared frame's origin for GPS positions "
        "(the arena's south-west corner with --arena-m; default: the first fix)",
    )
    p.add_argument(
        "--airborne-m",
        type=float,
        default=report.DEFAULT_AIRBORNE_M,
        help="evaluate while every vehicle is at least this high (0: the whole record)",
    )
    p.add_argument("--no-plots", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    words = list(args.words)
    if not words:
        print(__doc__, file=sys.stderr)
        return 2
    if words[0] == "report":
        return _report(_report_parser().parse_args(words[1:]))
    return _live(_live_parser().parse_args(words))


def _report(args: argparse.Namespace) -> int:
    from ground.report import write_report

    try:
        origin = _parse_origin(args.origin)
    except ValueError as exc:
        print(f"{PROG} report: {exc}", file=sys.stderr)
        return 2
    try:
        m = write_report(
            args.record,
            args.out,
            rate_hz=args.rate_hz,
            max_age_s=args.max_age_s,
            diameter_m=args.diameter_m,
            arena_m=args.arena_m,
            with_plots=not args.no_plots,
            airborne_m=args.airborne_m,
            origin=origin,
        )
    except GroundError as exc:
        print(f"{PROG} report: {exc}", file=sys.stderr)
        return 1
    rm, br = m.get("range_rmse_m"), m.get("bearing_rmse_rad")
    print(
        f"{len(m['nodes'])} vehicles, {m['samples']} samples: range RMSE "
        f"{_fmt(rm, 'm')}, bearing RMSE {_fmt(br, 'rad')}, {len(m['collisions'])} collision(s), "
        f"{len(m['near_misses'])} near miss(es); {args.out / 'report.json'}"
    )
    return 0


def _fmt(value: Any, unit: str) -> str:
    return "-" if value is None or value != value else f"{value:.3f} {unit}"


def _parse_sets(items: list[str]) -> list[tuple[str, float]]:
    out = []
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        try:
            out.append((name.strip().upper(), float(value)))
        except ValueError:
            raise ValueError(f"--set {item!r}: {value!r} is not a number") from None
    return out


def _parse_origin(text: str | None) -> tuple[float, float] | None:
    if not text:
        return None
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--origin {text!r}: expected LAT,LON in degrees") from None
    return lat, lon


def _live(args: argparse.Namespace) -> int:
    from ground.app import Ground
    from ground.endpoints import check_bindable, parse_endpoint

    command = next((c for c in COMMAND_FLAGS if getattr(args, c)), None)
    try:
        endpoints = [parse_endpoint(s) for s in args.endpoints]
        for ep in endpoints:
            check_bindable(ep)
        sets = _parse_sets(args.set)
        origin = _parse_origin(args.origin)
        target = None if args.target == "all" else [int(args.target)]
    except ValueError as exc:  # EndpointError is one
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    recorder = fox = None
    try:
        if args.record:
            from ground.record import GroundRecorder

            recorder = GroundRecorder(args.record)
        if args.foxglove is not None:
            from ground.foxglove_view import FoxgloveView, parse_host_port

            host, port = parse_host_port(args.foxglove)
            fox = FoxgloveView(host, port, diameter_m=args.diameter_m, arena_m=args.arena_m)
            print(f"Foxglove: {fox.url} (open it in Foxglove: {fox.app_url()})", flush=True)
    except (ValueError, GroundError, OSError, RuntimeError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        if recorder is not None:
            recorder.close()
        return 2
    code = 0
    try:
        with Ground(endpoints, recorder=recorder, foxglove=fox, origin=origin) as ground:
            if command or sets:
                code = _act(ground, command, sets, target, args.discover_s)
                if args.duration_s > 0:
                    ground.run(args.duration_s, args.refresh_s, live=False if args.plain else None)
            else:
                ground.run(args.duration_s, args.refresh_s, live=False if args.plain else None)
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    finally:
        if fox is not None:
            fox.close()
        if recorder is not None:
            recorder.close()
            print(f"recorded {recorder.count} messages to {recorder.path}", flush=True)
    return code


def _act(
    ground: Any,
    command: str | None,
    sets: list[tuple[str, float]],
    target: list[int] | None,
    discover_s: float,
) -> int:
    companions = ground.wait_for_companions(target, discover_s)
    missing = sorted(set(target or []) - set(companions))
    if not companions:
        print(f"{PROG}: no companion heard in {discover_s:g} s", file=sys.stderr)
        return 1
    code = 1 if missing else 0
    for sysid in missing:
        print(f"system {sysid}: no companion heard", flush=True)
    answers = []
    if command:
        answers += list(ground.command(command, companions).values())
    for name, value in sets:
        answers += list(ground.set_param(name, value, companions).values())
    for a in answers:
        print(f"system {a.system_id}: {a.text}", flush=True)
        code = code or (0 if a.ok else 1)
    return code
