"""One earth model: what the built-in vehicle and the SITL launchers write as latitude/longitude,
the ground reads back as the same arena metres."""

from __future__ import annotations

import pytest

from ground import geo
from sitl_harness import vehicle
from sitl_harness.fullstack import launchers

POINTS_NE_M = [(0.0, 0.0), (3.6, 0.4), (-250.0, 1200.0), (40.0, -30.0)]


@pytest.mark.parametrize(("north_m", "east_m"), POINTS_NE_M)
def test_round_trip(north_m, east_m):
    lat, lon = geo.ne_to_lat_lon(north_m, east_m, (47.0, -122.0))
    assert geo.lat_lon_to_ne(lat, lon, (47.0, -122.0)) == pytest.approx((north_m, east_m), abs=1e-6)


@pytest.mark.parametrize(("north_m", "east_m"), POINTS_NE_M)
def test_the_ground_reads_the_built_in_vehicles_position_as_it_flew(north_m, east_m):
    lat_e7, lon_e7 = vehicle._geodetic(north_m, east_m)  # GLOBAL_POSITION_INT, degE7
    got = geo.lat_lon_to_ne(lat_e7 * 1e-7, lon_e7 * 1e-7, geo.SIM_ORIGIN_LAT_LON)
    assert got == pytest.approx((north_m, east_m), abs=0.012)  # degE7 is ~1.1 cm


def test_the_launchers_place_homes_with_the_same_model():
    assert launchers.ne_to_lat_lon is geo.ne_to_lat_lon
    assert launchers.lat_lon_to_ne is geo.lat_lon_to_ne
    assert tuple(launchers.DEFAULT_ORIGIN_LAT_LON_ALT[:2]) == geo.SIM_ORIGIN_LAT_LON


def _packed(mav, msg):
    """`msg` as the ground receives it: packed by system 1 and parsed back."""
    return mav.parse_char(msg.pack(mav))


@pytest.mark.parametrize(("north_m", "east_m"), POINTS_NE_M)
def test_the_ground_view_places_a_vehicle_that_reports_only_global_position(north_m, east_m):
    from companion.autopilot.codec import mavlink2
    from ground.view import SwarmView

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    view = SwarmView(origin_lat_lon=geo.SIM_ORIGIN_LAT_LON)
    view.handle(_packed(mav, mav.heartbeat_encode(2, 3, 0, 0, 0)), "test", 0.0)
    lat_e7, lon_e7 = vehicle._geodetic(north_m, east_m)
    msg = mav.global_position_int_encode(0, lat_e7, lon_e7, 46_500, 1_500, 0, 0, 0, 0)
    view.handle(_packed(mav, msg), "test", 0.1)
    v = view.vehicles[1]
    assert v.position_source == "global"
    assert (v.north_m, v.east_m) == pytest.approx((north_m, east_m), abs=0.012)
