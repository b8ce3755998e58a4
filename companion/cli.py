"""`swarmlink fly --config FILE` (run the companion daemon) and `swarmlink check-config FILE`.

Exit codes: 0 clean stop, 2 bad configuration, 3 cannot start (no vehicle, no radio, no log).
Imports stay light: the daemon module is only imported by `fly`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_BAD_CONFIG = 2  #: the other exit codes are the daemon's (companion.daemon.EXIT_*)


def configure(parser: argparse.ArgumentParser) -> None:
    """`fly` and `check-config` share this module; the command name picks the arguments."""
    if parser.prog.endswith("check-config"):
        parser.add_argument("config", type=Path, help="daemon configuration (TOML) to validate")
        parser.set_defaults(_command="check-config")
        return
    parser.add_argument("--config", type=Path, help="daemon configuration (TOML); required")
    parser.add_argument(
        "--warm-up",
        action="store_true",
        help="only compile (or load) the core's numba kernels into their cache, say how long "
        "it took, and exit (run once after installing); needs no --config",
    )
    parser.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop (with the configured shutdown action) after this long; default: until signal",
    )
    parser.add_argument(
        "--log-level",
        type=str.upper,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="override the config's log.level",
    )
    parser.add_argument(
        "--save-params",
        action="store_true",
        help="write parameters a ground station sets (SWL_*) back to the --config file "
        "(rewrites it whole: its comments are lost)",
    )
    parser.set_defaults(_command="fly")


def _load(path: Path):
    from companion.config import load_config
    from companion.errors import ConfigError

    try:
        return load_config(path)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return None


def in_force_table(cfg) -> str:
    """Every value the daemon will use, one `key = value  (where from)` line each: the file,
    the method (`task.method`'s, named) or the default."""
    from pathlib import PurePath

    lines = []
    for s in cfg.settings():
        value = str(s.value) if isinstance(s.value, PurePath) else repr(s.value)
        where = f"method {cfg.task.method}" if s.source == "method" else s.source
        lines.append(f"  {s.key} = {value}  ({where})")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Validate the configuration, then (for `fly`) run the daemon until a signal."""
    if args._command == "fly" and args.warm_up:
        from companion.warmup import warm_up

        warm = warm_up()
        why = f" ({warm.reason})" if warm.reason else ""
        print(f"warm-up: {warm.backend} core ready in {warm.seconds:.2f} s{why}")
        return 0
    if args.config is None:
        print("swarmlink fly: --config FILE is required (or --warm-up)", file=sys.stderr)
        return EXIT_BAD_CONFIG
    cfg = _load(args.config)
    if cfg is None:
        return EXIT_BAD_CONFIG
    if args._command == "check-config":
        from radio_drivers import open_radio
        from radio_drivers.errors import RadioError

        try:  # the driver's own grammar (builds the driver object; opens nothing)
            open_radio(cfg.radio_spec)
        except RadioError as exc:
            print(f"{args.config}: radio.spec: {exc}", file=sys.stderr)
            return EXIT_BAD_CONFIG
        print(
            f"{args.config}: OK: node {cfg.node_id} of swarm {cfg.swarm!r}, autopilot "
            f"{cfg.autopilot.connection} ({cfg.autopilot.backend}), radio {cfg.radio_spec}, "
            f"{'keyed' if cfg.key_file else 'UNAUTHENTICATED'}, log {cfg.log.path}"
        )
        print(in_force_table(cfg))
        return 0
    from companion.daemon import main as daemon_main

    return daemon_main(
        cfg, duration_s=args.duration_s, log_level=args.log_level, config_path=args.config,
        save_params=args.save_params,
    )  # fmt: skip
