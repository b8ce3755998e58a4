"""Scenario files and `swarmlink sim` options: defaults, precedence, errors, homes, configs."""

from __future__ import annotations

import argparse
import io
import math
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st

from sitl_harness.errors import ParameterError
from sitl_harness.fullstack.cli import configure, scenario_from_args
from sitl_harness.fullstack.launchers import (
    BuiltinLauncher,
    DroneSlot,
    LaunchContext,
    ne_to_lat_lon,
    start_positions,
)
from sitl_harness.fullstack.run import SwarmRun
from sitl_harness.fullstack.scenario import (
    Scenario,
    ScenarioError,
    derive_seeds,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
)
from tests.support.config_strategies import tables

SCENARIOS = Path(__file__).resolve().parents[3] / "configs" / "scenarios"


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    configure(parser)
    return parser.parse_args(list(argv))


def test_default_file_is_the_defaults_and_round_trips():
    scenario = load_scenario(SCENARIOS / "default.toml")
    assert scenario == Scenario()
    assert scenario.drones == 3 and scenario.arena_m == 4.0 and scenario.duration_s <= 90
    assert parse_scenario(tomllib.loads(scenario_to_toml(scenario))) == scenario
    for path in SCENARIOS.glob("*.toml"):
        if path.name != "ardupilot.toml":  # needs a binary path
            load_scenario(path)


