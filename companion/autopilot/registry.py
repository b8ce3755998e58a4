"""Pick an autopilot backend by name, importing its module only when it is used.

    pymavlink   companion/autopilot/mavlink.py        ArduPilot and PX4 (the default)
    mavsdk      companion/autopilot/mavsdk_backend.py PX4 through MAVSDK 4 (the `px4` extra)

Shaped like `radio_drivers.registry`: add a backend with one line in `BACKENDS`. The base
(`companion.autopilot.base`) never imports a backend, and backends import only the base.
"""

from __future__ import annotations

import importlib
from typing import Any

from companion.autopilot.base import Autopilot
from companion.autopilot.errors import AutopilotError, EndpointError

#: backend name -> "module:Class". Modules are imported only when their backend is opened.
BACKENDS: dict[str, str] = {
    "pymavlink": "companion.autopilot.mavlink:MavlinkAutopilot",
    "mavsdk": "companion.autopilot.mavsdk_backend:MavsdkAutopilot",
}

#: backend -> the pip extra that brings its third-party stack (names missing here need none)
EXTRAS: dict[str, str] = {"mavsdk": "px4"}


def backend_class(backend: str) -> type[Autopilot]:
    """Import and return the class of a known backend; EndpointError for an unknown name."""
    target = BACKENDS.get(backend)
    if target is None:
        known = " or ".join(repr(b) for b in BACKENDS)
        raise EndpointError(f"unknown autopilot backend {backend!r}: use {known}")
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        extra = EXTRAS.get(backend)
        hint = f"install its extra: `pip install 'swarmlink[{extra}]'`" if extra else "reinstall"
        raise AutopilotError(
            f"the {backend!r} autopilot backend cannot be imported ({exc}); {hint}"
        ) from exc
    return getattr(module, class_name)


def open_autopilot(spec: str, backend: str = "pymavlink", **options: Any) -> Autopilot:
    """An unopened Autopilot for a connection string; use it with `async with`.

    backend "pymavlink" speaks to ArduPilot and PX4; "mavsdk" (PX4, needs the `px4` extra) uses
    MAVSDK 4. `options` go to the backend's constructor (link_timeout_s, state_rate_hz, ...).
    """
    return backend_class(backend)(spec, **options)
