"""report.png of a full-stack run: where the drones flew, how wrong the estimates were, which rule.

Four panels: trajectories in the arena (start, end, collisions), range error and bearing error
over time for every ordered pair (observer -> neighbour), and a rule timeline per drone. Inputs
are the arrays `ground.metrics` works on (truth on one time grid, the metrics' per-pair
error series, rule codes per grid step), so the picture and the numbers cannot disagree.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from companion.core.task import Arena
from companion.core.types import Rule

RULE_COLOURS = {
    Rule.NONE: "#d9d9d9",
    Rule.M1: "#4c72b0",
    Rule.M2: "#dd8452",
    Rule.FALLBACK: "#c44e52",
}
NO_COMMAND = -1  #: rule code of grid steps before a drone's first command
MAX_PAIR_LINES = 12  #: more pairs than this are drawn as a median and 10-90 % band
MAX_LEGEND_DRONES = 10  #: the trajectory legend names at most this many drones


def plot_report(
    path: Path,
    t_s: ArrayLike,
    pos_ne_m: ArrayLike,
    labels: Sequence[str],
    arena: Arena,
    diameter_m: float,
    pairs: Sequence[Mapping[str, Any]] = (),
    rules: ArrayLike | None = None,
    collisions: Sequence[Mapping[str, Any]] = (),
    title: str = "swarmlink sim",
) -> Path:
    """Draw the report to `path` (PNG) and return it.

    `pairs` are `ground.metrics.pair_metrics(..., with_series=True)` rows (rx, tx index
    into `labels`, `range_err_m`, `bearing_err_rad` series on `t_s`, NaN where no estimate);
    `rules` (T, N) are `Rule` codes, `NO_COMMAND` where a drone had not commanded yet.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_ne_m, dtype=float)
    t_rel = t - t[0] if t.size else t
    fig = plt.figure(figsize=(14, 8.5), layout="constrained")
    grid = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.35], height_ratios=[1, 1, 0.8])
    ax_map = fig.add_subplot(grid[:, 0])
    ax_range = fig.add_subplot(grid[0, 1])
    ax_bearing = fig.add_subplot(grid[1, 1], sharex=ax_range)
    ax_rules = fig.add_subplot(grid[2, 1], sharex=ax_range)
    colours = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20")
    _draw_map(ax_map, p, labels, arena, diameter_m, collisions, colours)
    _draw_errors(ax_range, ax_bearing, t, t_rel, labels, pairs, collisions, colours)
    _draw_rules(ax_rules, t_rel, labels, rules)
    fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _draw_map(
    ax: Any,
    p: np.ndarray,
    labels: Sequence[str],
    arena: Arena,
    diameter_m: float,
    collisions: Sequence[Mapping[str, Any]],
    colours: Any,
) -> None:
    """Trajectories in the arena, east to the right and north up: start, end disc, collisions."""
    from matplotlib.patches import Circle, Rectangle

    sw_n, sw_e = arena.south_west_ne_m
    ax.add_patch(Rectangle((sw_e, sw_n), arena.side_m, arena.side_m, fill=False, lw=2, color="k"))
    for i, label in enumerate(labels):
        c = colours(i % colours.N)
        name = f"drone {label}" if i < MAX_LEGEND_DRONES else None
        ax.plot(p[:, i, 1], p[:, i, 0], color=c, lw=1.2, label=name)
        if p.shape[0]:
            ax.plot(p[0, i, 1], p[0, i, 0], "o", color=c, ms=7)
            ax.add_patch(Circle((p[-1, i, 1], p[-1, i, 0]), diameter_m / 2, color=c, alpha=0.4))
    for k, ev in enumerate(collisions):
        ax.plot(
            ev["east_m"], ev["north_m"], "X", color="red", ms=14, mec="k",
            label="collision" if k == 0 else None,
        )  # fmt: skip
    pad = 0.1 * arena.side_m
    ax.set_xlim(sw_e - pad, sw_e + arena.side_m + pad)
    ax.set_ylim(sw_n - pad, sw_n + arena.side_m + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title("trajectories (o start, disc end)")
    handles = ax.get_legend_handles_labels()[0]
    ax.legend(
        loc="upper center",
        bbox_to_anchor=(0.5, -0.09),
        fontsize=8,
        ncol=min(6, max(1, len(handles))),
    )
    ax.grid(alpha=0.3)


def _draw_errors(
    ax_range: Any,
    ax_bearing: Any,
    t: np.ndarray,
    t_rel: np.ndarray,
    labels: Sequence[str],
    pairs: Sequence[Mapping[str, Any]],
    collisions: Sequence[Mapping[str, Any]],
    colours: Any,
) -> None:
    """Range and bearing error per ordered pair (a spread over all pairs when there are many)."""
    if len(pairs) <= MAX_PAIR_LINES:
        for q in pairs:
            c = colours(int(q["rx"]) % colours.N)
            style = ["-", "--", ":", "-."][int(q["tx"]) % 4]
            name = f"{labels[int(q['rx'])]}->{labels[int(q['tx'])]}"
            r_err = np.asarray(q.get("range_err_m", []), dtype=float)
            b_err = np.asarray(q.get("bearing_err_rad", []), dtype=float)
            if r_err.size == t.size:
                ax_range.plot(t_rel, r_err, style, color=c, lw=1, label=name)
            if b_err.size == t.size:
                ax_bearing.plot(t_rel, np.degrees(b_err), style, color=c, lw=1, label=name)
    else:
        for ax, key, scale in ((ax_range, "range_err_m", 1.0), (ax_bearing, "bearing_err_rad",
                               180.0 / math.pi)):  # fmt: skip
            _draw_spread(ax, t, t_rel, [np.asarray(q.get(key, []), dtype=float) for q in pairs],
                         scale)  # fmt: skip
    ax_range.axhline(0, color="k", lw=0.5)
    ax_range.set_ylabel("range error [m]\n(estimated - true)")
    ax_range.set_title("relative localisation error per pair (observer->neighbour)")
    ax_bearing.axhline(0, color="k", lw=0.5)
    ax_bearing.set_ylim(-180, 180)
    ax_bearing.set_yticks([-180, -90, 0, 90, 180])
    ax_bearing.set_ylabel("bearing error [deg]")
    for ax in (ax_range, ax_bearing):
        ax.grid(alpha=0.3)
        if pairs:
            n_cols = max(1, math.ceil(min(len(pairs), MAX_PAIR_LINES) / 6))
            ax.legend(loc="upper right", fontsize=7, ncol=n_cols)
        for ev in collisions:
            ax.axvline(ev["t_s"] - (t[0] if t.size else 0.0), color="red", lw=1)


def _draw_spread(
    ax: Any, t: np.ndarray, t_rel: np.ndarray, rows: list[np.ndarray], scale: float
) -> None:
    """The median and 10-90 % band of many pairs' error series (rows not on `t` are skipped)."""
    series = np.array([r for r in rows if r.size == t.size]) * scale
    if series.size and np.isfinite(series).any():
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
            lo, mid, hi = np.nanpercentile(series, [10, 50, 90], axis=0)
        ax.fill_between(t_rel, lo, hi, color="#4c72b0", alpha=0.3,
                        label=f"10-90 % of {len(series)} pairs")  # fmt: skip
        ax.plot(t_rel, mid, color="#4c72b0", lw=1.2, label="median")


def _draw_rules(ax: Any, t_rel: np.ndarray, labels: Sequence[str], rules: ArrayLike | None) -> None:
    """The rule timeline: one bar row per drone, coloured by the rule that chose each command."""
    from matplotlib.patches import Patch

    if rules is not None and t_rel.size:
        r = np.asarray(rules, dtype=int)
        dt = np.diff(t_rel, append=t_rel[-1] + (t_rel[-1] - t_rel[-2] if t_rel.size > 1 else 0.1))
        for i in range(r.shape[1]):
            for rule in Rule:
                on = r[:, i] == rule.value
                if on.any():
                    spans = _spans(t_rel, dt, on)
                    ax.broken_barh(spans, (i - 0.4, 0.8), color=RULE_COLOURS[rule])
        ax.legend(
            handles=[Patch(color=RULE_COLOURS[rule], label=rule.name) for rule in Rule],
            loc="upper right", fontsize=7, ncol=4,
        )  # fmt: skip
    many = len(labels) > 8
    names = list(labels) if many else [f"drone {label}" for label in labels]
    ax.set_yticks(range(len(labels)), names, fontsize=7 if many else None)
    ax.set_ylim(-0.6, len(labels) - 0.4)
    ax.set_xlabel("time [s]")
    ax.set_title("rule that chose each command")


def _spans(t: np.ndarray, dt: np.ndarray, on: np.ndarray) -> list[tuple[float, float]]:
    """Runs of True in `on` as (start, width) pairs for broken_barh."""
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    return [
        (float(t[s]), float(t[e - 1] + dt[e - 1] - t[s])) for s, e in zip(starts, ends, strict=True)
    ]
