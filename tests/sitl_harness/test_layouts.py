import numpy as np
import pytest

from sitl_harness.layouts import min_start_spacing_m, start_positions_ne_m


def test_up_to_four_drones_keep_the_papers_corners():
    s, d = 4.0, 0.25
    corners = np.array([[d, d], [s - d, s - d], [d, s - d], [s - d, d]])
    for n in range(1, 5):
        assert np.array_equal(start_positions_ne_m(n, s, d), corners[:n])


@pytest.mark.parametrize("n", [5, 6, 8, 12, 17])
def test_larger_teams_are_evenly_spaced_on_the_inset_border(n):
    s, d = 6.0, 0.25
    p = start_positions_ne_m(n, s, d)
    assert p.shape == (n, 2)
    assert p[0] == pytest.approx([d, d])
    # on the inset square's border
    on_edge = np.isclose(p, d) | np.isclose(p, s - d)
    assert on_edge.any(axis=-1).all()
    assert ((p >= d - 1e-12) & (p <= s - d + 1e-12)).all()
    # consecutive drones (and the last to the first) are one perimeter share apart along it
    arc = 4 * (s - 2 * d) / n
    nxt = np.roll(p, -1, axis=0)
    along = np.abs(nxt - p).sum(axis=-1)  # Manhattan distance = arc length around a corner
    assert along == pytest.approx(np.full(n, arc))
    assert min_start_spacing_m(n, s, d) >= arc / np.sqrt(2) - 1e-9
    # the layout is centred: the mean position is the arena centre
    assert p.mean(axis=0) == pytest.approx([s / 2, s / 2], abs=arc)


def test_bad_layouts_refused():
    with pytest.raises(ValueError):
        start_positions_ne_m(0, 4.0, 0.25)
    with pytest.raises(ValueError):
        start_positions_ne_m(3, 0.4, 0.25)
