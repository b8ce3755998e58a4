"""The `ardupilot` tier: every test here runs against stock ArduPilot SITL (tests/ardupilot/sitl.py)
and skips, with the reason in the summary, only where no binary exists."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.ardupilot.sitl import find_binary

_BINARY, _DEFAULTS, _WHY = find_binary()
HERE = Path(__file__).parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.ardupilot)
            if _BINARY is None:
                item.add_marker(pytest.mark.skip(reason=_WHY))
