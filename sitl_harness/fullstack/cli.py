"""`swarmlink sim`: N simulated drones, each with its own autopilot and companion daemon.

    swarmlink sim [--scenario FILE] [--drones 3] [--arena 4] [--diameter 0.5] [--duration 60]
                  [--autopilot builtin|ardupilot|px4] [--radio rssi|uwb] [--seed S] [--out DIR]
                  [--stop-on-collision] [--no-avoidance] [--set KEY=VALUE ...]
                  [--foxglove [HOST:PORT]]

Every option is also a scenario key (configs/scenarios/default.toml lists them all); the command
line wins over the file, `--set` reaches any key (`--set channel.loss_prob=0.2`). Exit codes:
0 run completed, 1 a process crashed or the run could not go on, 2 bad scenario, 130
interrupted (outputs are written in every case). The last line printed is the report's path.
`--foxglove` serves the run's ground view (the one `swarmlink ground --foxglove` serves) to
Foxglove while it flies; it is a way of watching, not part of the scenario.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

from companion.configfile import merge_overrides, parse_set
from sitl_harness.errors import HarnessError, ScenarioError
from sitl_harness.fullstack.run import SimResult, run_sim
from sitl_harness.fullstack.scenario import Scenario, load_scenario, parse_scenario

EXIT_OK, EXIT_FAILED, EXIT_BAD_SCENARIO, EXIT_INTERRUPTED = 0, 1, 2, 130

#: command-line option -> scenario key
_OPTION_KEYS = {
    "drones": "drones",
    "arena": "arena_m",
    "diameter": "diameter_m",
    "duration": "duration_s",
    "autopilot": "autopilot",
    "radio": "radio",
    "seed": "seed",
    "live": "live",
    "sitl_binary": "ardupilot.binary",
    "defaults": "ardupilot.defaults",
    "px4_binary": "px4.binary",
}


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `swarmlink sim`."""
    parser.description = (
        "Full-stack simulation: a zenoh router and air node, one autopilot and one companion "
        "daemon per drone, each its own process; writes metrics.json, report.png, flight logs."
    )
    parser.add_argument("--scenario", type=Path, help="scenario TOML (configs/scenarios/*.toml)")
    parser.add_argument("--drones", type=int, help="number of drones (default 3)")
    parser.add_argument("--arena", type=float, metavar="M", help="arena side in metres (4)")
    parser.add_argument("--diameter", type=float, metavar="M", help="MAV diameter (0.5)")
    parser.add_argument("--duration", type=float, metavar="S", help="flight time in s (60)")
    parser.add_argument("--autopilot", choices=["builtin", "ardupilot", "px4"])
    parser.add_argument("--radio", choices=["rssi", "uwb"], help="what receivers measure")
    parser.add_argument("--seed", type=int, help="seed of every random part (0)")
    parser.add_argument("--out", type=Path, help="output directory (out/sim-<UTC time>)")
    parser.add_argument("--stop-on-collision", action="store_true", default=None)
    parser.add_argument(
        "--no-avoidance",
        action="store_true",
        help="neighbours are estimated but never avoided (task.avoidance = false): wall rule only",
    )
    parser.add_argument("--sitl-binary", type=Path, help="ArduPilot arducopter SITL binary")
    parser.add_argument("--defaults", type=Path, help="ArduPilot parameter defaults file")
    parser.add_argument("--px4-binary", type=Path, help="PX4 SITL px4 binary")
    parser.add_argument("--live", choices=["auto", "tty", "plain", "off"], help="status display")
    parser.add_argument(
        "--foxglove", nargs="?", const="", default=None, metavar="HOST:PORT",
        help="serve the ground's live view to Foxglove while the run flies (127.0.0.1:8765)",
    )  # fmt: skip
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any scenario key as a TOML value, e.g. channel.loss_prob=0.2 (repeatable)",
    )


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The resolved Scenario: defaults < scenario file < options < --set (ScenarioError)."""
    overrides: dict[str, Any] = {}
    for option, key in _OPTION_KEYS.items():
        value = getattr(args, option, None)
        if value is not None:
            overrides[key] = str(value) if isinstance(value, Path) else value
    if args.stop_on_collision:
        overrides["stop_on_collision"] = True
    if args.no_avoidance:
        overrides["avoidance"] = False
    try:
        overrides.update(parse_set(args.set))
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if args.scenario is not None:
        return load_scenario(args.scenario, overrides)
    return parse_scenario(merge_overrides({}, overrides), source="command line")


def _finite(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def summary_lines(result: SimResult) -> list[str]:
    """What the run produced, for the terminal: files, then the headline numbers."""
    m = result.metrics
    lines = [f"outputs in {result.out_dir}/:"]
    for name, path in sorted(result.files.items()):
        if Path(path).exists():
            lines.append(f"  {name:<12} {path}")
    if "flight_time_s" in m:
        bearing, rng = _finite(m.get("bearing_rmse_rad")), _finite(m.get("range_rmse_m"))
        bearing_txt = "?" if bearing is None else f"{math.degrees(bearing):.0f} deg"
        range_txt = "?" if rng is None else f"{rng:.2f} m"
        lines.append(
            f"recorded {m.get('recorded_s', 0.0):.1f} s ({result.ended_by}), collisions "
            f"{len(m['collisions'])}, coverage {m['coverage']:.0%}, range RMSE {range_txt}, "
            f"bearing RMSE {bearing_txt}, rules {m.get('rule_counts', {})}"
        )
        for ev in m["collisions"]:
            a, b = ev.get("nodes", ev["pair"])
            lines.append(
                f"  collision t={ev['t_s']:.2f} s drones {a}-{b} at north {ev['north_m']:.2f} m, "
                f"east {ev['east_m']:.2f} m"
            )
    if m.get("error"):
        lines.append(f"problem: {m['error']}")
    if m.get("report_error"):
        lines.append(f"report.png not drawn: {m['report_error']}")
    return lines


def run(args: argparse.Namespace) -> int:
    """Resolve the scenario, run it, print where the outputs are; the last line is the report."""
    try:
        scenario = scenario_from_args(args)
    except ScenarioError as exc:
        print(f"swarmlink sim: {exc}", file=sys.stderr)
        return EXIT_BAD_SCENARIO
    out = args.out or Path("out") / time.strftime("sim-%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        result = run_sim(scenario, out, foxglove=args.foxglove)
    except HarnessError as exc:  # a bad combination found while preparing (arena too small...)
        print(f"swarmlink sim: {exc}", file=sys.stderr)
        return EXIT_BAD_SCENARIO
    for line in summary_lines(result):
        print(line)
    report = result.files.get("report")
    print(f"report: {Path(report).resolve()}" if report else "report: (none, see above)")
    return result.exit_code
