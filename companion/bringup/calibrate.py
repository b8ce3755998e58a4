"""Fit the log-distance RSSI model (Pn, gamma of eq. 3) and the antenna lobes from a walk-around.

Input: a CSV of samples with columns `distance_m`, `rssi_dbm` and optionally `bearing_rad` (or
`bearing_deg`): the bearing of the transmitter in the receiver's body frame, x forward, y right.
`swarmlink radio record --truth ...` writes such a file; one made by hand works as well.

The fit follows the paper (sec. 3.2): eq. 3, RSSI = Pn - 10 gamma log10(d), by non-linear least
squares (scipy), its residual standard deviation (the EKF's sigma_rssi_db), and the error about
it as a Fourier series of the bearing, sum_k a_k cos(k b) + b_k sin(k b) (the paper's
fig:rssimodel_lobes used order 2; the simulator's channel model uses 3, the default here). The
lobes are fitted jointly with Pn and gamma so that an uneven spread of bearings does not bias them.

Results are written in the daemon config's TOML format (the `[ekf]` keys; the lobes, which the
EKF does not use, as comments) and plotted to PNG. scipy and matplotlib are imported only here.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

DEFAULT_LOBE_ORDER = 3


class CalibrationError(ValueError):
    """Samples that cannot be fitted (unreadable file, missing column, too few or bad values)."""


@dataclass(frozen=True)
class Samples:
    """Calibration samples: distance, RSSI and (NaN when unknown) bearing, one row each."""

    distance_m: NDArray[np.float64]
    rssi_dbm: NDArray[np.float64]
    bearing_rad: NDArray[np.float64]
    source: str = ""

    @property
    def has_bearing(self) -> bool:
        return bool(np.all(np.isfinite(self.bearing_rad)))


@dataclass(frozen=True)
class RssiFit:
    """The fitted model and how well it explains the samples."""

    pn_dbm: float
    gamma: float
    pn_sd_dbm: float  #: 1-sigma uncertainty of the fitted Pn
    gamma_sd: float
    residual_sd_db: float  #: SD of the samples about the log-distance model (no lobes)
    n_samples: int
    distance_range_m: tuple[float, float]
    lobe_weights: tuple[float, ...] = ()  #: a1, b1, a2, b2, ... (dB); empty without bearings
    residual_sd_with_lobes_db: float | None = None
    ld_only: tuple[float, float] = field(default=(math.nan, math.nan))  #: Pn, gamma without lobes


def lobe_basis(bearing_rad: ArrayLike, order: int) -> NDArray[np.float64]:
    """Columns cos(b), sin(b), cos(2b), sin(2b), ... up to `order`: shape (n, 2 * order)."""
    b = np.asarray(bearing_rad, dtype=float)[:, None]
    k = np.arange(1, order + 1)[None, :]
    cols = np.empty((b.shape[0], 2 * order))
    cols[:, 0::2] = np.cos(k * b)
    cols[:, 1::2] = np.sin(k * b)
    return cols


def load_samples(path: str | Path) -> Samples:
    """Read a calibration CSV; CalibrationError naming the file and line for anything wrong."""
    path = Path(path)
    try:
        handle = path.open(newline="")
    except OSError as exc:
        raise CalibrationError(f"cannot read {path}: {exc.strerror or exc}") from exc
    with handle:
        reader = csv.DictReader(handle)
        columns = set(reader.fieldnames or ())
        missing = {"distance_m", "rssi_dbm"} - columns
        if missing:
            raise CalibrationError(
                f"{path}: missing column(s) {', '.join(sorted(missing))}; need distance_m, "
                f"rssi_dbm and optionally bearing_rad or bearing_deg (found: {sorted(columns)})"
            )
        bearing_col = next((c for c in ("bearing_rad", "bearing_deg") if c in columns), None)
        d, s, b = [], [], []
        for row in reader:
            line = reader.line_num
            try:
                dist, rssi = float(row["distance_m"]), float(row["rssi_dbm"])
                bear = float(row[bearing_col] or "nan") if bearing_col else math.nan
            except (TypeError, ValueError):
                raise CalibrationError(f"{path}:{line}: not a number in {row}") from None
            if not (math.isfinite(dist) and dist > 0 and math.isfinite(rssi)):
                raise CalibrationError(
                    f"{path}:{line}: need distance_m > 0 and a finite rssi_dbm, got {row}"
                )
            if bearing_col == "bearing_deg":
                bear = math.radians(bear)
            d.append(dist)
            s.append(rssi)
            b.append(bear)
    return Samples(np.array(d), np.array(s), np.array(b), str(path))


def fit_rssi_model(
    distance_m: ArrayLike,
    rssi_dbm: ArrayLike,
    bearing_rad: ArrayLike | None = None,
    lobe_order: int = DEFAULT_LOBE_ORDER,
) -> RssiFit:
    """Fit Pn and gamma (eq. 3) by non-linear least squares, and the lobes if bearings are given."""
    from scipy.optimize import least_squares

    d = np.asarray(distance_m, dtype=float)
    s = np.asarray(rssi_dbm, dtype=float)
    if d.shape != s.shape or d.ndim != 1:
        raise CalibrationError("distance_m and rssi_dbm must be 1-D arrays of the same length")
    if np.any(~np.isfinite(d) | (d <= 0)) or np.any(~np.isfinite(s)):
        raise CalibrationError("distances must be > 0 and RSSI values finite")
    if d.size < 3:
        raise CalibrationError(f"{d.size} samples are too few: the fit needs at least 3")
    log_d = np.log10(d)
    if np.ptp(log_d) < 0.1:
        raise CalibrationError(
            f"all samples are at about {np.median(d):.2f} m: gamma needs a spread of distances "
            "(walk from about 0.5 m to several metres)"
        )

    def ld_residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return p[0] - 10.0 * p[1] * log_d - s

    ld = least_squares(ld_residual, x0=[float(np.mean(s)), 2.0], method="lm")
    pn, gamma = (float(v) for v in ld.x)
    residual_sd = float(np.std(ld.fun, ddof=2))
    pn_sd, gamma_sd = _param_sd(ld.jac, ld.fun, 2)
    fit = RssiFit(
        pn_dbm=pn,
        gamma=gamma,
        pn_sd_dbm=pn_sd,
        gamma_sd=gamma_sd,
        residual_sd_db=residual_sd,
        n_samples=int(d.size),
        distance_range_m=(float(d.min()), float(d.max())),
        ld_only=(pn, gamma),
    )
    if bearing_rad is None:
        return fit
    b = np.asarray(bearing_rad, dtype=float)
    if b.shape != d.shape or not np.all(np.isfinite(b)):
        return fit
    if lobe_order < 1:
        raise CalibrationError(f"lobe order must be at least 1, got {lobe_order}")
    n_params = 2 + 2 * lobe_order
    if d.size < 2 * n_params:
        raise CalibrationError(
            f"{d.size} samples are too few for lobes of order {lobe_order} "
            f"(need at least {2 * n_params})"
        )
    basis = lobe_basis(b, lobe_order)

    def full_residual(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return p[0] - 10.0 * p[1] * log_d + basis @ p[2:] - s

    x0 = np.concatenate([[pn, gamma], np.zeros(2 * lobe_order)])
    full = least_squares(full_residual, x0=x0, method="lm")
    sds = _param_sd(full.jac, full.fun, n_params)
    return RssiFit(
        pn_dbm=float(full.x[0]),
        gamma=float(full.x[1]),
        pn_sd_dbm=sds[0],
        gamma_sd=sds[1],
        residual_sd_db=residual_sd,
        n_samples=int(d.size),
        distance_range_m=fit.distance_range_m,
        lobe_weights=tuple(float(w) for w in full.x[2:]),
        residual_sd_with_lobes_db=float(np.std(full.fun, ddof=n_params)),
        ld_only=(pn, gamma),
    )


def _param_sd(jac: NDArray[np.float64], res: NDArray[np.float64], n: int) -> list[float]:
    dof = max(res.size - n, 1)
    sigma2 = float(res @ res) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * sigma2
    except np.linalg.LinAlgError:
        return [math.nan] * n
    return [float(math.sqrt(max(v, 0.0))) for v in np.diag(cov)]


def fit_to_toml(fit: RssiFit, source: str = "") -> str:
    """The fit as a snippet of the daemon config (the `[ekf]` keys), lobes as comments."""
    lo, hi = fit.distance_range_m
    ekf = ekf_values(fit)
    lines = [
        f"# Fitted by `swarmlink radio calibrate`{' from ' + source if source else ''}:",
        f"# {fit.n_samples} samples at {lo:.2f}..{hi:.2f} m. Merge into the daemon config.",
        "[ekf]",
        f"rssi_at_1m_dbm = {ekf['rssi_at_1m_dbm']}  # +- {fit.pn_sd_dbm:.2f} (1 sigma)",
        f"path_loss_exponent = {ekf['path_loss_exponent']}  # +- {fit.gamma_sd:.3f}",
        f"sigma_rssi_db = {ekf['sigma_rssi_db']}  # residual SD about eq. 3",
    ]
    if fit.lobe_weights:
        order = len(fit.lobe_weights) // 2
        lines.append(
            f"# Antenna lobes, Fourier series of the bearing of order {order} (dB; the EKF does"
        )
        lines.append("# not model them, paper sec. 3.2; the simulator's lobe_weights take them):")
        w = fit.lobe_weights
        pairs = [f"a{k + 1} = {w[2 * k]:.2f}, b{k + 1} = {w[2 * k + 1]:.2f}" for k in range(order)]
        lines.append("#   " + "; ".join(pairs))
        lines.append(
            f"# Residual SD with the lobes removed: {fit.residual_sd_with_lobes_db:.2f} dB"
        )
        lines.append(
            f"# (without lobes the fit gives Pn = {fit.ld_only[0]:.2f} dBm, "
            f"gamma = {fit.ld_only[1]:.3f})"
        )
    return "\n".join(lines) + "\n"


EKF_KEYS = ("rssi_at_1m_dbm", "path_loss_exponent", "sigma_rssi_db")


def ekf_values(fit: RssiFit) -> dict[str, float]:
    """The daemon config's `[ekf]` keys this fit sets, rounded as written."""
    return {
        "rssi_at_1m_dbm": round(fit.pn_dbm, 2),
        "path_loss_exponent": round(fit.gamma, 3),
        "sigma_rssi_db": round(max(fit.residual_sd_db, 0.01), 2),
    }


