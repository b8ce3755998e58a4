"""The sweeps of a campaign report: each swept metric against its parameter, with 95 % intervals.

One PNG per sweep (`sweep_NAME.png`): a column per metric (mean flight time, share of runs that
collided, range RMSE), a row per configuration; the x axis is the sweep's first grid key, and
every combination of its other keys (team size among them) is one line. Intervals are 95 %
intervals of the mean: 1.96 standard errors, and for the collided share the Wilson score
interval (which stays inside [0, 1]).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["METRICS", "SweepLine", "mean_interval", "plot_sweeps", "sweep_lines"]

#: (row column, axis label, binary?) of every plotted metric
METRICS = (
    ("flight_time_s", "mean flight time [s]", False),
    ("collided", "runs that collided [-]", True),
    ("range_rmse_m", "range RMSE [m]", False),
)


@dataclass(frozen=True)
class SweepLine:
    """One line of a sweep plot: a metric against the x parameter, other keys held."""

    config: int
    metric: str
    label: str  #: the held keys, e.g. "team_size=3"
    x: tuple[Any, ...]
    mean: tuple[float, ...]
    lo: tuple[float, ...]  #: lower end of the 95 % interval (NaN where undefined)
    hi: tuple[float, ...]  #: upper end
    runs: tuple[int, ...]


def mean_interval(values: list[float], binary: bool) -> tuple[float, float, float]:
    """(mean, low, high) of the 95 % interval of the mean of `values` (None/NaN left out)."""
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return math.nan, math.nan, math.nan
    m, n, z = float(np.mean(v)), len(v), 1.96
    if binary:  # Wilson score interval
        centre = (m + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(m * (1 - m) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        return m, centre - half, centre + half
    if n < 2:
        return m, math.nan, math.nan
    half = z * float(np.std(v, ddof=1)) / math.sqrt(n)
    return m, m - half, m + half


def sweep_lines(rows: list[dict[str, Any]], meta: dict[str, Any]) -> list[SweepLine]:
    """The lines of one sweep (`meta` as stored by the campaign: keys, points) from run rows."""
    keys: list[str] = meta["keys"]
    points: dict[str, dict[str, Any]] = meta["points"]
    x_key, held = keys[0], keys[1:]
    groups: dict[tuple[int, str, str, Any], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["variant"] not in points:
            continue
        values = {**points[r["variant"]], "team_size": r["team_size"]}
        label = ", ".join(f"{k}={values[k]:g}" if isinstance(values[k], float) else
                          f"{k}={values[k]}" for k in held)  # fmt: skip
        for metric, _, _ in METRICS:
            groups[(r["config"], metric, label, values[x_key])].append(r)
    lines: dict[tuple[int, str, str], list[tuple[Any, float, float, float, int]]]
    lines = defaultdict(list)
    for (config, metric, label, x), runs in groups.items():
        binary = dict((m, b) for m, _, b in METRICS)[metric]
        mean, lo, hi = mean_interval([r[metric] for r in runs], binary)
        lines[(config, metric, label)].append((x, mean, lo, hi, len(runs)))
    out = []
    for (config, metric, label), pts in sorted(lines.items(), key=lambda kv: str(kv[0])):
        pts.sort(key=lambda p: (not isinstance(p[0], int | float), p[0]))
        x, mean, lo, hi, n = zip(*pts, strict=True)
        out.append(SweepLine(config, metric, label, x, mean, lo, hi, n))
    return out


def plot_sweeps(out: Path, rows: list[dict[str, Any]], sweeps: dict[str, Any]) -> list[Path]:
    """Write sweep_NAME.png for every sweep with results; returns their paths."""
    import matplotlib.pyplot as plt

    paths = []
    for name, meta in sweeps.items():
        lines = sweep_lines(rows, meta)
        if not lines:
            continue
        configs = sorted({ln.config for ln in lines})
        fig, axes = plt.subplots(
            len(configs), len(METRICS), figsize=(4.2 * len(METRICS), 3.4 * len(configs)),
            squeeze=False,
        )  # fmt: skip
        x_key = meta["keys"][0]
        for i, config in enumerate(configs):
            for j, (metric, ylabel, _) in enumerate(METRICS):
                ax = axes[i][j]
                for ln in (ln for ln in lines if ln.config == config and ln.metric == metric):
                    numeric = all(isinstance(v, int | float) for v in ln.x)
                    xs = list(ln.x) if numeric else list(range(len(ln.x)))
                    yerr = np.abs(np.array([ln.mean, ln.mean]) - np.array([ln.lo, ln.hi]))
                    ax.errorbar(
                        xs, ln.mean, yerr=yerr, marker="o", capsize=3, label=ln.label or None
                    )
                    if not numeric:
                        ax.set_xticks(xs, [str(v) for v in ln.x])
                ax.set_xlabel(x_key)
                ax.set_ylabel(ylabel)
                ax.set_title(f"config {config}", fontsize=9)
                ax.grid(alpha=0.3)
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=7)
        title = meta.get("description") or name
        fig.suptitle(f"sweep {name}: {title} (95 % intervals)")
        fig.tight_layout()
        path = out / f"sweep_{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
