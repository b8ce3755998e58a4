"""The report of a campaign: summary.json, one table per configuration and team size, z-tests and
PNG figures, all from `DIR/results.sqlite` alone.

summary.json is a list of rows, one per (variant, configuration, team size): `config`,
`team_size`, `variant`, `runs`, `mean_flight_time_s`, `ci95_s` (half-width of the normal 95 %
interval of the mean), `coverage`, `range_rmse_m`, `bearing_rmse_rad` (means over runs),
`border_collision_share` (of the runs that collided, the share whose first collision was within
0.5 m of a border), and `z`, `p`: a two-sample z-test of the mean flight time against the
variant's comparison variant (the campaign's baseline, normally no avoidance) in the same cell
(null for the baseline itself; z is null when both samples are constant, p then 0 if the
means differ). Flight times are censored at the time limit, so z understates
the difference when many runs reach it. Also: `arena_side_m`, `diameter_m`, `density` (eq. 15),
`collided_share`, `convergence_time_s`, `compare_to`; and the collision rate: `collisions`
(runs that collided: a run ends at its first collision), `flight_hours` (the cell's total flight
time), `collisions_per_hour` and `collisions_per_hour_95` (the exact Poisson (Garwood) 95 %
interval of that rate, `poisson_interval`), which unlike the censored mean flight time compares
cells of any time limit.

Figures (names follow the paper's): flight_time_bars.png (`fig:avoidanceresults_FT_bargraphs`),
density.png (`fig:simulationdensityrelations`), noise_case_studies.png (`fig:noiseimprovements`),
trajectories.png (`fig:behavior_circle`: two runs re-simulated from their stored seeds, which also
checks that the stored result is reproduced); team_size.png when the campaign flies more than two
team sizes (collisions per flight hour and mean flight time against team size, a line per
variant, a row per family of cells: see `team_size_lines`); and sweep_NAME.png for every sweep
of the campaign file (`sitl_harness.batch.sweep_plot`: each metric against the swept parameter,
95 % intervals).

With `pcrb_runs` > 0 (`campaign report --pcrb N`) the first N stored runs of every Brain cell fly
their first `pcrb_seconds` again with series and their localization error is compared with the
posterior Cramer-Rao bound (`sitl_harness.batch.pcrb.cell_bound_ratio`, the cell's true noises)
after `pcrb_after_s`: `pcrb_ratio` (RMSE over bound), `pcrb_rmse_m`, `pcrb_m`, `pcrb_samples`,
`pcrb_runs` in summary.json, a column of tables.txt and pcrb.png. The stored rows keep only
end-of-run metrics, so the bound costs a re-simulation: opt-in, a few runs per cell.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl_harness.batch.store import ResultStore
from sitl_harness.batch.sweep_plot import mean_interval, plot_sweeps
from sitl_harness.errors import ResultsError

SUMMARY_FILE = "summary.json"
TABLES_FILE = "tables.txt"


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return float(np.mean(v)) if v else None


def z_test(a: list[float], b: list[float]) -> tuple[float | None, float | None]:
    """Two-sample z-test of mean(a) - mean(b); returns (z, two-sided p), None when undefined."""
    if len(a) < 2 or len(b) < 2:
        return None, None
    se = math.sqrt(np.var(a, ddof=1) / len(a) + np.var(b, ddof=1) / len(b))
    diff = float(np.mean(a) - np.mean(b))
    if se == 0:  # both samples constant (e.g. every run reached the time limit)
        return None, (None if diff == 0 else 0.0)
    z = diff / se
    return z, math.erfc(abs(z) / math.sqrt(2))


def poisson_interval(k: int, exposure_h: float) -> tuple[float, float]:
    """Exact (Garwood) 95 % interval of a Poisson rate with k events over `exposure_h` hours:
    chi2(0.025; 2k) / 2 and chi2(0.975; 2k + 2) / 2 events, over the exposure."""
    from scipy.stats import chi2

    lo = 0.0 if k == 0 else chi2.ppf(0.025, 2 * k) / 2
    hi = chi2.ppf(0.975, 2 * k + 2) / 2
    return float(lo / exposure_h), float(hi / exposure_h)


@dataclass(frozen=True)
class CollisionRate:
    """Collisions per flight hour of a set of runs, with its exact 95 % interval."""

    collisions: int
    flight_hours: float
    per_hour: float | None  #: None when the runs flew no time at all
    lo: float | None
    hi: float | None


def collision_rate(flight_times_s: Sequence[float], collided: Sequence[bool]) -> CollisionRate:
    """Collisions (runs that collided) over the total flight time of the runs, in hours."""
    k = int(sum(bool(c) for c in collided))
    hours = float(sum(flight_times_s)) / 3600.0
    if hours <= 0:
        return CollisionRate(k, hours, None, None, None)
    lo, hi = poisson_interval(k, hours)
    return CollisionRate(k, hours, k / hours, lo, hi)


def summarise(rows: list[dict[str, Any]], compare: dict[str, str | None]) -> list[dict[str, Any]]:
    """Group run rows by (variant, config, team size) into summary rows (see the module doc)."""
    cells: dict[tuple[str, int, int], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["variant"], r["config"], r["team_size"])].append(r)
    out = []
    for (variant, config, team), runs in sorted(cells.items(), key=lambda kv: (kv[0][1:], kv[0])):
        ft = [r["flight_time_s"] for r in runs]
        collided = [r for r in runs if r["collided"]]
        base = compare.get(variant)
        z = p = None
        if base is not None and (base, config, team) in cells:
            z, p = z_test(ft, [r["flight_time_s"] for r in cells[(base, config, team)]])
        n = len(runs)
        rate = collision_rate(ft, [r["collided"] for r in runs])
        ci = 1.96 * float(np.std(ft, ddof=1)) / math.sqrt(n) if n > 1 else None
        out.append(
            {
                "config": config,
                "team_size": team,
                "variant": variant,
                "runs": n,
                "mean_flight_time_s": float(np.mean(ft)),
                "ci95_s": ci,
                "coverage": _mean([r["coverage"] for r in runs]),
                "range_rmse_m": _mean([r["range_rmse_m"] for r in runs]),
                "bearing_rmse_rad": _mean([r["bearing_rmse_rad"] for r in runs]),
                "border_collision_share": (
                    sum(r["near_border"] for r in collided) / len(collided) if collided else None
                ),
                "z": z,
                "p": p,
                "compare_to": base,
                "arena_side_m": runs[0]["arena_side_m"],
                "diameter_m": runs[0]["diameter_m"],
                "density": runs[0]["density"],
                "collided_share": len(collided) / n,
                "convergence_time_s": _mean([r["convergence_time_s"] for r in runs]),
                "collisions": rate.collisions,
                "flight_hours": rate.flight_hours,
                "collisions_per_hour": rate.per_hour,
                "collisions_per_hour_95": (None if rate.lo is None else [rate.lo, rate.hi]),
            }
        )
    return out


def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _g3(v: float) -> str:
    """3 significant digits, without an exponent from 100 up (1060, not 1.06e+03)."""
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


def _rate(s: dict[str, Any]) -> str:
    """`rate (lo-hi)` of a summary row."""
    if s.get("collisions_per_hour") is None:
        return "-"
    lo, hi = s["collisions_per_hour_95"]
    return f"{_g3(s['collisions_per_hour'])} ({_g3(lo)}-{_g3(hi)})"


def tables(summary: list[dict[str, Any]]) -> str:
    """One text table per configuration and team size, variants as rows."""
    groups: dict[tuple[int, int], list[dict[str, Any]]] = defaultdict(list)
    for s in summary:
        groups[(s["config"], s["team_size"])].append(s)
    lines = []
    w = max([16, *(len(s["variant"]) + 1 for s in summary)])  # sweep points have long names
    head = (
        f"{'variant':<{w}}{'runs':>5}{'flight time s':>20}{'collided':>9}{'coverage':>9}"
        f"{'range m':>9}{'bear rad':>9}{'border':>7}{'z':>8}{'p':>9}"
        f"{'collisions / h (95 %)':>24}"
    )
    with_bound = any("pcrb_runs" in s for s in summary)
    if with_bound:
        head += f"{'RMSE/PCRB':>11}"
    for (config, team), rows in sorted(groups.items()):
        r0 = rows[0]
        lines.append(
            f"config {config}: arena {r0['arena_side_m']:g} m, diameter {r0['diameter_m']:g} m, "
            f"{team} MAVs, density {r0['density']:.4f}"
        )
        lines.append(head)
        for s in rows:
            ft = f"{s['mean_flight_time_s']:.1f} +- {_f(s['ci95_s'], '.1f')}"
            lines.append(
                f"{s['variant']:<{w}}{s['runs']:>5}{ft:>20}{s['collided_share']:>9.2f}"
                f"{_f(s['coverage'], '.3f'):>9}{_f(s['range_rmse_m'], '.2f'):>9}"
                f"{_f(s['bearing_rmse_rad'], '.2f'):>9}{_f(s['border_collision_share'], '.2f'):>7}"
                f"{_f(s['z'], '.2f'):>8}{_f(s['p'], '.1e'):>9}{_rate(s):>24}"
                + (f"{_f(s.get('pcrb_ratio'), '.2f'):>11}" if with_bound else "")
            )
        lines.append("")
    return "\n".join(lines)


def write_report(
    out_dir: str | Path, figures: bool = True, quiet: bool = False, pcrb_runs: int = 0,
    pcrb_seconds: float = 60.0, pcrb_after_s: float = 20.0,
) -> Path:  # fmt: skip
    """Write summary.json, tables.txt and (optionally) the figures into `out_dir`; print tables.
    `pcrb_runs` > 0 adds the localization error over the PCRB (see the module docstring)."""
    out = Path(out_dir)
    store = ResultStore(out, create=False)
    try:
        rows = store.rows()
        spec = store.meta("campaign")
        sweeps = store.meta("sweeps") or {}
    finally:
        store.close()
    if not rows:
        raise ResultsError(f"{out}: the results database holds no finished runs yet")
    compare = _comparisons(spec, {r["variant"] for r in rows})
    summary = summarise(rows, compare)
    if pcrb_runs > 0:
        add_bound_ratios(summary, rows, pcrb_runs, pcrb_seconds, pcrb_after_s, quiet)
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=1, allow_nan=False))
    text = tables(summary)
    (out / TABLES_FILE).write_text(text)
    if not quiet:
        print(text)
    if figures:
        for path in [*write_figures(out, rows, summary), *plot_sweeps(out, rows, sweeps)]:
            if not quiet:
                print(f"wrote {path}")
    if not quiet:
        print(f"wrote {out / SUMMARY_FILE} and {out / TABLES_FILE}")
    return out / SUMMARY_FILE


def add_bound_ratios(
    summary: list[dict[str, Any]], rows: list[dict[str, Any]], n_runs: int, seconds: float,
    after_s: float, quiet: bool = True,
) -> None:  # fmt: skip
    """Add `pcrb_*` to every summary row of a Brain cell from its first `n_runs` stored runs."""
    import sys

    from sitl_harness.batch.pcrb import cell_bound_ratio
    from sitl_harness.batch.simulator import cell_from_resolved

    cells: dict[tuple[str, int, int], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["variant"], r["config"], r["team_size"])].append(r)
    for i, s in enumerate(summary):
        runs = sorted(cells[(s["variant"], s["config"], s["team_size"])], key=lambda r: r["run"])
        cell = cell_from_resolved(json.loads(runs[0]["params"]))
        if cell.decider != "brain":  # the oracle's estimates are the truth
            continue
        if not quiet:
            print(
                f"PCRB {i + 1}/{len(summary)}: {s['variant']}, config {s['config']}, "
                f"{s['team_size']} MAVs", file=sys.stderr, flush=True,
            )  # fmt: skip
        chosen = runs[:n_runs]
        res = cell_bound_ratio(cell, [r["seed"] for r in chosen], seconds, after_s)
        finite = res.samples > 0 and math.isfinite(res.ratio)
        s.update(
            pcrb_runs=len(chosen), pcrb_samples=res.samples,
            pcrb_rmse_m=res.rmse_m if finite else None, pcrb_m=res.pcrb_m if finite else None,
            pcrb_ratio=res.ratio if finite else None,
        )  # fmt: skip


def _comparisons(spec: dict[str, Any] | None, variants: set[str]) -> dict[str, str | None]:
    """Which variant each variant's z-test compares against, from the stored campaign spec."""
    if not spec:
        return {v: None for v in variants}
    baseline = spec["campaign"].get("baseline")
    out: dict[str, str | None] = {}
    for v in variants:
        own = spec["variants"].get(v, {}).get("compare_to")
        base = own if own is not None else baseline
        out[v] = None if base == v else base
    return out