def update_config(path: str | Path, fit: RssiFit) -> Path:
    """Set the fitted `[ekf]` keys in an existing daemon config, keeping everything else.

    Lines of other keys, comments and sections stay as they are; missing keys are added at the
    end of `[ekf]` (the section is appended if there is none). The old file is kept as `.bak`
    and the new one replaces it atomically.
    """
    import re

    path = Path(path)
    try:
        lines = path.read_text().splitlines(keepends=True)
    except OSError as exc:
        raise CalibrationError(f"cannot read config {path}: {exc.strerror or exc}") from exc
    values = ekf_values(fit)
    section, ekf_end, seen = None, None, set()
    for i, line in enumerate(lines):
        header = re.match(r"\s*\[([^\]]+)\]", line)
        if header:
            if section == "ekf":
                ekf_end = i
            section = header.group(1).strip()
            continue
        key = re.match(r"\s*([A-Za-z0-9_]+)\s*=", line)
        if section == "ekf" and key and key.group(1) in values:
            name = key.group(1)
            lines[i] = f"{name} = {values[name]}  # fitted by swarmlink radio calibrate\n"
            seen.add(name)
    if section == "ekf":
        ekf_end = len(lines)
    note = "  # fitted by swarmlink radio calibrate\n"
    missing = [f"{k} = {values[k]}{note}" for k in EKF_KEYS if k not in seen]
    if ekf_end is None:
        if lines and not lines[-1].endswith("\n"):
            lines[-1] += "\n"
        lines += ["\n[ekf]\n", *missing]
    else:
        lines[ekf_end:ekf_end] = missing
    backup = path.with_name(path.name + ".bak")
    backup.write_text(path.read_text())
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(lines))
    tmp.replace(path)
    return path


