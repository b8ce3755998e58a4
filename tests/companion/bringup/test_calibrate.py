"""Calibration recovers known Pn, gamma and lobes from data drawn from the simulator's channel."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

pytest.importorskip("scipy")

from companion.bringup import calibrate  # noqa: E402
from companion.config import EkfConfig  # noqa: E402
from sitl_harness.channel import ChannelParams, sample_links  # noqa: E402

TRUE_LOBES = (2.0, -1.0, 0.5, 1.5, -0.8, 0.3)


def walk_around(params: ChannelParams, n: int, seed: int) -> calibrate.Samples:
    """A drone carried in circles around a fixed receiver (paper sec. 3.2), heading fixed."""
    rng = np.random.default_rng(seed)
    radius = rng.choice([0.5, 1.0, 2.0, 3.0, 5.0, 8.0], size=n)
    angle = rng.uniform(-math.pi, math.pi, size=n)
    pos = np.zeros((n, 2, 2))  # receiver 0 at the origin, transmitter 1 on the circle
    pos[:, 1, 0] = radius * np.cos(angle)
    pos[:, 1, 1] = radius * np.sin(angle)
    yaw = np.zeros((n, 2))
    height = np.ones((n, 2))
    links = sample_links(params, rng, pos, height, yaw)
    return calibrate.Samples(
        links.true_range_m[:, 0, 1], links.rssi_dbm[:, 0, 1], links.bearing_rad[:, 0, 1]
    )


def write_csv(path, samples: calibrate.Samples, degrees: bool = False) -> None:
    col = "bearing_deg" if degrees else "bearing_rad"
    bearing = np.degrees(samples.bearing_rad) if degrees else samples.bearing_rad
    rows = [f"t_s,distance_m,rssi_dbm,{col}"]
    rows += [
        f"{i * 0.2:.1f},{d:.4f},{s:.3f},{b:.5f}"
        for i, (d, s, b) in enumerate(
            zip(samples.distance_m, samples.rssi_dbm, bearing, strict=True)
        )
    ]
    path.write_text("\n".join(rows) + "\n")


def test_recovers_log_distance_and_lobes():
    params = ChannelParams(pn_dbm=-58.0, gamma=2.6, rssi_noise_db=3.0, lobe_weights=TRUE_LOBES)
    s = walk_around(params, 4000, seed=11)
    fit = calibrate.fit_rssi_model(s.distance_m, s.rssi_dbm, s.bearing_rad)
    assert fit.pn_dbm == pytest.approx(-58.0, abs=0.3)
    assert fit.gamma == pytest.approx(2.6, abs=0.05)
    assert np.allclose(fit.lobe_weights, TRUE_LOBES, atol=0.25)
    assert fit.residual_sd_with_lobes_db == pytest.approx(3.0, abs=0.15)
    lobe_sd = math.sqrt(sum(w * w for w in TRUE_LOBES) / 2)  # the lobes add this much spread
    assert fit.residual_sd_db == pytest.approx(math.hypot(3.0, lobe_sd), abs=0.3)
    assert 3 * fit.pn_sd_dbm < 0.5 and fit.gamma_sd > 0


def test_without_lobes_or_bearings():
    params = ChannelParams(pn_dbm=-70.0, gamma=3.2, rssi_noise_db=4.0, lobes=False)
    s = walk_around(params, 2000, seed=5)
    fit = calibrate.fit_rssi_model(s.distance_m, s.rssi_dbm)
    assert (fit.pn_dbm, fit.gamma) == (pytest.approx(-70.0, abs=0.4), pytest.approx(3.2, abs=0.1))
    assert fit.residual_sd_db == pytest.approx(4.0, abs=0.2)
    assert fit.lobe_weights == () and fit.residual_sd_with_lobes_db is None


def test_cli_writes_config_snippet_and_plot(tmp_path, capsys):
    params = ChannelParams(pn_dbm=-61.0, gamma=2.2, rssi_noise_db=4.0, lobe_weights=TRUE_LOBES)
    log = tmp_path / "walk.csv"
    write_csv(log, walk_around(params, 1500, seed=2), degrees=True)
    out = tmp_path / "ekf.toml"
    args = _parse(["calibrate", str(log), "--out", str(out), "--lobe-order", "2"])
    assert calibrate.run(args) == 0
    ekf = tomllib.loads(out.read_text())["ekf"]
    EkfConfig(**ekf)  # the daemon accepts it as it is
    assert ekf["rssi_at_1m_dbm"] == pytest.approx(-61.0, abs=0.6)
    assert ekf["path_loss_exponent"] == pytest.approx(2.2, abs=0.1)
    assert "a2 = " in out.read_text() and "a3" not in out.read_text()
    png = log.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "rssi_at_1m_dbm" in capsys.readouterr().out


def _parse(argv):
    import argparse

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd")
    calibrate.configure(sub.add_parser("calibrate"))
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    "text, match",
    [
        ("distance,rssi\n1,2\n", "missing column"),
        ("distance_m,rssi_dbm\n1,x\n", r":2: not a number"),
        ("distance_m,rssi_dbm\n0,-60\n", "distance_m > 0"),
        ("distance_m,rssi_dbm\n1,-60\n2,-66\n", "too few"),
        ("distance_m,rssi_dbm\n" + "2,-60\n" * 10, "spread of distances"),
    ],
)
def test_bad_logs_are_refused_clearly(tmp_path, capsys, text, match):
    log = tmp_path / "bad.csv"
    log.write_text(text)
    with pytest.raises(calibrate.CalibrationError, match=match):
        s = calibrate.load_samples(log)
        calibrate.fit_rssi_model(s.distance_m, s.rssi_dbm)
    assert calibrate.run(_parse(["calibrate", str(log), "--no-plot"])) == 1
    assert "error:" in capsys.readouterr().err


def test_missing_file(tmp_path):
    with pytest.raises(calibrate.CalibrationError, match="cannot read"):
        calibrate.load_samples(tmp_path / "nope.csv")


def test_cli_updates_a_daemon_config_in_place(tmp_path):
    from pathlib import Path

    from companion.config import load_config

    example = Path(__file__).resolve().parents[3] / "configs" / "companion.example.toml"
    cfg = tmp_path / "drone.toml"
    cfg.write_text(example.read_text())
    params = ChannelParams(pn_dbm=-66.0, gamma=2.8, rssi_noise_db=3.0, lobes=False)
    log = tmp_path / "walk.csv"
    write_csv(log, walk_around(params, 1000, seed=4))
    assert calibrate.run(_parse(["calibrate", str(log), "--config", str(cfg), "--no-plot"])) == 0
    ekf = load_config(cfg).ekf
    assert ekf.rssi_at_1m_dbm == pytest.approx(-66.0, abs=0.5)
    assert ekf.path_loss_exponent == pytest.approx(2.8, abs=0.1)
    assert ekf.sigma_rssi_db == pytest.approx(3.0, abs=0.2)
    old, new = example.read_text().splitlines(), cfg.read_text().splitlines()
    assert len(old) == len(new) and sum(a != b for a, b in zip(old, new, strict=True)) == 3
    assert (tmp_path / "drone.toml.bak").read_text() == example.read_text()
    # a config without an [ekf] section gets one
    bare = tmp_path / "bare.toml"
    bare.write_text('node_id = 3\nswarm = "lab"')
    calibrate.update_config(bare, calibrate.fit_rssi_model([1, 2, 4], [-60, -66, -72]))
    assert tomllib.loads(bare.read_text())["ekf"]["rssi_at_1m_dbm"] == pytest.approx(-60.0)
