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
from tests.config_strategies import tables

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
