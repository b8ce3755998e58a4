"""`swarmlink experiment circle` writes the metrics, the resolved configuration and the figure."""

from __future__ import annotations

import json

from swarmlink.cli import main


def test_circle_experiment_writes_metrics_config_and_figure(tmp_path, capsys):
    out = tmp_path / "circle"
    code = main(["experiment", "circle", "--seeds", "4", "--first-seed", "7", "--out", str(out)])
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "ekf_range_rmse_m",
        "ld_inversion_range_rmse_m",
        "bearing_rmse_rad",
        "convergence_time_s",
        "seeds",
    ):
        assert key in metrics
    assert metrics["seeds"] == [7, 8, 9, 10]
    assert metrics["ekf_range_rmse_m"] < metrics["ld_inversion_range_rmse_m"]
    config = json.loads((out / "config.json").read_text())
    assert config["seeds"] == [7, 8, 9, 10]
    assert config["scenario"]["rate_hz"] == 5.0
    png = (out / "circle.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 20_000
    printed = capsys.readouterr().out
    assert "range RMSE" in printed and "metrics.json" in printed


def test_circle_experiment_is_reproducible_and_uwb_runs_without_rssi(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        assert main(["experiment", "circle", "--seeds", "2", "--out", str(out), "--no-plot"]) == 0
    assert (a / "metrics.json").read_text() == (b / "metrics.json").read_text()
    u = tmp_path / "u"
    assert (
        main(
            ["experiment", "circle", "--seeds", "2", "--range", "uwb", "--out", str(u), "--no-plot"]
        )
        == 0
    )
    metrics = json.loads((u / "metrics.json").read_text())
    assert metrics["ld_inversion_range_rmse_m"] is None and metrics["range_source"] == "uwb"


def test_circle_experiment_rejects_bad_input(tmp_path, capsys):
    assert main(["experiment", "circle", "--seeds", "0", "--out", str(tmp_path)]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["experiment", "circle", "--duration", "-5", "--out", str(tmp_path)]) == 2
    assert "duration_s" in capsys.readouterr().err
