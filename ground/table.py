"""The live table of `swarmlink ground`: one block per vehicle, one line per neighbour estimate.

    sys  mode      armed  batt   companion  position (N, E, alt)      heard
      1  GUIDED    yes    87 %   active     ( 1.20,  0.40, 1.0) local  0.1 s ago
           neighbour 2   est  3.02 m  +41.0 deg (sd 0.21 m, 6.0 deg)  true  2.95 m  +39.2 deg  0.4 s

Pure text from a `SwarmView` and the current time; the caller redraws it (TTY) or prints it.
"""

from __future__ import annotations

import math

from ground.view import SwarmView, Vehicle


def _age(now_s: float, t_s: float) -> str:
    return "-" if not math.isfinite(t_s) else f"{max(0.0, now_s - t_s):.1f} s"


def _vehicle_line(v: Vehicle, now_s: float) -> str:
    batt = "-" if v.battery_pct is None else f"{v.battery_pct:.0f} %"
    if v.battery_pct is None and v.battery_v is not None:
        batt = f"{v.battery_v:.1f} V"
    comp = "-" if v.companion is None else v.companion.state
    if v.companion is not None and v.companion.lost:
        comp = "LOST"
    if v.has_position:
        pos = f"({v.north_m:6.2f}, {v.east_m:6.2f}, {-v.down_m:4.1f}) {v.position_source}"
    else:
        pos = "(no position)"
    heard = "LOST" if v.lost else _age(now_s, v.last_heard_s)
    return (
        f"{v.system_id:>4}  {v.mode[:9]:<9} {'yes' if v.armed else 'no':<5}  {batt:>6}  "
        f"{comp:<9}  {pos:<32} {heard}"
    )


def render(view: SwarmView, now_s: float) -> str:
    """The whole table as text."""
    head = (
        f"{'sys':>4}  {'mode':<9} {'armed':<5}  {'batt':>6}  {'companion':<9}  "
        f"{'position (N, E, alt) m':<32} heard"
    )
    lines = [head, "-" * len(head)]
    truths = view.true_relatives()
    for sysid in sorted(view.vehicles):
        v = view.vehicles[sysid]
        lines.append(_vehicle_line(v, now_s))
        if v.companion is None:
            continue
        for nid in sorted(v.companion.estimates):
            e = v.companion.estimates[nid]
            if not e.complete:
                continue
            est = f"est {e.range_m:5.2f} m {math.degrees(e.bearing_rad):+6.1f} deg"
            sd = ""
            if math.isfinite(e.range_sd_m) and math.isfinite(e.bearing_sd_rad):
                sd = f" (sd {e.range_sd_m:.2f} m, {math.degrees(e.bearing_sd_rad):.1f} deg)"
            truth = truths.get((sysid, nid))
            true_s = "" if truth is None else (
                f"  true {truth[0]:5.2f} m {math.degrees(truth[1]):+6.1f} deg"
            )  # fmt: skip
            lines.append(f"        neighbour {nid:<3} {est}{sd}{true_s}  {_age(now_s, e.t_s)}")
        if v.companion.texts:
            _, _, text = v.companion.texts[-1]
            lines.append(f"        last text: {text}")
    if not view.vehicles:
        lines.append("(no vehicle heard yet)")
    return "\n".join(lines)
