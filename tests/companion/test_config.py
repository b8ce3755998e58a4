"""Config: TOML in, typed config out; every bad field named; the example documents every key."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from companion import config as config_module
from companion import configfile
from companion.config import (
    CompanionConfig,
    ConfigError,
    SanityConfig,
    drone_config,
    load_config,
    parse_config,
    to_toml,
    write_config,
)
from companion.core.sanity import SanityLimits, message_problem
from companion.core.types import NeighbourMessage
from tests.support.config_strategies import tables

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "configs" / "companion.example.toml"


def _key(tmp_path: Path, mode: int = 0o600) -> Path:
    key = tmp_path / "swarm.key"
    key.write_text("00" * 32)
    key.chmod(mode)
    return key


def test_example_loads_and_documents_every_key(tmp_path):
    text = EXAMPLE.read_text()
    data = tomllib.loads(text)
    # the example's key file is optional and may not exist here: drop it to validate the rest
    data.pop("key_file", None)
    from companion.config import parse_config

    cfg = parse_config(data, base_dir=EXAMPLE.parent)
    dumped = cfg.model_dump()
    for section, value in dumped.items():
        if isinstance(value, dict):
            assert f"[{section}]" in text, section
            for key in value:
                assert f"{key} =" in text or f"# {key} =" in text, f"{section}.{key} undocumented"
        else:
            assert f"{section} =" in text or f"# {section} =" in text, section


def test_bad_file_names_each_field_and_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "node_id = 0\nspeling = 1\n"
        '[safety]\nmax_speed_mps = 50\nshutdown_action = "crash"\n'
        '[autopilot]\nconnection = "http://x"\n'
        "[arena]\nnorth_min_m = 5.0\n"
    )
    with pytest.raises(ConfigError) as err:
        load_config(bad)
    msg = str(err.value)
    for needle in (
        "node_id",
        "speling: unknown key",
        "safety.max_speed_mps",
        "(got 50)",
        "safety.shutdown_action",
        "'land', 'hold' or 'handback'",
        "autopilot.connection",
        "arena",
        str(bad),
    ):
        assert needle in msg, (needle, msg)


def test_missing_node_id_and_bad_toml(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ConfigError, match="node_id: required key is missing"):
        load_config(empty)
    with pytest.raises(ConfigError, match=r"autopilot.connection: 'tcp:1.2.3.4' needs HOST:PORT"):
        drone_config(1, autopilot={"connection": "tcp:1.2.3.4"})
    with pytest.raises(ConfigError, match=r"radio.spec: unknown radio scheme 'zenho'"):
        drone_config(1, radio={"spec": "zenho:lab/1"})
    broken = tmp_path / "broken.toml"
    broken.write_text("node_id = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")


def test_key_file_refused_when_others_can_read(tmp_path):
    key = _key(tmp_path, 0o644)
    with pytest.raises(ConfigError, match=r"key_file: .*mode 0644.*chmod 600"):
        drone_config(1, key_file=str(key))
    key.chmod(0o600)
    assert drone_config(1, key_file=str(key)).key_file == key
    with pytest.raises(ConfigError, match="cannot read key file"):
        drone_config(1, key_file=str(tmp_path / "nope.key"))


def test_relative_paths_are_relative_to_the_file(tmp_path):
    _key(tmp_path)
    cfg_path = tmp_path / "d.toml"
    cfg_path.write_text('node_id = 4\nkey_file = "swarm.key"\n[log]\npath = "logs/{node}.mcap"\n')
    cfg = load_config(cfg_path)
    assert cfg.key_file == tmp_path / "swarm.key"
    assert cfg.log_path("20260101T000000Z") == tmp_path / "logs" / "4.mcap"


def test_drone_config_round_trips_through_toml(tmp_path):
    key = _key(tmp_path)
    cfg = drone_config(
        7,
        swarm="lab",
        key_file=str(key),
        autopilot={"connection": "udpin:127.0.0.1:14570", "backend": "mavsdk"},
        radio={"spec": "zenoh:{swarm}/{node}?connect=tcp/127.0.0.1:7500"},
        log={"path": str(tmp_path / "d{node}-{utc}.mcap")},
        safety={"shutdown_action": "handback"},
    )
    assert cfg.radio_spec == "zenoh:lab/7?connect=tcp/127.0.0.1:7500"
    assert cfg.log_path("X") == tmp_path / "d7-X.mcap"
    path = write_config(cfg, tmp_path / "drone7.toml")
    assert load_config(path) == cfg
    assert isinstance(tomllib.loads(to_toml(cfg)), dict)


def test_cross_field_rules():
    with pytest.raises(ConfigError, match="nominal_speed_mps"):
        drone_config(1, task={"nominal_speed_mps": 3.0}, safety={"max_speed_mps": 2.0})
    with pytest.raises(ConfigError, match="asymptote"):
        drone_config(1, cones={"kappa_alpha": 0.5, "alpha_eq_rad": 2.0})


def test_brain_params_follow_the_config():
    cfg = drone_config(
        1,
        arena={"north_min_m": -5, "north_max_m": 5, "east_min_m": 0, "east_max_m": 4},
        ekf={
            "sigma_rssi_db": 3.0,
            "max_neighbours": 5,
            "neighbour_timeout_s": 1.5,
            "hypotheses": 8,
            "hypothesis_memory_s": 3.0,
        },
        cones={
            "search_step_deg": 10.0,
            "escape_speeds_mps": [1.0, 1.2],
            "max_escape_speed_mps": 1.5,
        },
        task={"policy": "combined", "safe_distance_m": 0.5, "avoidance": False},
        safety={"max_speed_mps": 1.8},
    )
    assert isinstance(cfg, CompanionConfig)
    bp = cfg.brain_params()
    assert bp.models.rssi.sigma_dbm == 3.0 and bp.n_slots == 5 and bp.silence_timeout_s == 1.5
    assert bp.cones.step_deg == 10.0 and bp.cones.escape_speeds_mps == (1.0, 1.2)
    assert bp.task.policy == "combined" and bp.task.d_safe_m == 0.5
    assert bp.task.avoidance is False and drone_config(1).brain_params().task.avoidance
    assert bp.max_command_speed_mps == 1.8
    assert bp.task.arena.area_m2 == pytest.approx(40.0)
    assert (bp.hypotheses, bp.hypothesis_memory_s) == (8, 3.0)
    # the paper's one filter with the paper's method
    assert drone_config(1, task={"method": "paper"}).brain_params().hypotheses == 1
    assert set(bp.task.arena.vertices_ne_m) == {(-5, 0), (-5, 4), (5, 4), (5, 0)}


def test_check_config_cli_exit_codes(tmp_path):
    good = write_config(drone_config(2), tmp_path / "good.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("node_id = 300\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ok = subprocess.run(
        [sys.executable, "-m", "swarmlink", "check-config", str(good)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert ok.returncode == 0, ok.stderr
    assert "node 2" in ok.stdout
    no = subprocess.run(
        [sys.executable, "-m", "swarmlink", "check-config", str(bad)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert no.returncode == 2
    assert "node_id" in no.stderr and "254" in no.stderr
    grammar = write_config(
        drone_config(2, radio={"spec": "mem:no/slash/here"}), tmp_path / "g.toml"
    )
    no = subprocess.run(
        [sys.executable, "-m", "swarmlink", "check-config", str(grammar)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert no.returncode == 2 and "radio.spec: malformed mem spec" in no.stderr


def _load_toml(tmp_path: Path, text: str) -> CompanionConfig:
    path = tmp_path / "d.toml"
    path.write_text(text)
    return load_config(path)


def test_sanity_defaults_are_the_core_limits():
    assert drone_config(1).sanity.limits() == SanityLimits()
    fields = {f.name for f in dataclasses.fields(SanityLimits)}
    assert set(SanityConfig.model_fields) == fields  # every limit can be configured
    data = tomllib.loads(EXAMPLE.read_text())
    data.pop("key_file", None)
    # the example's [sanity] lists the defaults: it must not drift from SanityLimits
    assert parse_config(data, base_dir=EXAMPLE.parent).sanity.limits() == SanityLimits()


def test_sanity_section_sets_the_limits_messages_are_checked_against(tmp_path):
    cfg = _load_toml(tmp_path, "node_id = 1\n[sanity]\nmax_speed_mps = 5.0\n")
    limits = cfg.sanity.limits()
    assert limits == dataclasses.replace(SanityLimits(), max_speed_mps=5.0)
    fast = NeighbourMessage(2, 1, vx_body_mps=6.0, vy_body_mps=0.0, yaw_rad=0.0, height_m=1.0)
    slow = dataclasses.replace(fast, vx_body_mps=4.0)
    assert message_problem(fast, limits) == "speed"
    assert message_problem(slow, limits) is None
    assert message_problem(fast) is None  # the default limits accept 6 m/s


@pytest.mark.parametrize(
    ("section", "needle"),
    [
        ("min_height_m = 600.0", "sanity: min_height_m (600.0) must be below max_height_m (500.0)"),
        ("min_height_m = 5.0\nmax_height_m = 5.0", "min_height_m (5.0) must be below max_height_m"),
        ("min_rssi_dbm = 30.0", "sanity: min_rssi_dbm (30.0) must be below max_rssi_dbm (20.0)"),
        ("max_speed_mps = -1.0", "sanity.max_speed_mps: Input should be greater than 0"),
        ("max_speed_mps = 1.5", "sanity.max_speed_mps (1.5) must exceed safety.max_speed_mps"),
        ("max_abs_yaw_rad = 1.0", "sanity.max_abs_yaw_rad: Input should be greater than or equal"),
        ("max_sped_mps = 5.0", "sanity.max_sped_mps: unknown key"),
    ],
)
def test_bad_sanity_section_is_refused_naming_the_key(tmp_path, section, needle):
    with pytest.raises(ConfigError) as err:
        _load_toml(tmp_path, f"node_id = 1\n[sanity]\n{section}\n")
    assert needle in str(err.value), str(err.value)


# -- the one TOML module (companion.configfile): round trip, every error, overrides ---------


@pytest.fixture(scope="module")
def key_files(tmp_path_factory):
    """A swarm key and a MAVLink signing key, mode 0600, for configs that name key files."""
    d = tmp_path_factory.mktemp("keys")
    swarm, signing = d / "swarm.key", d / "mavlink.key"
    for path in (swarm, signing):
        path.write_text("ab" * 32 + "\n")
        path.chmod(0o600)
    return swarm, signing


def _companion_tables(swarm_key: Path, signing_key: Path):
    return tables(
        CompanionConfig,
        {
            "autopilot.connection": st.sampled_from(
                [
                    "udpin:0.0.0.0:14550",
                    "tcp:127.0.0.1:5760",
                    "udpin://0.0.0.0:14540",
                    "serial:/dev/ttyAMA0:921600",
                ]
            ),  # fmt: skip
            "radio.spec": st.sampled_from(
                [
                    "zenoh:{swarm}/{node}?connect=tcp/127.0.0.1:7447",
                    "ble:hci0",
                    "uwb-linktrack:/dev/ttyUSB0,921600",
                ]
            ),  # fmt: skip
            "key_file": st.sampled_from([None, str(swarm_key)]),
            "autopilot.signing_key_file": st.sampled_from([None, str(signing_key)]),
        },
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(data=st.data())
def test_any_accepted_config_dumps_and_loads_back_equal(key_files, tmp_path_factory, data):
    # as `load_config` returns it: relative paths taken from the file's directory (absolute)
    raw = data.draw(_companion_tables(*key_files))
    try:
        cfg = parse_config(raw, base_dir=key_files[0].parent)
    except ConfigError:
        reject()
    # a file without [log] keeps the default log path relative to the working directory (where
    # the daemon writes it); the dump spells it absolute: the same place
    cfg = cfg.model_copy(
        update={"log": cfg.log.model_copy(update={"path": cfg.log.path.absolute()})}
    )
    text = to_toml(cfg)
    assert parse_config(tomllib.loads(text)) == cfg
    assert parse_config(tomllib.loads(text)).brain_params() == cfg.brain_params()
    path = tmp_path_factory.mktemp("rt") / "drone.toml"
    assert load_config(write_config(cfg, path)) == cfg


def test_strings_with_newlines_quotes_and_controls_stay_valid_toml(tmp_path):
    odd = 'a "quoted"\nline\\with\ttab\x01\x7f and ünïcode'
    cfg = drone_config(1, log={"path": f"/tmp/{odd}.mcap"})
    assert load_config(write_config(cfg, tmp_path / "d.toml")) == cfg
    data = {"s": odd, "t": {"k.with dot": [1, 2.5, "x"], "inf": math.inf}, "rows": [{"a": 1}]}
    assert tomllib.loads(configfile.dumps(data)) == data
    assert tomllib.loads(configfile.dumps(data, header="two\nlines")) == data


def test_merge_overrides_and_set_items():
    base = {"a": 1, "s": {"x": 1, "y": {"z": 2}}}
    merged = configfile.merge_overrides(base, {"s.y.z": 3, "s": {"x": 5}, "t.u": True})
    assert merged == {"a": 1, "s": {"x": 5, "y": {"z": 3}}, "t": {"u": True}}
    assert base == {"a": 1, "s": {"x": 1, "y": {"z": 2}}}  # not modified
    assert configfile.parse_set(["a.b=0.2", "c=word", 'd="q"', "e=[1, 2]"]) == {
        "a.b": 0.2, "c": "word", "d": "q", "e": [1, 2],
    }  # fmt: skip
    with pytest.raises(ValueError, match="KEY=VALUE"):
        configfile.parse_set(["novalue"])


def test_every_problem_is_reported_with_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("node_id = 0\n[rates]\nradio_hz = 0.0\n[ekf]\nhypotheses = 99\nnope = 1\n")
    with pytest.raises(ConfigError) as err:
        load_config(bad)
    msg = str(err.value)
    assert msg.startswith(f"{bad}: 4 problem(s) in the configuration:")
    for field in ("node_id:", "rates.radio_hz:", "ekf.hypotheses:", "ekf.nope: unknown key"):
        assert f"\n  {field}" in msg, (field, msg)


def test_method_paper_and_nothing_else_is_the_papers_brain_params():
    from companion.core.brain import BrainParams
    from companion.core.cones import ConeParams
    from companion.core.task import Arena, TaskParams

    cfg = drone_config(1, task={"method": "paper"})
    # the dataclass defaults (the paper's method), with only what describes this deployment
    # (drone radius, arena, filter slots) from the config
    paper = BrainParams(
        cones=ConeParams(radius_m=cfg.cones.drone_radius_m),
        task=TaskParams(arena=Arena(cfg.arena.vertices_ne_m)),
        n_slots=cfg.ekf.max_neighbours,
    )
    assert cfg.brain_params() == paper


def test_the_default_method_fills_unset_keys_and_explicit_keys_win(tmp_path):
    from companion.core.methods import DEFAULT_METHOD, METHODS, with_method

    default = drone_config(1).brain_params()
    paper = drone_config(1, task={"method": "paper"}).brain_params()
    assert drone_config(1).task.method == DEFAULT_METHOD
    assert default == with_method(paper, DEFAULT_METHOD) != paper
    assert default.hypotheses == METHODS[DEFAULT_METHOD]["hypotheses"] > 1
    # an explicit key wins over the method, from a dict or from a file; the rest stays
    one = drone_config(1, ekf={"hypotheses": 1}).brain_params()
    assert one.hypotheses == 1 and one.task.policy == default.task.policy
    text = 'node_id = 1\n[ekf]\nhypotheses = 1\n[task]\npolicy = "paper"\n'
    from_file = _load_toml(tmp_path, text).brain_params()
    assert (from_file.hypotheses, from_file.task.policy) == (1, "paper")
    assert from_file.yaw_rate_model == default.yaw_rate_model
    # and "paper" with explicit keys is the paper plus exactly those keys
    more = drone_config(1, task={"method": "paper"}, ekf={"yaw_rate_model": True}).brain_params()
    assert more == dataclasses.replace(paper, yaw_rate_model=True)
    with pytest.raises(ConfigError, match=r"task\.method.*unknown method 'fast'.*paper"):
        drone_config(1, task={"method": "fast"})


def test_written_configs_keep_the_method_deciding_what_was_left_unset(tmp_path):
    from companion.operator import DaemonParams

    cfg = drone_config(1, ekf={"sigma_rssi_db": 4.0})
    back = load_config(write_config(cfg, tmp_path / "d.toml"))
    assert back.brain_params() == cfg.brain_params()
    assert "hypotheses" not in back.ekf.model_fields_set
    text = (tmp_path / "d.toml").read_text()
    assert "hypotheses =" not in text and 'method = "swarmlink"' in text
    # a parameter set from the ground station changes that key, not the method's others
    applied = []
    params = DaemonParams(lambda: cfg, lambda new, *rest: applied.append(new))
    params.set("SWL_SPEED", 0.4, "test")
    (new,) = applied
    assert new.task.nominal_speed_mps == pytest.approx(0.4)
    want = dataclasses.replace(
        cfg.brain_params(), task=dataclasses.replace(cfg.brain_params().task, v_nominal_mps=0.4)
    )
    assert new.brain_params() == want
    # and it shows what is in force: the method's hypotheses where the config left them unset
    shown = DaemonParams(lambda: cfg, lambda *a: None)
    assert shown.get("SWL_HYPOTHESES") == cfg.brain_params().hypotheses > 1
    paper = drone_config(1, task={"method": "paper"})
    assert DaemonParams(lambda: paper, lambda *a: None).get("SWL_HYPOTHESES") == 1
    assert cfg.in_force("ekf", "sigma_rssi_db") == 4.0 and cfg.in_force("task", "policy") == (
        cfg.brain_params().task.policy
    )


def test_the_example_sets_nothing_a_method_decides():
    """A key some method sets, written in the example, would override that method for
    everyone who copies the file: every such key stays commented out."""
    from companion.config import brain_paths
    from companion.core.methods import METHODS

    data = tomllib.loads(EXAMPLE.read_text())
    decided = {
        (section, key)
        for (section, key), path in brain_paths().items()
        for method in METHODS
        if config_module._method_value(method, path)[0]
    }
    assert ("ekf", "hypotheses") in decided and ("ekf", "hypothesis_memory_s") in decided
    assert sorted(k for k in decided if k[1] in data.get(k[0], {})) == []


def test_brain_keys_default_to_the_brain_parameters():
    """The config's defaults are BrainParams's (one place), slots included."""
    from companion.config import brain_paths
    from companion.core.brain import BrainParams

    cfg = drone_config(1, task={"method": "paper"})
    paper = BrainParams()
    assert len(brain_paths()) > 30
    for (section, key), path in brain_paths().items():
        want = paper
        for name in path.split("."):
            want = getattr(want, name)
        assert cfg.in_force(section, key) == want, f"{section}.{key}"
    assert cfg.brain_params().n_slots == paper.n_slots == cfg.ekf.max_neighbours


def test_check_config_prints_every_value_in_force_and_where_it_came_from(tmp_path, capsys):
    from companion import cli

    path = tmp_path / "d.toml"
    path.write_text("node_id = 3\n[ekf]\nsigma_rssi_db = 4.0\n[rates]\ncontrol_hz = 20.0\n")
    args = argparse.Namespace(_command="check-config", config=path)
    assert cli.run(args) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith(f"{path}: OK: node 3")
    cfg = load_config(path)
    lines = out[1:]
    dumped = cfg.model_dump()
    n_keys = sum(len(v) if isinstance(v, dict) else 1 for v in dumped.values())
    assert len(lines) == n_keys > 70  # every key, once
    assert len({line.split(" = ")[0] for line in lines}) == n_keys
    assert "  node_id = 3  (file)" in lines
    assert "  ekf.sigma_rssi_db = 4.0  (file)" in lines
    assert "  rates.control_hz = 20.0  (file)" in lines
    assert "  rates.radio_hz = 5.0  (default)" in lines
    method = cfg.brain_params()
    assert f"  ekf.hypotheses = {method.hypotheses}  (method swarmlink)" in lines
    assert f"  ekf.hypothesis_memory_s = {method.hypothesis_memory_s}  (method swarmlink)" in lines
    assert "  task.policy = 'paper'  (default)" in lines  # the method leaves the rule alone
    # what is printed is what flies: every Brain key as the Brain gets it
    assert method.models.rssi.sigma_dbm == 4.0 and method.hypotheses > 1
