"""The companion's MAVLink schema is one module: both sides use its names and ids."""

from __future__ import annotations

import pytest

from companion import mavlink_schema as schema
from companion import operator
from companion.autopilot.codec import mavlink2
from ground import companion_link as cl


def test_the_commands_are_the_common_dialects_user_commands():
    assert [schema.COMMANDS[n] for n in ("pause", "resume", "handback", "land")] == [
        mavlink2.MAV_CMD_USER_1,
        mavlink2.MAV_CMD_USER_2,
        mavlink2.MAV_CMD_USER_3,
        mavlink2.MAV_CMD_USER_4,
    ]
    assert operator.MAV_CMD_PAUSE == cl.command_id("pause")
    assert operator.MAV_CMD_LAND == cl.command_id("land")


def test_every_schema_parameter_is_bound_to_a_config_field_and_no_other():
    assert [p.name for p in operator.PARAMS] == list(schema.PARAMS)
    assert set(operator._BINDINGS) == set(schema.PARAMS)
    assert schema.COMPANION_COMPONENT == mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
    assert schema.MAV_TYPE_ONBOARD_CONTROLLER == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER


@pytest.mark.parametrize("prefix", sorted(schema.ESTIMATE_VALUES))
def test_the_ground_decodes_every_name_the_companion_sends(prefix):
    field, degrees = schema.ESTIMATE_VALUES[prefix]
    got = cl.decode_estimate(schema.estimate_name(prefix, 12).encode(), 90.0, 5)
    assert got == cl.EstimateValue(12, field, 1.5707963267948966 if degrees else 90.0, 5)


def test_an_unknown_estimate_prefix_is_refused():
    with pytest.raises(ValueError, match="unknown estimate prefix"):
        schema.estimate_name("X", 1)
    assert cl.decode_estimate(b"X1", 1.0, 0) is None


def test_the_ground_strips_the_companions_text_prefix():
    assert cl.companion_text(schema.TEXT_PREFIX + "commanding\x00") == "commanding"
