"""`swarmlink experiment circle`: the paper's preliminary localization test (sec. 3.5) as a command.

Runs `sitl_harness.batch.circle` over many seeds (one batch of filters), prints a short summary, and
writes DIR/metrics.json, DIR/config.json (the resolved scenario and seeds) and DIR/circle.png
(the panels of the paper's fig. circleflight_localization: x and y vs ground truth, range vs the
inverted log-distance model, bearing error over time).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from sitl_harness.batch import circle
from sitl_harness.errors import ParameterError


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the experiment subcommands and their options."""
    sub = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    p = sub.add_parser(
        "circle",
        help="a MAV circles a receiver; EKF vs inverted log-distance model (paper sec. 3.5)",
        description="The paper's preliminary localization test, simulated over many seeds.",
    )
    p.add_argument("--seeds", type=int, default=50, help="number of noise seeds (default 50)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument(
        "--out", type=Path, default=Path("out/experiment-circle"), help="output directory"
    )
    p.add_argument(
        "--range",
        dest="range_source",
        choices=("rssi", "uwb", "both"),
        default="rssi",
        help="what the filter hears besides the states: BLE RSSI (paper), UWB range, or both",
    )
    p.add_argument("--duration", type=float, default=60.0, help="flight time in s (default 60)")
    p.add_argument("--no-plot", action="store_true", help="skip circle.png")


def run(args: argparse.Namespace) -> int:
    """Run the chosen experiment; exit code 0 on success, 2 on bad parameters."""
    if args.experiment != "circle":  # pragma: no cover - argparse restricts the choices
        raise SystemExit(f"unknown experiment {args.experiment!r}")
    if args.seeds < 1:
        print("error: --seeds must be at least 1", file=sys.stderr)
        return 2
    try:
        scn = circle.CircleScenario(duration_s=args.duration, range_source=args.range_source)
    except ParameterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    tty = sys.stderr.isatty()

    def progress(fraction: float) -> None:
        end = "\n" if fraction >= 1.0 else ""
        print(f"\rcircle: {len(seeds)} seeds, {fraction:4.0%}", end=end, file=sys.stderr)

    result = circle.run(scn, seeds, progress=progress if tty else None)
    metrics = circle.metrics(result)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    config = {"scenario": _jsonable(dataclasses.asdict(scn)), "seeds": seeds}
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    print(_summary(metrics))
    written = [out / "metrics.json", out / "config.json"]
    if not args.no_plot:
        written.append(plot(result, out / "circle.png"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _jsonable(value: object) -> object:
    """Dataclass dicts to plain JSON (tuples to lists, numpy scalars to floats)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _fmt(value: object, unit: str) -> str:
    return "n/a" if value is None else f"{value:.3f} {unit}"


def _summary(m: dict[str, object]) -> str:
    conv = m["convergence_time_s"]
    lines = [
        f"circle flight, {len(m['seeds'])} seeds, range from {m['range_source']}:",  # type: ignore[arg-type]
        f"  range RMSE  EKF {_fmt(m['ekf_range_rmse_m'], 'm')}"
        f"   inverted LD model {_fmt(m['ld_inversion_range_rmse_m'], 'm')}",
        f"  bearing RMSE (range > 1 m) {_fmt(m['bearing_rmse_rad'], 'rad')}",
        f"  position RMSE {_fmt(m['position_rmse_m'], 'm')}   (after a {m['warmup_s']} s warm-up)",
        "  convergence (seed-mean error < 1 m for good): "
        + ("never" if conv is None else f"{conv:.1f} s"),
        f"  health-check resets: {m['health_resets']}",
    ]
    return "\n".join(lines)


def plot(result: circle.CircleRun, path: Path) -> Path:
    """The four panels of the paper's figure, seed mean with a 10-90 % band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.truth.t_s
    fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True)
    for ax, k, name in ((axes[0, 0], 0, "x_ji"), (axes[0, 1], 1, "y_ji")):
        est = result.x_est[..., k]
        ax.fill_between(t, *np.percentile(est, [10, 90], axis=0), alpha=0.25, label="EKF 10-90 %")
        ax.plot(t, est.mean(0), label="EKF mean")
        ax.plot(t, result.truth.rel_body[:, k], "k--", label="ground truth")
        ax.set_ylabel(f"{name} [m]")
        ax.set_title(f"{name} in the receiver's body frame")
        ax.legend(loc="upper right", fontsize=8)
    ax = axes[1, 0]
    rng = circle.ekf_range_m(result)
    if np.isfinite(result.ld_range_m).any():
        ax.plot(t, result.ld_range_m[0], ".", ms=2, alpha=0.5, label="inverted LD (seed 1)")
        ax.plot(t, np.median(result.ld_range_m, 0), lw=1, label="inverted LD (median)")
    ax.fill_between(t, *np.percentile(rng, [10, 90], axis=0), alpha=0.25, label="EKF 10-90 %")
    ax.plot(t, rng.mean(0), label="EKF mean")
    ax.plot(t, result.truth.range_m, "k--", label="ground truth")
    ax.set_ylim(0, max(8.0, 1.5 * float(result.truth.range_m.max())))
    ax.set_ylabel("range [m]")
    ax.set_title("range")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[1, 1]
    berr = np.abs(circle.bearing_error_rad(result))
    ax.fill_between(t, *np.percentile(berr, [10, 90], axis=0), alpha=0.25, label="10-90 %")
    ax.plot(t, berr.mean(0), label="mean |error|")
    ax.set_ylabel("|bearing error| [rad]")
    ax.set_title("bearing error")
    ax.legend(loc="upper right", fontsize=8)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(
        f"circle flight around a receiver, {len(result.seeds)} seeds, "
        f"range from {result.scenario.range_source}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
