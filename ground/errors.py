"""The ground package's exceptions: one tree, so the command line can say what to fix.

GroundError
├── EndpointError (also ValueError)   a MAVLink endpoint spelled wrong or that cannot open
├── MetricsError (also ValueError)    arrays or an arena the metrics cannot use (metrics.py)
└── ReportError                       a recording that cannot be evaluated (report.py)
"""

from __future__ import annotations


class GroundError(Exception):
    """Base of every error raised by the ground package."""


class EndpointError(GroundError, ValueError):
    """An endpoint string no MAVLink transport understands, or one that cannot be opened."""


class MetricsError(GroundError, ValueError):
    """Metric inputs of the wrong shape, or an arena that is not a positive square."""


class ReportError(GroundError):
    """A ground recording that is missing, unreadable or holds nothing to evaluate."""
