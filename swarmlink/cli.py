"""The `swarmlink` command line: a thin dispatcher, each command imported lazily from its owner.

Every command lives in the package that owns it, in a module exposing two functions:

    def configure(parser: argparse.ArgumentParser) -> None   # add the command's arguments
    def run(args: argparse.Namespace) -> int                 # do it, return the exit code

`swarmlink --help` lists the commands without importing any of them, so the daemon's start-up
on a companion board never pays for the simulator's imports.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: name -> (module, one-line help). Add a line here when a package grows a command.
COMMANDS: dict[str, tuple[str, str]] = {
    "experiment": ("sitl_harness.batch.experiment", "run a named localization experiment (circle)"),
    "vehicle": ("sitl_harness.vehicle", "run one simulated MAVLink multicopter (ArduPilot/PX4)"),
    "air": ("sitl_harness.air", "run the air node: the emulated radio channel (zenoh)"),
    "campaign": (
        "sitl_harness.batch.campaign",
        "Monte-Carlo campaigns of the batch simulator; report",
    ),
    "sim": (
        "sitl_harness.fullstack.cli",
        "full-stack SITL swarm: autopilots, daemons, radio; a report",
    ),
    "radio": (
        "companion.bringup.cli",
        "radio bring-up: listen, scan, record, calibrate (any radio spec)",
    ),
    "ground": (
        "ground.cli",
        "the operator's view: discover, show, record, steer the swarm; report a flight",
    ),
    "check-config": ("companion.cli", "validate a companion daemon configuration (TOML)"),
    "fly": ("companion.cli", "run the companion daemon on a drone (--config FILE)"),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<14}{help_}" for name, (_, help_) in sorted(COMMANDS.items()))
    parser = argparse.ArgumentParser(
        prog="swarmlink",
        description="Drone teams that avoid each other using only the radio they already carry.",
        epilog=f"commands:\n{lines}\n\nRun `swarmlink COMMAND --help` for a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument("command", nargs="?", choices=sorted(COMMANDS), metavar="COMMAND")
    parser.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    ns = top.parse_args(argv)
    if ns.version:
        from swarmlink import __version__

        print(f"swarmlink {__version__}")
        return 0
    if ns.command is None:
        top.print_help()
        return 2
    module_name, help_ = COMMANDS[ns.command]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"swarmlink {ns.command}", description=help_)
    module.configure(parser)
    args = parser.parse_args(ns.args)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