# -------------------------------------------------------------------------------------- figures


def write_figures(
    out: Path, rows: list[dict[str, Any]], summary: list[dict[str, Any]]
) -> list[Path]:
    """The PNG figures; returns their paths. A figure with nothing to show is skipped, and a
    file of its name left by an earlier report of the same directory (a campaign since run
    with more variants) is removed, so every PNG there is of the current results."""
    import matplotlib

    matplotlib.use("Agg")
    paths = {
        "flight_time_bars": _flight_time_bars(out, summary),
        "density": _density(out, summary),
        "noise_case_studies": _noise_case_studies(out, summary),
        "trajectories": _trajectories(out, rows, summary),
        "team_size": _team_size(out, rows),
        "pcrb": _bound_ratios(out, summary),
    }
    for name, path in paths.items():
        if path is None:
            (out / f"{name}.png").unlink(missing_ok=True)
    return [p for p in paths.values() if p is not None]


def _main_variants(summary: list[dict[str, Any]]) -> list[str]:
    """Variants run on every configuration (avoidance and baseline), in first-seen order."""
    configs = {s["config"] for s in summary}
    seen: dict[str, set[int]] = defaultdict(set)
    for s in summary:
        seen[s["variant"]].add(s["config"])
    return [v for v in dict.fromkeys(s["variant"] for s in summary) if seen[v] == configs]


