"""The exception tree of sitl_harness: one base class, one subclass per kind of failure.

HarnessError                 anything the simulated world refuses or fails to do
├── ParameterError(ValueError)   a model parameter is out of range (channel, batch, ...)
├── CampaignConfigError(ValueError)  a campaign file is unreadable or invalid (names the key)
├── ResultsError                 the results store is missing, corrupt or from another campaign
├── ScenarioError(ValueError)    a `swarmlink sim` scenario or option cannot be used (names the key)
└── SimError                     a full-stack run could not start or finish
"""

from __future__ import annotations


class HarnessError(Exception):
    """Base of every error raised on purpose by sitl_harness."""


class ParameterError(HarnessError, ValueError):
    """A model parameter is out of its valid range; the message names it and the range."""


class CampaignConfigError(HarnessError, ValueError):
    """A campaign file cannot be used; the message names the file and the offending key."""


class ResultsError(HarnessError):
    """A campaign results directory cannot be read or does not match its campaign."""


class ScenarioError(HarnessError, ValueError):
    """A scenario file or option cannot be used; the message names the key and the problem."""


class SimError(HarnessError):
    """A run could not start or finish (a child crashed, a drone never took off...)."""