def plot_fit(fit: RssiFit, samples: Samples, path: str | Path) -> Path:
    """Three panels as in the paper's fig. rssimodel: fit vs distance, lobes, residual histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d, s, b = samples.distance_m, samples.rssi_dbm, samples.bearing_rad
    with_lobes = bool(fit.lobe_weights) and samples.has_bearing
    fig, axes = plt.subplots(1, 3 if with_lobes else 2, figsize=(15 if with_lobes else 10, 4.2))
    ax = axes[0]
    ax.scatter(d, s, s=4, alpha=0.4, color="tab:green", label="samples")
    grid = np.geomspace(d.min(), d.max(), 200)
    label = f"Pn = {fit.pn_dbm:.1f} dBm, gamma = {fit.gamma:.2f}"
    ax.plot(grid, fit.pn_dbm - 10 * fit.gamma * np.log10(grid), "k-", label=label)
    ax.set(xlabel="distance [m]", ylabel="RSSI [dBm]", title="log-distance fit (eq. 3)")
    ax.legend()
    err = s - (fit.pn_dbm - 10 * fit.gamma * np.log10(d))
    if with_lobes:
        ax = axes[1]
        ax.scatter(np.degrees(b), err, s=4, alpha=0.4, color="tab:green", label="error")
        bb = np.linspace(-math.pi, math.pi, 361)
        lobes = lobe_basis(bb, len(fit.lobe_weights) // 2) @ np.array(fit.lobe_weights)
        ax.plot(np.degrees(bb), lobes, "r-", label="Fourier fit")
        ax.set(xlabel="relative bearing [deg]", ylabel="error about eq. 3 [dB]", title="lobes")
        ax.legend()
    ax = axes[-1]
    label = f"without lobes, SD {fit.residual_sd_db:.2f} dB"
    ax.hist(err, 40, density=True, histtype="step", color="tab:blue", label=label)
    if with_lobes:
        lobes_at = lobe_basis(b, len(fit.lobe_weights) // 2) @ np.array(fit.lobe_weights)
        label = f"with lobes, SD {fit.residual_sd_with_lobes_db:.2f} dB"
        ax.hist(err - lobes_at, 40, density=True, histtype="step", color="tab:red", label=label)
    ax.set(xlabel="error [dB]", ylabel="density", title="noise about the model")
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---- `swarmlink radio calibrate LOG` -------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `swarmlink radio calibrate`."""
    parser.add_argument("log", type=Path, help="CSV with distance_m, rssi_dbm[, bearing_rad]")
    parser.add_argument("--out", type=Path, help="write the [ekf] TOML snippet here")
    parser.add_argument(
        "--config", type=Path, help="set the fitted [ekf] keys in this daemon config (keeps .bak)"
    )
    parser.add_argument("--plot", type=Path, help="plot PNG (default: next to LOG, .png)")
    parser.add_argument("--no-plot", action="store_true", help="do not plot")
    parser.add_argument(
        "--lobe-order", type=int, default=DEFAULT_LOBE_ORDER, help="Fourier order of the lobes"
    )


def run(args: argparse.Namespace) -> int:
    """Fit, print the TOML snippet (and write it with --out), plot; 1 on unusable samples."""
    try:
        samples = load_samples(args.log)
        fit = fit_rssi_model(
            samples.distance_m,
            samples.rssi_dbm,
            samples.bearing_rad if samples.has_bearing else None,
            args.lobe_order,
        )
    except CalibrationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    text = fit_to_toml(fit, str(args.log))
    print(text, end="")
    if args.out:
        args.out.write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    if args.config:
        try:
            update_config(args.config, fit)
        except CalibrationError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        print(
            f"updated [ekf] in {args.config} (previous version: {args.config}.bak)", file=sys.stderr
        )
    if not args.no_plot:
        png = plot_fit(fit, samples, args.plot or args.log.with_suffix(".png"))
        print(f"plot: {png}", file=sys.stderr)
    return 0
