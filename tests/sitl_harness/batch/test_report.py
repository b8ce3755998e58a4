"""The campaign report's collision rate (collisions per flight hour, exact Poisson interval)
and its team-size figure, on a tiny campaign run end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sitl_harness.batch.campaign import run_campaign
from sitl_harness.batch.campaign_file import load_campaign
from sitl_harness.batch.report import (
    collision_rate,
    poisson_interval,
    team_size_lines,
    write_report,
)
from sitl_harness.batch.store import ResultStore

TEAMS = """
[campaign]
name = "tiny_teams"
seed = 5
runs = 3
team_sizes = [2, 3, 4]
baseline = "no_avoidance"
[[configs]]
id = 1
arena_side_m = 2.0
diameter_m = 0.3
[defaults]
sim = { duration_s = 6.0 }
[variants.avoidance]
[variants.no_avoidance]
avoidance = false
"""


def _g3(v: float) -> str:  # the table's number format
    return f"{v:.0f}" if v >= 100 else f"{v:.3g}"


def _poisson_cdf(k: int, mu: float) -> float:
    return sum(math.exp(-mu) * mu**i / math.factorial(i) for i in range(k + 1))


@pytest.mark.parametrize("k", [0, 1, 3, 12])
def test_poisson_interval_is_the_exact_garwood_interval(k):
    hours = 2.5
    lo, hi = poisson_interval(k, hours)
    # the upper mean leaves 2.5 % below k+1 events; the lower one 2.5 % at k or above
    assert _poisson_cdf(k, hi * hours) == pytest.approx(0.025, abs=1e-9)
    if k == 0:
        assert lo == 0.0 and hi == pytest.approx(math.log(40) / hours, rel=1e-9)
    else:
        assert 1 - _poisson_cdf(k - 1, lo * hours) == pytest.approx(0.025, abs=1e-9)
    if k == 1:  # closed form: P(N >= 1) = 1 - exp(-mu) = 0.025
        assert lo == pytest.approx(-math.log(0.975) / hours, rel=1e-9)
    assert lo <= k / hours <= hi


def test_collision_rate_counts_collided_runs_over_flight_hours():
    rate = collision_rate([3600.0, 1800.0, 900.0, 900.0], [True, False, True, False])
    assert (rate.collisions, rate.flight_hours, rate.per_hour) == (2, 2.0, 1.0)
    assert (rate.lo, rate.hi) == poisson_interval(2, 2.0)
    assert collision_rate([0.0], [True]).per_hour is None


def _row(variant, config, team, run, ft, collided, diameter=0.5, density=0.0368):
    return dict(
        variant=variant, config=config, team_size=team, run=run, flight_time_s=ft,
        collided=collided, diameter_m=diameter, density=density,
    )  # fmt: skip


def test_team_size_families_follow_the_density_when_each_config_holds_one_team():
    rows = [
        _row(v, 100 + n, n, i, 60.0 + i, i == 0)
        for v in ("a", "b")
        for n in (2, 3, 5)
        for i in range(4)
    ] + [_row("a", 7, 2, i, 30.0, True, diameter=0.3, density=0.0133) for i in range(2)]
    lines = team_size_lines(rows)
    assert {ln.family for ln in lines} == {"0.5 m MAVs, density 0.0368"}  # 1 team size: left out
    a = next(ln for ln in lines if ln.variant == "a")
    assert a.team_sizes == (2, 3, 5) and a.runs == (4, 4, 4)
    hours = (60 + 61 + 62 + 63) / 3600
    assert a.per_hour == pytest.approx((1 / hours,) * 3)
    assert (a.per_hour_lo[0], a.per_hour_hi[0]) == pytest.approx(poisson_interval(1, hours))
    assert a.flight_time_s == pytest.approx((61.5,) * 3)
    # two team sizes are no team-size plot
    assert team_size_lines([r for r in rows if r["team_size"] != 5]) == []


def test_report_of_a_tiny_team_campaign_has_the_rate_column_and_the_team_size_figure(
    tmp_path: Path,
):
    path = tmp_path / "teams.toml"
    path.write_text(TEAMS)
    out = tmp_path / "out"
    assert run_campaign(load_campaign(path), out, jobs=1, quiet=True)["simulated"] == 18
    store = ResultStore(out, create=False)
    try:
        rows = store.rows()
    finally:
        store.close()
    write_report(out, quiet=True)
    summary = json.loads((out / "summary.json").read_text())
    text = (out / "tables.txt").read_text()
    assert "collisions / h (95 %)" in text.splitlines()[1]
    for s in summary:
        cell = [r for r in rows if (r["variant"], r["team_size"]) == (s["variant"], s["team_size"])]
        k = sum(r["collided"] for r in cell)
        hours = sum(r["flight_time_s"] for r in cell) / 3600
        assert (s["collisions"], s["flight_hours"]) == (k, pytest.approx(hours))
        assert s["collisions_per_hour"] == pytest.approx(k / hours)
        lo, hi = poisson_interval(k, hours)
        assert s["collisions_per_hour_95"] == pytest.approx([lo, hi])
        assert f"{_g3(k / hours)} ({_g3(lo)}-{_g3(hi)})" in text
    lines = team_size_lines(rows)
    assert {(ln.family, ln.variant) for ln in lines} == {
        ("config 1", "avoidance"),
        ("config 1", "no_avoidance"),
    }
    assert all(ln.team_sizes == (2, 3, 4) and ln.runs == (3, 3, 3) for ln in lines)
    assert (out / "team_size.png").stat().st_size > 10_000
    # a figure with nothing to show leaves no stale file of an earlier report behind
    (out / "noise_case_studies.png").write_bytes(b"stale")
    write_report(out, quiet=True)
    assert not (out / "noise_case_studies.png").exists()
