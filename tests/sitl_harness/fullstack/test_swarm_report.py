"""report.png from synthetic run data: drawn, parses as an image, survives empty inputs."""

from __future__ import annotations

import numpy as np

from companion.core.types import Rule
from ground.metrics import pair_metrics, run_metrics, square_arena, true_rel_body_m
from sitl_harness.fullstack.report import NO_COMMAND, plot_report


def _synthetic_run(seed: int = 4):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 30.0, 0.1)
    arena = square_arena(4.0)
    corners = np.array([[0.5, 0.5], [0.5, 3.5], [3.5, 3.5]])
    phase = t[:, None] / 30.0
    centre = np.array([2.0, 2.0])
    pos = corners[None] + np.sin(np.pi * phase)[..., None] * (centre - corners)[None] * 0.9
    yaw = np.zeros((t.size, 3))
    truth = true_rel_body_m(pos, yaw)
    noise = rng.normal(size=truth.shape) * np.exp(-t / 8.0)[:, None, None, None]
    est = truth + noise
    valid = np.ones(truth.shape[:-1], dtype=bool)
    valid[:20] = False
    rules = rng.choice([Rule.NONE, Rule.M1, Rule.M2], size=(t.size, 3))
    rules[:5] = NO_COMMAND
    return t, pos, yaw, arena, est, valid, rules


def test_report_draws_and_parses(tmp_path):
    import matplotlib.image

    t, pos, yaw, arena, est, valid, rules = _synthetic_run()
    metrics = run_metrics(t, pos, yaw, 0.5, arena, est, valid, rules)
    assert metrics["collided"]  # they meet at the centre
    pairs = pair_metrics(t, pos, yaw, est, valid, with_series=True)
    out = plot_report(
        tmp_path / "report.png", t, pos, ["1", "2", "3"], arena, 0.5, pairs, rules,
        metrics["collisions"],
    )  # fmt: skip
    image = matplotlib.image.imread(out)
    assert image.ndim == 3 and image.shape[0] > 500 and image.shape[1] > 900
    # not blank: the drawing has many distinct colours
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50


def test_report_with_no_estimates_or_rules(tmp_path):
    t, pos, *_ = _synthetic_run()
    out = plot_report(tmp_path / "r.png", t[:1], pos[:1], ["1", "2", "3"], square_arena(4.0), 0.5)
    assert out.stat().st_size > 1000


def test_many_drones_draw_a_band(tmp_path):
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 10.0, 0.1)
    n = 12
    pos = rng.uniform(0, 8, size=(1, n, 2)) + 0.01 * np.cumsum(rng.normal(size=(t.size, n, 2)), 0)
    yaw = np.zeros((t.size, n))
    est = true_rel_body_m(pos, yaw) + rng.normal(size=(t.size, n, n, 2))
    valid = np.ones((t.size, n, n), dtype=bool)
    valid[:, 0, 1] = False  # a pair never estimated: all NaN, must not warn
    pairs = pair_metrics(t, pos, yaw, est, valid, with_series=True)
    assert len(pairs) == n * (n - 1)
    labels = [str(k + 1) for k in range(n)]
    out = plot_report(tmp_path / "many.png", t, pos, labels, square_arena(8.0), 0.5, pairs)
    assert out.stat().st_size > 10_000
