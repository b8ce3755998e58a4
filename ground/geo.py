"""Latitude/longitude <-> north/east metres about an origin: the one earth model of the project.

Flat earth (equirectangular): a degree of latitude is `M_PER_DEG` metres everywhere, a degree of
longitude that times cos(origin latitude). The frames converted here are arenas and fields of
metres to a few kilometres, and they must agree with the local frames the autopilots report,
which are flat-earth too (ArduPilot's Location scales degrees by one constant and the cosine of
the latitude, about 111,319 m per degree); an ellipsoidal ENU (pymap3d) would be finer geodesy
but would disagree with that frame more than this does, for a dependency the field does not
need. Used by the built-in vehicle (GLOBAL_POSITION_INT), the SITL launchers (homes, SIMSTATE)
and the ground (positions of vehicles that report only GLOBAL_POSITION_INT).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

#: metres per degree of latitude: the WGS-84 equatorial degree (111,319.5 m), rounded
M_PER_DEG = 111_320.0
#: where the simulators put their arena's origin (latitude, longitude in degrees): Delft
SIM_ORIGIN_LAT_LON = (52.0, 4.37)


def ne_to_lat_lon(
    north_m: float, east_m: float, origin: Sequence[float] = SIM_ORIGIN_LAT_LON
) -> tuple[float, float]:
    """A point `north_m`, `east_m` from `origin` (latitude, longitude[, ...]) as degrees."""
    lat0, lon0 = origin[0], origin[1]
    return lat0 + north_m / M_PER_DEG, lon0 + east_m / (M_PER_DEG * math.cos(math.radians(lat0)))


def lat_lon_to_ne(
    lat_deg: float, lon_deg: float, origin: Sequence[float] = SIM_ORIGIN_LAT_LON
) -> tuple[float, float]:
    """The inverse of `ne_to_lat_lon`: (north, east) metres of a latitude/longitude."""
    lat0, lon0 = origin[0], origin[1]
    return (lat_deg - lat0) * M_PER_DEG, (lon_deg - lon0) * M_PER_DEG * math.cos(math.radians(lat0))
