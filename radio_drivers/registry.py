"""Pick a radio driver from a spec string (`scheme:body`), importing its module only when used.

    zenoh:<swarm>/<node>[?connect=<endpoint>[,<endpoint>...]]   radio_drivers/zenoh.py
    mem:<medium>/<address>                                      radio_drivers/memory.py (tests)
    ble:<bumble transport>[?company=..&interval_ms=..&address=..] radio_drivers/ble.py
    uwb-linktrack:<serial port>[,<baud>]                        radio_drivers/uwb_linktrack.py

Each driver documents the grammar of its body. Add a medium with one line in `DRIVERS`.
"""

from __future__ import annotations

import importlib
import re
from typing import Any

from radio_drivers.base import RadioDriver
from radio_drivers.errors import RadioSpecError, RadioUnavailableError

#: scheme -> "module:Class". Modules are imported only when their scheme is opened.
DRIVERS: dict[str, str] = {
    "zenoh": "radio_drivers.zenoh:ZenohDriver",
    "mem": "radio_drivers.memory:MemoryDriver",
    "ble": "radio_drivers.ble:BleDriver",
    "uwb-linktrack": "radio_drivers.uwb_linktrack:LinkTrackDriver",
}

#: scheme -> the pip extra that brings its third-party stack (schemes missing here need none).
EXTRAS: dict[str, str] = {"ble": "ble", "uwb-linktrack": "uwb"}

_SCHEME = re.compile(r"^([a-z][a-z0-9-]*):(.*)$", re.DOTALL)


def parse_spec(spec: str) -> tuple[str, str]:
    """Split `scheme:body`; RadioSpecError for a malformed spec or an unknown scheme."""
    if not isinstance(spec, str):
        raise RadioSpecError(f"radio spec must be a string, got {type(spec).__name__}")
    match = _SCHEME.match(spec.strip())
    if match is None:
        raise RadioSpecError(
            f"malformed radio spec {spec!r}: expected SCHEME:BODY with SCHEME one of "
            f"{', '.join(sorted(DRIVERS))} (e.g. zenoh:demo/1?connect=tcp/127.0.0.1:7447)"
        )
    scheme, body = match.groups()
    if scheme not in DRIVERS:
        raise RadioSpecError(
            f"unknown radio scheme {scheme!r} in {spec!r}; known: {', '.join(sorted(DRIVERS))}"
        )
    return scheme, body


def driver_class(scheme: str) -> type[RadioDriver]:
    """Import and return the driver class of a known scheme."""
    target = DRIVERS.get(scheme)
    if target is None:
        known = ", ".join(sorted(DRIVERS))
        raise RadioSpecError(f"unknown radio scheme {scheme!r}; known: {known}")
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        extra = EXTRAS.get(scheme)
        hint = f"install its extra: `pip install 'swarmlink[{extra}]'`" if extra else "reinstall"
        raise RadioUnavailableError(
            f"the {scheme!r} radio driver cannot be imported ({exc}); {hint}"
        ) from exc
    return getattr(module, class_name)


def open_radio(spec: str, **options: Any) -> RadioDriver:
    """The driver named by `spec`, not yet opened: use it as `async with open_radio(spec) as r`."""
    scheme, body = parse_spec(spec)
    return driver_class(scheme).from_spec(body, **options)
