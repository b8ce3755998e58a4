"""The ground package's exceptions: one tree, so the command line can say what to fix.

GroundError
├── MetricsError (also ValueError)    arrays or an arena the metrics cannot use (metrics.py)
└── ReportError                       a recording that cannot be evaluated (report.py)

EndpointError (also ValueError), a MAVLink endpoint spelled wrong or that cannot open, is the
autopilot link's own (`companion.autopilot.errors`): the ground parses endpoints with its parser.
"""

from __future__ import annotations

from typing import Any


class GroundError(Exception):
    """Base of every error raised by the ground package."""


class MetricsError(GroundError, ValueError):
    """Metric inputs of the wrong shape, or an arena that is not a positive square."""


class ReportError(GroundError):
    """A ground recording that is missing, unreadable or holds nothing to evaluate."""


def __getattr__(name: str) -> Any:
    """`EndpointError` is the autopilot link's, imported when first asked for: the metrics the
    simulators import stay free of the autopilot package."""
    if name == "EndpointError":
        from companion.autopilot.errors import EndpointError

        return EndpointError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
