"""The autopilot side of the companion: one small interface, pymavlink and MAVSDK backends.

async with open_autopilot("udpout:127.0.0.1:14550") as ap:
    await ap.wait_ready(10.0)
    async for state in ap.states(): ...

MAVLink 2 signing: `open_autopilot(spec, signing=MavlinkSigning.from_file("mavlink.key"))`.
"""

from companion.autopilot.base import Autopilot, AutopilotState
from companion.autopilot.registry import open_autopilot
from companion.autopilot.signing import MavlinkSigning

__all__ = ["Autopilot", "AutopilotState", "MavlinkSigning", "open_autopilot"]