def _bars(ax: Any, summary: list[dict[str, Any]], variants: list[str], team: int) -> None:
    configs = sorted({s["config"] for s in summary if s["variant"] in variants})
    width = 0.8 / max(1, len(variants))
    for k, v in enumerate(variants):
        by_c = {s["config"]: s for s in summary if s["variant"] == v and s["team_size"] == team}
        xs = [i for i, c in enumerate(configs) if c in by_c]
        ys = [by_c[configs[i]]["mean_flight_time_s"] for i in xs]
        err = [by_c[configs[i]]["ci95_s"] or 0.0 for i in xs]
        ax.bar(np.array(xs) + (k - (len(variants) - 1) / 2) * width, ys, width, yerr=err, label=v)
    ax.set_xticks(range(len(configs)), [str(c) for c in configs])
    ax.set_xlabel("configuration")
    ax.set_ylabel("mean flight time [s]")
    ax.set_title(f"{team} MAVs")
    ax.legend(fontsize=7)


def _teams(summary: list[dict[str, Any]]) -> list[int]:
    return sorted({s["team_size"] for s in summary})


def _flight_time_bars(out: Path, summary: list[dict[str, Any]]) -> Path | None:
    variants = _main_variants(summary)
    if not variants:
        return None
    title = "Mean flight time until collision (95 % interval), per configuration"
    return _bars_per_team(summary, variants, title, out / "flight_time_bars.png")