def test_precedence_file_then_options_then_set(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("drones = 4\narena_m = 6.0\n[channel]\nloss_prob = 0.1\n")
    sc = scenario_from_args(
        _args("--scenario", str(path), "--drones", "2", "--no-avoidance",
              "--set", "channel.rssi_noise_db=2.5", "--set", "daemon.task.policy=\"combined\"")
    )  # fmt: skip
    assert sc.drones == 2 and sc.arena_m == 6.0 and not sc.avoidance
    assert sc.channel.loss_prob == 0.1 and sc.channel.rssi_noise_db == 2.5
    assert sc.daemon == {"task": {"policy": "combined"}}


def test_bad_keys_and_values_are_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("dornes = 3\narena_m = -1\n[channel]\nloss_prob = 2\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    text = str(info.value)
    assert "dornes: unknown key" in text and "arena_m" in text and "channel.loss_prob" in text
    with pytest.raises(ScenarioError, match="ardupilot.binary"):
        scenario_from_args(_args("--autopilot", "ardupilot"))
    (tmp_path / "arducopter").write_text("not a program")
    with pytest.raises(ScenarioError, match="not an executable file"):
        scenario_from_args(_args("--autopilot", "ardupilot", "--sitl-binary",
                                 str(tmp_path / "arducopter")))  # fmt: skip
    with pytest.raises(ScenarioError, match="KEY=VALUE"):
        scenario_from_args(_args("--set", "nothing"))
    with pytest.raises(ScenarioError, match="not valid TOML"):
        (tmp_path / "broken.toml").write_text("drones = [")
        load_scenario(tmp_path / "broken.toml")


def test_start_positions():
    homes = start_positions(3, 4.0, 0.4, 0.5)
    assert homes == [(0.4, 0.4), (3.6, 3.6), (0.4, 3.6)]
    many = start_positions(20, 12.0, 0.5, 0.5)
    assert len(set(many)) == 20
    assert all(0.5 <= n <= 11.5 and 0.5 <= e <= 11.5 for n, e in many)
    with pytest.raises(ParameterError, match="do not fit"):
        start_positions(30, 4.0, 0.4, 0.5)
    with pytest.raises(ParameterError, match="no room"):
        start_positions(2, 1.0, 0.5, 0.1)


def test_seeds_are_independent_and_reproducible():
    a, b = derive_seeds(7, 3), derive_seeds(7, 3)
    assert a == b and len(set(a["vehicles"]) | {a["air"]}) == 4
    assert derive_seeds(8, 3)["air"] != a["air"]


def test_lat_lon_conversion_is_metric():
    lat0, lon0 = ne_to_lat_lon(0.0, 0.0)
    lat1, lon1 = ne_to_lat_lon(100.0, 100.0)
    assert (lat1 - lat0) * 111_320.0 == pytest.approx(100.0)
    assert (lon1 - lon0) * 111_320.0 * math.cos(math.radians(lat0)) == pytest.approx(100.0)


def test_daemon_config_is_valid_for_every_drone(tmp_path):
    from companion.config import load_config, write_config

    sc = Scenario(drones=3, daemon={"rates": {"control_hz": 20.0}})
    run = SwarmRun(sc, tmp_path, stream=open(tmp_path / "live.txt", "w"))  # noqa: SIM115
    ctx = LaunchContext(sc.swarm, "tcp/127.0.0.1:7447", tmp_path)
    launcher = BuiltinLauncher(ctx, [15000, 15001, 15002])
    run._write_keys()
    for slot in run.slots:
        cfg = run.daemon_config(slot, launcher, ctx.zenoh_endpoint)
        back = load_config(write_config(cfg, tmp_path / f"d{slot.node_id}.toml"))
        assert back.node_id == slot.node_id and back.flight.arm_and_takeoff
        assert back.autopilot.connection == f"tcp:127.0.0.1:{15000 + slot.index}"
        assert back.radio_spec == f"zenoh:sim/{slot.node_id}?connect=tcp/127.0.0.1:7447"
        assert back.rates.control_hz == 20.0 and back.cones.drone_radius_m == 0.25
        assert (back.arena.north_max_m, back.arena.east_max_m) == (4.0, 4.0)
        assert back.key_file == run.key_path(slot) == tmp_path / "keys" / "swarm.key"
        assert back.key_file.stat().st_mode & 0o777 == 0o600
        # the built-in vehicle's MAVLink link is signed, one key per drone, required both ends
        key = tmp_path / "keys" / f"mavlink{slot.node_id}.key"
        assert back.autopilot.signing_key_file == key and back.autopilot.require_signing
        assert key.stat().st_mode & 0o777 == 0o600
        assert back.autopilot.signing() is not None
    keys = {(tmp_path / "keys" / f"mavlink{n}.key").read_text() for n in (1, 2, 3)}
    assert len(keys) == 3
    run.stream.close()
    assert isinstance(run.slots[0], DroneSlot)


def test_mavlink_signing_is_on_with_the_builtin_vehicle_only(tmp_path):
    sc = Scenario(drones=2)
    assert sc.mavlink_signing is None and sc.signs_mavlink
    run = SwarmRun(sc, tmp_path / "on", stream=io.StringIO())
    ctx = LaunchContext(sc.swarm, "tcp/127.0.0.1:7447", tmp_path)
    launcher = BuiltinLauncher(ctx, [15000, 15001], signing_key=run.signing_key_path)
    argv = launcher.autopilot_children(run.slots[1])[0].argv
    at = argv.index("--signing-key")
    assert argv[at + 1] == str((tmp_path / "on" / "keys" / "mavlink2.key").absolute())
    assert "--require-signing" in argv

    off = SwarmRun(Scenario(drones=2, mavlink_signing=False), tmp_path / "off", io.StringIO())
    off.prepare_out_dir()
    off._write_keys()
    assert sorted(p.name for p in (tmp_path / "off" / "keys").iterdir()) == ["swarm.key"]
    cfg = off.daemon_config(off.slots[0], launcher, ctx.zenoh_endpoint)
    assert cfg.autopilot.signing_key_file is None
    assert (
        "--signing-key"
        not in BuiltinLauncher(ctx, [15000, 15001]).autopilot_children(off.slots[0])[0].argv
    )

    binary = tmp_path / "arducopter"
    binary.write_text("#!/bin/sh\n")
    binary.chmod(0o755)
    ap = {"autopilot": "ardupilot", "ardupilot": {"binary": str(binary)}}
    assert not parse_scenario(ap).signs_mavlink  # SITL keys are the user's to set up
    with pytest.raises(ScenarioError, match="mavlink_signing is wired for the built-in"):
        parse_scenario({**ap, "mavlink_signing": True})


def test_out_dir_reuse(tmp_path):

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(ScenarioError, match="not empty"):
        SwarmRun(Scenario(), foreign, io.StringIO()).prepare_out_dir()
    assert (foreign / "thesis.tex").exists()
    previous = tmp_path / "previous"
    (previous / "logs").mkdir(parents=True)
    for name in ("scenario.toml", "drone4.mcap", "logs/daemon4.log", "notes.txt"):
        (previous / name).write_text("old")
    SwarmRun(Scenario(), previous, io.StringIO()).prepare_out_dir()
    assert sorted(p.name for p in previous.iterdir()) == ["notes.txt"]


def test_cli_refuses_a_bad_scenario_before_starting(tmp_path, capsys):
    from sitl_harness.fullstack.cli import EXIT_BAD_SCENARIO, run

    out = tmp_path / "never"
    args = _args("--drones", "30", "--arena", "2", "--out", str(out))
    assert run(args) == EXIT_BAD_SCENARIO
    assert "do not fit" in capsys.readouterr().err
    assert run(_args("--set", "daemon.task.nominal_speed_mps=9.0", "--out", str(out))) == 2
    assert "exceeds safety.max_speed_mps" in capsys.readouterr().err
    assert not out.exists()  # nothing was started or written


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(data=st.data())
def test_any_accepted_scenario_dumps_and_loads_back_equal(tmp_path_factory, data):
    executable = st.sampled_from([None, sys.executable])
    raw = data.draw(
        tables(
            Scenario,
            {
                "ardupilot.binary": executable,
                "px4.binary": executable,
                "ardupilot.defaults": st.sampled_from([None, str(SCENARIOS / "default.toml")]),
            },
        )
    )
    try:
        scenario = parse_scenario(raw)
    except ScenarioError:
        reject()
    text = scenario_to_toml(scenario)
    assert text.startswith("# resolved scenario")
    assert parse_scenario(tomllib.loads(text)) == scenario
    path = tmp_path_factory.mktemp("rt") / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    assert load_scenario(path) == scenario


def test_every_problem_is_named_with_the_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('drones = 0\nradio = "sonar"\n[vehicle]\nrate_hz = 1.0\n[daemon]\nx = 1\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    text = str(info.value)
    assert text.startswith(f"{path}: 3 problem(s) in the scenario:"), text
    for field in ("drones:", "radio:", "vehicle.rate_hz:"):
        assert f"\n  {field}" in text, (field, text)


def test_every_daemon_flies_the_scenarios_method(tmp_path):
    from companion.config import load_config, write_config
    from companion.core.methods import DEFAULT_METHOD

    assert Scenario().method == DEFAULT_METHOD
    ctx = LaunchContext("sim", "tcp/127.0.0.1:7447", tmp_path)
    launcher = BuiltinLauncher(ctx, [15000, 15001])
    brains = {}
    for argv in ([], ["--set", 'method="paper"'], ["--no-avoidance"]):
        sc = scenario_from_args(_args("--drones", "2", *argv))
        out = tmp_path / str(len(brains))
        out.mkdir()
        run = SwarmRun(sc, out, stream=io.StringIO())
        run._write_keys()
        (slot,) = run.slots[:1]
        cfg = load_config(write_config(run.daemon_config(slot, launcher, ctx.zenoh_endpoint),
                                       tmp_path / f"d{len(brains)}.toml"))  # fmt: skip
        assert cfg.task.method == sc.method
        brains[" ".join(argv) or "default"] = cfg.brain_params()
    default, paper, blind = brains.values()
    assert default != paper and paper.hypotheses == 1 and paper.task.policy == "paper"
    # --no-avoidance keeps the default method, without the cones
    assert not blind.task.avoidance and blind.hypotheses == default.hypotheses
    with pytest.raises(ScenarioError, match="unknown method 'papers'.*known: paper, swarmlink"):
        scenario_from_args(_args("--set", 'method="papers"'))
