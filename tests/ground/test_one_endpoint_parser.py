"""The ground tool parses endpoints with the autopilot link's parser: one spelling, one error."""

from __future__ import annotations

import pytest

from companion.autopilot import connection
from companion.autopilot.errors import EndpointError as AutopilotEndpointError
from ground import errors
from ground.endpoints import parse_endpoint

SPECS = [
    "udpin:0.0.0.0:14550", "udpin://:14550", "udp://:14540", "UDPOUT://10.0.0.5:14550",
    "tcp:127.0.0.1:5760", "tcpout://127.0.0.1:5770", "tcpin:0.0.0.0:5760",
    "/dev/ttyUSB0,921600", "serial:///dev/ttyACM0:57600", "COM3", "COM4,115200",
]  # fmt: skip


@pytest.mark.parametrize("spec", SPECS)
def test_the_ground_endpoint_is_the_autopilot_links(spec):
    link = connection.parse_endpoint(spec)
    ep = parse_endpoint(spec)
    assert ep.spec == spec and ep.listens == link.listens
    if link.kind == "serial":
        assert (ep.kind, ep.url, ep.baud) == ("serial", link.device, link.baud)
    else:
        assert ep.url == link.pymavlink() and ep.url.startswith(ep.kind + ":")


def test_one_endpoint_error_for_both():
    assert errors.EndpointError is AutopilotEndpointError
    with pytest.raises(errors.EndpointError, match="'udpout::14550'"):
        parse_endpoint("udpout::14550")
    with pytest.raises(AttributeError):
        errors.NoSuchError  # noqa: B018
