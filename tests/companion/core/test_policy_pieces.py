"""Issue 14's pieces beyond the paper, in the batch simulator: runs that collided with 8
hypotheses + the combined rule alone no longer collide with the piece on.

Config 11 (4 m arena, 0.5 m MAVs), 3 MAVs at start yaws 0, 1, 2 rad, RSSI (the paper's
channel), 30 s, every piece added to the paper's method. The seeds are the runs of 101-140
that collided within 30 s with K = 8 + combined and with none of the pieces below (recorded
when the pieces were written: K = 8 + combined collided in 11 of the 40, uncertainty cones in
7, the start manoeuvre in 6, all of them in 8; the sets differ, the chosen seeds are where
they agree). Margins: the baseline must still collide in at least 5 of the 6, each piece in at
most 1.
"""

import pytest

from sitl_harness.batch.simulator import Cell, SimParams, simulate

SEEDS = [106, 113, 118, 124, 133, 139]
BASE = {"method": "paper", "hypotheses": 8, "task": {"policy": "combined"}}
PIECES = {
    "uncertainty": {**BASE, "cones": {"uncertainty_sigmas": 2.0}},
    "start": {
        **BASE,
        "task": {"policy": "combined", "start_weave_s": 4.0, "start_weave_radps": 0.4},
    },
    "all": {
        **BASE,
        "hypothesis_memory_s": 30.0,
        "yaw_rate_model": True,
        "cones": {"uncertainty_sigmas": 2.0},
        "task": {"policy": "combined", "start_weave_s": 4.0, "start_weave_radps": 0.4},
    },
}


def _collided(brain):
    cell = Cell(4.0, 0.5, 3, sim=SimParams(duration_s=30.0, yaw_rad=(0.0, 1.0, 2.0)), brain=brain)
    return [m["seed"] for m in simulate(cell, SEEDS) if m["collided"]]


def test_the_seeds_collide_without_the_pieces():
    assert len(_collided(BASE)) >= 5


@pytest.mark.parametrize("piece", list(PIECES))
def test_with_the_piece_on_they_no_longer_collide(piece):
    assert len(_collided(PIECES[piece])) <= 1