def _bound_ratios(out: Path, summary: list[dict[str, Any]]) -> Path | None:
    """Localization RMSE over the PCRB per cell, a bar per variant (`--pcrb` reports only)."""
    rated = [s for s in summary if s.get("pcrb_ratio") is not None]
    if not rated:
        return None
    import matplotlib.pyplot as plt

    cells = sorted({(s["config"], s["team_size"]) for s in rated})
    variants = list(dict.fromkeys(s["variant"] for s in rated))
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(cells) * len(variants) ** 0.5 + 3), 4))
    for k, v in enumerate(variants):
        by_cell = {
            (s["config"], s["team_size"]): s["pcrb_ratio"] for s in rated if s["variant"] == v
        }
        xs = [
            i + (k - (len(variants) - 1) / 2) * width for i, c in enumerate(cells) if c in by_cell
        ]
        ax.bar(xs, [by_cell[c] for c in cells if c in by_cell], width, label=v)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(1.5, color="k", lw=0.8, ls="--", label="1.5x")
    ax.set_xticks(range(len(cells)), [f"config {c}, {m} MAVs" for c, m in cells], fontsize=8)
    ax.set_ylabel("localization RMSE / PCRB")
    ax.set_title("Localization error over the posterior Cramer-Rao bound, after convergence")
    ax.legend(fontsize=7)
    return _save(fig, out / "pcrb.png")


