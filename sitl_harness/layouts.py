"""Where a team of any size starts in a square arena (every drone then heads for the centre).

Up to 4 drones keep the paper's corner starts (sec. 6.1): drone k at corner k of (south-west,
north-east, south-east, north-west), inset — two face each other across the diagonal, three
converge from three corners; these positions are unchanged bit for bit. Larger teams stand evenly
spaced (by arc length) along the inset border, the first at the south-west corner, going
counter-clockwise seen from above in north-east axes (SW -> SE -> NE -> NW), so every drone is as
far from its two border neighbours as it can be and all converge on the centre.
Used by the batch simulator; the full-stack scenario can take the same positions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

MAX_CORNER_TEAM = 4  #: up to this many drones start at the corners (the paper's layouts)


def start_positions_ne_m(
    team_size: int, arena_side_m: float, inset_m: float
) -> NDArray[np.float64]:
    """(team_size, 2) north-east start positions in the arena [0, side]^2, `inset_m` inside."""
    if team_size < 1:
        raise ValueError(f"team_size must be >= 1, got {team_size}")
    s, d = float(arena_side_m), float(inset_m)
    if not (0 <= d and s > 2 * d):
        raise ValueError(f"need 0 <= inset_m < arena_side_m / 2, got {inset_m}, {arena_side_m}")
    if team_size <= MAX_CORNER_TEAM:
        corners = np.array([[d, d], [s - d, s - d], [d, s - d], [s - d, d]])
        return corners[:team_size]
    inner = s - 2 * d
    arc = np.arange(team_size) * (4 * inner / team_size)
    side, along = np.divmod(arc, inner)
    side = side.astype(int) % 4
    # SW corner, then along east (north = d), up north (east = s - d), back west, down south
    north = np.choose(side, [np.full_like(along, d), d + along, s - d + 0 * along, s - d - along])
    east = np.choose(side, [d + along, s - d + 0 * along, s - d - along, np.full_like(along, d)])
    return np.stack([north, east], axis=-1)


def min_start_spacing_m(team_size: int, arena_side_m: float, inset_m: float) -> float:
    """The smallest distance between two start positions (inf for one drone)."""
    p = start_positions_ne_m(team_size, arena_side_m, inset_m)
    if team_size < 2:
        return float("inf")
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return float(d[np.triu_indices(team_size, 1)].min())
