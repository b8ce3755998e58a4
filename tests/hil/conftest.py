"""Hardware-in-the-loop fixtures: the tests here run only against devices named on the command line.

    pytest --ble-transport usb:0 --ble-transport usb:1 --uwb-port /dev/ttyUSB0

(the options are registered in tests/conftest.py, so they work from the project root as well as
on `tests/hil`.)
"""

from __future__ import annotations

import pytest


@pytest.fixture
def ble_transports(request: pytest.FixtureRequest) -> list[str]:
    transports = request.config.getoption("--ble-transport")
    if not transports:
        pytest.skip("no BLE adapter given (--ble-transport usb:0)")
    return transports


@pytest.fixture
def uwb_ports(request: pytest.FixtureRequest) -> list[str]:
    ports = request.config.getoption("--uwb-port")
    if not ports:
        pytest.skip("no LinkTrack port given (--uwb-port /dev/ttyUSB0)")
    return ports
