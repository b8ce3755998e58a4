"""`swarmlink radio SUBCOMMAND`: radio bring-up tools, with any driver picked by its spec string.

Subcommands are listed in `SUBCOMMANDS` (name -> ("module[:attribute]", help)); the target has
`configure(parser)` and `run(args) -> int`. Only the chosen subcommand's module is imported (and
configured): `swarmlink radio --help` and `swarmlink radio listen` never import calibrate's numpy
and scipy. Add a subcommand with one line there.

    swarmlink radio listen SPEC [--key HEX] [--count N] [--duration-s T] [--json]

`listen` prints every frame as it arrives: time, source, RSSI/range, and the swarm message when
it decodes (or why it does not). The drivers never decode; these tools do (companion.protocol).
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import math
from typing import Any

from companion.bringup.args import add_key_arguments, exit_code, key_from_args

#: name -> ("module[:attribute]", one-line help). Add a line here for a new subcommand.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "listen": ("companion.bringup.cli:Listen", "print frames as they arrive (any driver)"),
    "scan": (
        "companion.bringup.scan",
        "live table of neighbours heard: RSSI/range, rate, failures",
    ),
    "record": ("companion.bringup.record", "record distance/RSSI/bearing samples for calibrate"),
    "calibrate": (
        "companion.bringup.calibrate",
        "fit Pn/gamma (eq. 3) and lobes from a CSV, plot",
    ),
}


def _load(target: str) -> Any:
    module_name, _, attribute = target.partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, attribute) if attribute else module


def configure(parser: argparse.ArgumentParser) -> None:
    """Name the subcommands without importing them; `run` configures the chosen one."""
    lines = "\n".join(f"  {name:<11}{help_}" for name, (_, help_) in SUBCOMMANDS.items())
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = f"subcommands:\n{lines}\n\nRun `{parser.prog} SUBCOMMAND --help` for options."
    parser.add_argument("subcommand", choices=list(SUBCOMMANDS), metavar="SUBCOMMAND")
    parser.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    """Import, configure and run the chosen subcommand with the rest of the arguments."""
    target, help_ = SUBCOMMANDS[args.subcommand]
    tool = _load(target)
    prog = f"swarmlink radio {args.subcommand}"
    parser = argparse.ArgumentParser(prog=prog, description=help_)
    tool.configure(parser)
    return int(tool.run(parser.parse_args(args.args)) or 0)


class Listen:
    """`swarmlink radio listen SPEC`: print frames from any radio as they arrive."""

    @staticmethod
    def configure(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("spec", help="radio spec, e.g. zenoh:demo/9?connect=tcp/127.0.0.1:7447")
        add_key_arguments(parser, key_file=False)
        parser.add_argument("--count", type=int, default=0, help="stop after N frames (0: never)")
        parser.add_argument(
            "--duration-s", type=float, default=0.0, help="stop after T s (0: never)"
        )
        parser.add_argument("--json", action="store_true", help="one JSON object per frame")

    @staticmethod
    def run(args: argparse.Namespace) -> int:
        """Listen until stopped; 2 on a bad spec or key, 1 when the radio fails."""

        def work() -> int:
            key = key_from_args(args)
            return asyncio.run(_listen(args.spec, key, args.count, args.duration_s, args.json))

        return exit_code("swarmlink radio listen", work)


async def _listen(
    spec: str, key: bytes | list[bytes] | None, count: int, duration_s: float, as_json: bool
) -> int:
    from companion import protocol
    from companion.errors import CompanionError
    from radio_drivers import open_radio

    if key is not None:
        protocol.SwarmCodec(key)  # refuses a short key before anything opens
    loop = asyncio.get_running_loop()
    deadline = loop.time() + duration_s if duration_s > 0 else math.inf
    seen = 0
    radio = open_radio(spec)
    async with radio:
        caps = radio.capabilities
        if not as_json:
            print(
                f"listening on {spec} (rssi: {caps.measures_rssi}, range: {caps.measures_range}); "
                "Ctrl-C to stop",
                flush=True,
            )
        t0 = radio.clock()
        try:
            while count <= 0 or seen < count:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    frame = await radio.recv(timeout_s=min(remaining, 3600.0))
                except TimeoutError:
                    continue
                seen += 1
                try:
                    message: Any = protocol.decode(frame.payload, key)
                    error = None
                except CompanionError as exc:
                    message, error = None, f"{type(exc).__name__}: {exc}"
                print(_format(frame, frame.rx_time_s - t0, message, error, as_json), flush=True)
        finally:
            if not as_json:
                s = radio.stats
                print(f"{seen} frames; dropped {s.dropped}", flush=True)
    return 0


def _format(frame: Any, t_s: float, message: Any, error: str | None, as_json: bool) -> str:
    if as_json:
        obj: dict[str, Any] = {
            "t_s": round(t_s, 6),
            "source": frame.source,
            "rssi_dbm": frame.rssi_dbm,
            "range_m": frame.range_m,
            "bytes": len(frame.payload),
        }
        if message is not None:
            obj["message"] = {
                "sender_id": message.sender_id,
                "seq": message.seq,
                "vx_body_mps": message.vx_body_mps,
                "vy_body_mps": message.vy_body_mps,
                "yaw_rad": message.yaw_rad,
                "height_m": message.height_m,
                "flags": message.flags,
            }
        else:
            obj["error"] = error
        return json.dumps(obj)
    rssi = "" if frame.rssi_dbm is None else f" rssi {frame.rssi_dbm:7.1f} dBm"
    rng = "" if frame.range_m is None else f" range {frame.range_m:6.2f} m"
    head = f"{t_s:9.3f} s  from {frame.source:<6}{rssi}{rng}  {len(frame.payload):3d} B"
    if message is None:
        return f"{head}  not a swarm message ({error})"
    return (
        f"{head}  id {message.sender_id} seq {message.seq} "
        f"v ({message.vx_body_mps:+.2f}, {message.vy_body_mps:+.2f}) m/s "
        f"yaw {math.degrees(message.yaw_rad):+6.1f} deg h {message.height_m:.2f} m "
        f"flags {message.flags:#04x}"
    )
