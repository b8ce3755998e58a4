"""What every bring-up tool shares: the swarm key arguments and the exit code of each error.

Exit codes: 0 done, 2 a usage error the user fixes on the command line (bad spec, key, key file
or value: every `ValueError`, which `RadioSpecError`, `MessageKeyError` and `KeyFileError` are),
1 the medium or a device failed at run time (`RadioError`). Each tool's `run` calls
`key_from_args` and wraps its work in `exit_code`, so the three behave the same.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from companion.errors import MessageKeyError
from radio_drivers.errors import RadioError

#: a swarm key as the decoder takes it: none, one key, or the accepted keys of a changeover
Key = bytes | list[bytes] | None


def add_key_arguments(parser: argparse.ArgumentParser, key_file: bool = True) -> None:
    """`--key HEX` (and `--key-file PATH` when `key_file`): the swarm key to check tags with."""
    parser.add_argument("--key", help="swarm key as hex, to check tags of keyed swarms")
    if key_file:
        parser.add_argument(
            "--key-file", help="swarm key file (mode 0600; both keys of a changeover verify)"
        )


def key_from_args(args: argparse.Namespace) -> Key:
    """The key the arguments name; `--key-file` wins over `--key`.

    Raises MessageKeyError for a `--key` that is not hex, KeyFileError for an unsafe, missing or
    malformed key file (both ValueErrors: `exit_code` maps them to 2). The length of a key is
    checked where it is used (`companion.protocol.SwarmCodec`).
    """
    key: Key = None
    if getattr(args, "key", None):
        try:
            key = bytes.fromhex(args.key)
        except ValueError:
            raise MessageKeyError(f"--key {args.key!r} is not hex") from None
    if getattr(args, "key_file", None):
        from companion.keys import load_swarm_keys

        key = list(load_swarm_keys(args.key_file).accepted)
    return key


def exit_code(prog: str, work: Callable[[], int | None]) -> int:
    """Run `work`; print `prog: message` (no traceback) and return 2 or 1 for what it raised."""
    try:
        return int(work() or 0)
    except ValueError as exc:  # RadioSpecError, MessageKeyError, KeyFileError, bad values
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except RadioError as exc:  # the medium failed
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