def _density(out: Path, summary: list[dict[str, Any]]) -> Path:
    import matplotlib.pyplot as plt

    fig, (ax_ft, ax_cov) = plt.subplots(1, 2, figsize=(11, 4))
    for v in dict.fromkeys(s["variant"] for s in summary):
        for team, marker in zip(_teams(summary), "os^vD", strict=False):
            sel = [s for s in summary if s["variant"] == v and s["team_size"] == team]
            sel.sort(key=lambda s: s["density"])
            d = [s["density"] for s in sel]
            ax_ft.plot(d, [s["mean_flight_time_s"] for s in sel], marker, label=f"{v}, {team}")
            cov = [s["coverage"] for s in sel]
            ax_cov.plot(d, cov, marker, label=f"{v}, {team}")
    for ax, label in ((ax_ft, "mean flight time [s]"), (ax_cov, "coverage [-]")):
        ax.set_xscale("log")
        ax.set_xlabel("airspace density D (eq. 15)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax_ft.legend(fontsize=7)
    fig.suptitle("Flight time and coverage against airspace density")
    return _save(fig, out / "density.png")


def _noise_case_studies(out: Path, summary: list[dict[str, Any]]) -> Path | None:
    main = _main_variants(summary)
    studies = [v for v in dict.fromkeys(s["variant"] for s in summary) if v not in main]
    if not studies:
        return None
    reference = [
        v for v in main if v in {s["compare_to"] for s in summary if s["variant"] in studies}
    ]
    variants = reference + studies
    study_configs = {s["config"] for s in summary if s["variant"] in studies}
    sub = [s for s in summary if s["config"] in study_configs]
    title = "Case studies: mean flight time per configuration"
    return _bars_per_team(sub, variants, title, out / "noise_case_studies.png")


def _trajectories(
    out: Path, rows: list[dict[str, Any]], summary: list[dict[str, Any]]
) -> Path | None:
    """Re-simulate two stored runs (one per team size, the roomiest configuration of the first
    variant with avoidance) with their trajectories, and plot them in the arena."""
    import matplotlib.pyplot as plt

    from sitl_harness.batch.simulator import cell_from_resolved, simulate

    picks = []
    for team in _teams(summary)[:2]:
        cand = [r for r in rows if r["team_size"] == team and json.loads(r["params"])["avoidance"]]
        if cand:
            best = max(cand, key=lambda r: (r["arena_side_m"] / r["diameter_m"], -r["run"]))
            picks.append(best)
    if not picks:
        return None
    fig, axes = plt.subplots(1, len(picks), figsize=(5.5 * len(picks), 5), squeeze=False)
    for ax, row in zip(axes[0], picks, strict=True):
        cell = cell_from_resolved(json.loads(row["params"]))
        m = simulate(cell, [row["seed"]], with_series=True)[0]
        same = m["flight_time_s"] == row["flight_time_s"]
        pos = np.asarray(m["pos_ne_m"])
        s = cell.arena_side_m
        ax.plot([0, s, s, 0, 0], [0, 0, s, s, 0], "k-", lw=1)
        for j in range(pos.shape[1]):
            ax.plot(pos[:, j, 1], pos[:, j, 0], lw=0.6, label=f"MAV {j}")
            ax.plot(pos[0, j, 1], pos[0, j, 0], "o", color=ax.lines[-1].get_color())
        for c in m["collisions"][:1]:
            ax.plot(c["east_m"], c["north_m"], "rx", ms=12, mew=2, label="collision")
        ax.set_aspect("equal")
        ax.set_xlabel("east [m]")
        ax.set_ylabel("north [m]")
        ax.set_title(
            f"{row['variant']}, config {row['config']}, {row['team_size']} MAVs, run {row['run']}\n"
            f"flight time {m['flight_time_s']:.1f} s"
            + ("" if same else " (NOT the stored result!)"),
            fontsize=9,
        )
        ax.legend(fontsize=7, loc="upper right")
    return _save(fig, out / "trajectories.png")


@dataclass(frozen=True)
class TeamLine:
    """One variant of one family of cells against team size: collisions per flight hour (exact
    Poisson 95 % interval) and mean flight time (normal 95 % interval), runs pooled per size."""

    family: str
    variant: str
    team_sizes: tuple[int, ...]
    runs: tuple[int, ...]
    per_hour: tuple[float, ...]  #: NaN where the runs flew no time
    per_hour_lo: tuple[float, ...]
    per_hour_hi: tuple[float, ...]
    flight_time_s: tuple[float, ...]
    flight_time_lo: tuple[float, ...]  #: NaN with a single run
    flight_time_hi: tuple[float, ...]


def _families(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Cells that belong on one team-size axis: a configuration flown with more than two team
    sizes is its own family; otherwise configurations of one MAV diameter and density are one
    (teams.toml scales the arena with the team). Only families with more than two team sizes
    are kept; if none has, but the campaign has, all runs are one family."""
    sizes_of: dict[int, set[int]] = defaultdict(set)
    for r in rows:
        sizes_of[r["config"]].add(r["team_size"])
    fam: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if len(sizes_of[r["config"]]) > 2:
            key = f"config {r['config']}"
        else:
            key = f"{r['diameter_m']:g} m MAVs, density {r['density']:.3g}"
        fam[key].append(r)
    keep = {k: v for k, v in fam.items() if len({r["team_size"] for r in v}) > 2}
    if not keep and len({r["team_size"] for r in rows}) > 2:
        keep = {"all configurations": rows}
    return keep


def team_size_lines(rows: list[dict[str, Any]]) -> list[TeamLine]:
    """The lines of team_size.png (empty when no family has more than two team sizes)."""
    nan = math.nan
    lines = []
    for family, fam_rows in sorted(_families(rows).items()):
        for variant in dict.fromkeys(r["variant"] for r in fam_rows):
            by_team: dict[int, list[dict[str, Any]]] = defaultdict(list)
            for r in fam_rows:
                if r["variant"] == variant:
                    by_team[r["team_size"]].append(r)
            teams = sorted(by_team)
            rates = [
                collision_rate([r["flight_time_s"] for r in by_team[t]],
                               [r["collided"] for r in by_team[t]])
                for t in teams
            ]  # fmt: skip
            ft = [mean_interval([r["flight_time_s"] for r in by_team[t]], False) for t in teams]
            lines.append(
                TeamLine(
                    family=family,
                    variant=variant,
                    team_sizes=tuple(teams),
                    runs=tuple(len(by_team[t]) for t in teams),
                    per_hour=tuple(nan if c.per_hour is None else c.per_hour for c in rates),
                    per_hour_lo=tuple(nan if c.lo is None else c.lo for c in rates),
                    per_hour_hi=tuple(nan if c.hi is None else c.hi for c in rates),
                    flight_time_s=tuple(m for m, _, _ in ft),
                    flight_time_lo=tuple(lo for _, lo, _ in ft),
                    flight_time_hi=tuple(hi for _, _, hi in ft),
                )
            )
    return lines


def _team_size(out: Path, rows: list[dict[str, Any]]) -> Path | None:
    """team_size.png: a row per family, columns collisions per flight hour and mean flight time
    against team size, a line per variant (offset a little sideways so intervals stay apart)."""
    import matplotlib.pyplot as plt

    lines = team_size_lines(rows)
    if not lines:
        return None
    families = list(dict.fromkeys(ln.family for ln in lines))
    fig, axes = plt.subplots(len(families), 2, figsize=(11, 3.8 * len(families)), squeeze=False)
    for ax_rate, ax_ft, family in zip(axes[:, 0], axes[:, 1], families, strict=True):
        fam = [ln for ln in lines if ln.family == family]
        for k, ln in enumerate(fam):
            x = np.array(ln.team_sizes, float) + 0.08 * (k - (len(fam) - 1) / 2)
            for ax, y, lo, hi in (
                (ax_rate, ln.per_hour, ln.per_hour_lo, ln.per_hour_hi),
                (ax_ft, ln.flight_time_s, ln.flight_time_lo, ln.flight_time_hi),
            ):
                y_a = np.array(y)
                err = np.nan_to_num(np.array([y_a - np.array(lo), np.array(hi) - y_a]))
                ax.errorbar(x, y_a, yerr=err, marker="o", capsize=3, label=ln.variant)
        for ax, label in ((ax_rate, "collisions per flight hour"), (ax_ft, "mean flight time [s]")):
            ax.set_xlabel("team size [MAVs]")
            ax.set_ylabel(label)
            ax.set_xticks(sorted({t for ln in fam for t in ln.team_sizes}))
            ax.set_title(family, fontsize=9)
            ax.grid(alpha=0.3)
        ax_rate.set_ylim(bottom=0)
        ax_rate.legend(fontsize=7)
    fig.suptitle(
        "Against team size (95 % intervals: exact Poisson for the rate, normal for the mean)"
    )
    return _save(fig, out / "team_size.png")


def _save(fig: Any, path: Path) -> Path:
    """Lay the figure out, write it as a PNG at `path`, free it; the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _bars_per_team(summary: list[dict], variants: list[str], title: str, path: Path) -> Path:
    """One panel of flight-time bars per team size (`_bars`), side by side, saved at `path`."""
    import matplotlib.pyplot as plt

    teams = _teams(summary)
    fig, axes = plt.subplots(1, len(teams), figsize=(6 * len(teams), 4), squeeze=False)
    for ax, team in zip(axes[0], teams, strict=True):
        _bars(ax, summary, variants, team)
    fig.suptitle(title)
    return _save(fig, path)
