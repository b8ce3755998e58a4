"""Campaign files through the one TOML module: any accepted file dumps and loads back equal,
and every problem of a bad file is reported, named by file and key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from companion import configfile
from sitl_harness.batch.campaign_file import CampaignFile, load_campaign
from sitl_harness.errors import CampaignConfigError
from tests.support.config_strategies import tables

ROOT = Path(__file__).resolve().parents[3]
CAMPAIGNS = ROOT / "configs" / "campaigns"

few = st.integers(min_value=1, max_value=3)
team_sizes = st.lists(st.integers(min_value=1, max_value=3), min_size=1, max_size=2)
#: campaign files whose cells can be built (small runs and teams, real parameter names)
VALID = {
    "campaign.runs": few,
    "campaign.team_sizes": team_sizes,
    "campaign.baseline": st.none(),
    "configs.id": st.integers(min_value=1, max_value=4),
    "configs.arena_side_m": st.floats(min_value=1.0, max_value=10.0),
    "configs.diameter_m": st.floats(min_value=0.05, max_value=0.3),
    "variants.runs": st.none() | few,
    "variants.team_sizes": st.none() | team_sizes,
    "variants.configs": st.none(),
    "variants.compare_to": st.none(),
    "variants.sim": st.fixed_dictionaries(
        {}, optional={"duration_s": st.floats(min_value=1.0, max_value=50.0)}
    ),
    "variants.channel": st.fixed_dictionaries(
        {}, optional={"rssi_noise_db": st.floats(0.0, 10.0), "lobes": st.booleans()}
    ),
    "variants.brain": st.just({}),
    "defaults.sim": st.just({}),
    "defaults.channel": st.just({}),
    "defaults.brain": st.just({}),
    "sweeps": st.just({}),  # sweeps: test_sweeps_expand_into_named_variants
}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(raw=tables(CampaignFile))
def test_any_file_the_schema_accepts_dumps_and_loads_back_equal(raw):
    try:
        spec = CampaignFile.model_validate(raw)
    except ValueError:
        reject()
    back = tomllib.loads(configfile.dumps(spec))
    assert CampaignFile.model_validate(back) == spec


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(raw=tables(CampaignFile, VALID))
def test_any_accepted_campaign_dumps_and_loads_back_equal(tmp_path_factory, raw):
    d = tmp_path_factory.mktemp("rt")
    (d / "a.toml").write_text(configfile.dumps(raw), encoding="utf-8")
    try:
        campaign = load_campaign(d / "a.toml")
    except CampaignConfigError:
        reject()
    (d / "b.toml").write_text(configfile.dumps(campaign.spec), encoding="utf-8")
    again = load_campaign(d / "b.toml")
    assert again.spec == campaign.spec and again.tasks == campaign.tasks


@pytest.mark.parametrize("name", ["tiny.toml", "paper.toml"])
def test_example_campaigns_dump_to_the_same_cells_and_seeds(tmp_path, name):
    campaign = load_campaign(CAMPAIGNS / name)
    (tmp_path / name).write_text(configfile.dumps(campaign.spec), encoding="utf-8")
    again = load_campaign(tmp_path / name)
    assert again.spec == campaign.spec and again.tasks == campaign.tasks


def test_every_problem_is_reported_with_file_and_key(tmp_path):
    text = (CAMPAIGNS / "tiny.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        text.replace("runs = 4", "runs = 0\nrunz = 1").replace(
            "diameter_m = 0.1", "diameter_m = -1"
        )
    )
    with pytest.raises(CampaignConfigError) as err:
        load_campaign(bad)
    msg = str(err.value)
    assert msg.startswith(f"{bad}: 3 problem(s) in the campaign:"), msg
    for key in ("campaign.runs:", "campaign.runz: unknown key", "configs.1.diameter_m:"):
        assert f"\n  {key}" in msg, (key, msg)
    # after the schema: the cells' own checks, all of them too
    bad.write_text(
        text.replace("sim = { duration_s = 20.0 }", "sim = { duration = 20.0 }")
        .replace("configs = [2]", "configs = [9]")
        .replace('baseline = "no_avoidance"', 'baseline = "nothing"')
    )
    with pytest.raises(CampaignConfigError) as err:
        load_campaign(bad)
    msg = str(err.value)
    for needle in (
        "campaign.baseline: no variant named 'nothing'",
        "variants.avoidance.sim: unknown key 'duration'",
        "variants.no_avoidance.sim: unknown key 'duration'",
        "variants.no_lobes.configs: no configuration with id 9",
    ):
        assert needle in msg, (needle, msg)


SWEEP = CAMPAIGNS / "sweep_team_noise.toml"


def test_sweeps_expand_into_named_variants_sharing_seeds():
    campaign = load_campaign(SWEEP)
    names = [f"noise_team[channel.rssi_noise_db={v}]" for v in ("0", "2.5", "5", "10")]
    assert list(dict.fromkeys(t.variant for t in campaign.tasks)) == names  # base is optional
    assert len(campaign.tasks) == 4 * 3 and campaign.n_runs == 4 * 3 * 8
    cells = {t.key: t for t in campaign.tasks}
    for noise, name in zip((0.0, 2.5, 5.0, 10.0), names, strict=True):
        for m in (2, 3, 4):
            task = cells[(name, 1, m)]
            assert task.cell.channel.rssi_noise_db == noise and task.cell.team_size == m
            assert task.cell.sim.duration_s == 60.0 and len(task.runs) == 8
            assert task.seeds == cells[(names[0], 1, m)].seeds  # common random numbers
    meta = campaign.sweep_meta()["noise_team"]
    assert meta["keys"] == ["channel.rssi_noise_db", "team_size"]
    assert meta["points"][names[1]] == {"channel.rssi_noise_db": 2.5}
    # --variants takes a sweep's name for all its points, or a point on its own
    assert {t.variant for t in load_campaign(SWEEP, ["noise_team"]).tasks} == set(names)
    assert {t.variant for t in load_campaign(SWEEP, [names[2]]).tasks} == {names[2]}


def test_brain_and_sim_grids_and_their_names(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        SWEEP.read_text().replace(
            'grid = { "channel.rssi_noise_db" = [0.0, 2.5, 5.0, 10.0], team_size = [2, 3, 4] }',
            'grid = { "brain.hypotheses" = [1, 4], "brain.task.policy" = ["paper", "combined"], '
            '"sim.message_period_s" = [0.2] }\nruns = 2',
        )
    )
    campaign = load_campaign(path)
    variants = list(dict.fromkeys(t.variant for t in campaign.tasks))
    assert variants[0] == (
        "noise_team[brain.hypotheses=1,brain.task.policy=paper,sim.message_period_s=0.2]"
    )
    assert len(variants) == 4 and all(len(t.runs) == 2 and t.team_size == 2 for t in campaign.tasks)
    last = [t for t in campaign.tasks if t.variant == variants[-1]][0]
    # the sweep file's [defaults] say the paper's method; the grid's keys go over it
    assert last.cell.brain == {"method": "paper", "hypotheses": 4, "task": {"policy": "combined"}}


@pytest.mark.parametrize(
    "grid, needle",
    [
        (
            '{ "channel.rssi_noise" = [1.0] }',
            "sweeps.noise_team.grid.channel.rssi_noise: unknown key",
        ),
        ("{ colour = [1] }", "sweeps.noise_team.grid.colour: unknown parameter 'colour'"),
        ('{ "sim.duration_s" = [] }', "sweeps.noise_team.grid.sim.duration_s: an empty grid"),
        ("{ team_size = [2, 33] }", "sweeps.noise_team (noise_team) (config 1, 33 MAVs)"),
        ('{ "brain.no_such" = [1] }', "brain: unknown key 'no_such'"),
        (
            '{ "channel.gamma" = [-1.0] }',
            "sweeps.noise_team (noise_team[channel.gamma=-1]).channel",
        ),
    ],
)
def test_a_bad_grid_is_refused_naming_file_and_key(tmp_path, grid, needle):
    path = tmp_path / "bad.toml"
    text = SWEEP.read_text()
    old = 'grid = { "channel.rssi_noise_db" = [0.0, 2.5, 5.0, 10.0], team_size = [2, 3, 4] }'
    assert old in text
    path.write_text(text.replace(old, f"grid = {grid}"))
    with pytest.raises(CampaignConfigError) as err:
        load_campaign(path)
    assert str(err.value).startswith(str(path)) and needle in str(err.value), str(err.value)
