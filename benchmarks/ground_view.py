"""Benchmark of `swarmlink ground` with 20 simulated drones; prints one JSON object on stdout.

- `cpu_percent_one_core`: the ground tool's CPU (this process: user + system) while it takes
  everything 20 drones and their companions send (tests/support/fake_swarm.py in its own
  process: per drone HEARTBEAT x2, SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE at 10 Hz and, from
  each companion, 19 neighbours' estimates at 1 Hz as 4 NAMED_VALUE_FLOAT each: ~3,500
  messages/s), redraws the table every second and records everything to MCAP;
  `cpu_percent_baseline` the same tool over the same span with 1 drone, and their ratio;
- `estimate_age_ms_p50/p99/max`: at each table redraw, the age of every estimate on screen
  (now minus the moment its companion sent it; both processes read CLOCK_MONOTONIC);
  `newest_estimate_age_ms_p50` the newest one per redraw; `estimate_delivery_ms_p50/p99` the
  part of it spent between sending and the ground taking it in (the rest is the wait for the
  next estimate, 1 s apart per neighbour); `messages_per_s` against `messages_per_s_nominal`
  says how far the fake swarm (one Python process) kept its schedule;
- `param_set_rtt_ms_p50/p99`: PARAM_SET -> PARAM_VALUE round trip to one companion, with the
  20 drones talking (`..._baseline`: with one). The fake companion answers at once, so this is
  the ground's and the link's share; H1's daemon answers from its own loop (add its step time).
- `messages_per_s`, `record_messages`, `load_average`;
- `pipeline_*`: the same 20-drone second of traffic (one of each message per drone and
  companion, 4 (N - 1) estimate values per companion) through the ground's stages in this
  process, without threads, in microseconds per message: `receive` (a loopback UDP socket
  read by `recv_match`, as the endpoint thread does) beside `receive_plain` (with pymavlink's
  own per-system bookkeeping, as before), `parse` (pymavlink's parser alone),
  `view`, `record` (all of it, MCAP included), `record_encode` (building and encoding the
  JSON) beside `record_encode_plain` (`to_dict()` and `json.dumps` with options: what it did
  before), and per redraw `truth_ms` (`true_relatives`, one array
  operation) beside `truth_pairwise_ms` (`true_relative` per pair, as before) and `render_ms`
  (the whole table); ratios in `pipeline_speedup`. Same run, same load: those ratios are what
  to compare across machines.

Usage: `.venv/bin/python benchmarks/ground_view.py [--drones 20] [--seconds 15]`. The fake swarm is
started with the same supervision as `swarmlink sim` (it dies with this script).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ground.app import Ground  # noqa: E402
from ground.endpoints import parse_endpoint  # noqa: E402
from ground.record import GroundRecorder  # noqa: E402
from ground.table import render  # noqa: E402
from sitl_harness.fullstack.processes import sigterm_as_interrupt, supervised_popen  # noqa: E402


def progress(text: str) -> None:
    print(f"[ground bench] {text}", file=sys.stderr, flush=True)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def watch(drones: int, seconds: float, measure_params: bool) -> dict:
    """Run the ground against `drones` fake drones; its CPU, estimate ages, param RTT."""
    port = free_udp_port()
    systems = ",".join(str(i) for i in range(1, drones + 1))
    fake = supervised_popen(
        [sys.executable, "-m", "tests.support.fake_swarm", "--port", str(port),
         "--systems", systems],
        cwd=REPO, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert fake.stdout is not None and fake.stdout.readline().strip() == "ready"
        with tempfile.TemporaryDirectory() as tmp:
            recorder = GroundRecorder(Path(tmp) / "ground.mcap")
            out = io.StringIO()
            with Ground(
                [parse_endpoint(f"udpin:127.0.0.1:{port}")], recorder=recorder, out=out
            ) as g:
                found = g.wait_for_companions(range(1, drones + 1), 30.0)
                if len(found) < drones:
                    raise SystemExit(f"only {len(found)} of {drones} companions heard")
                g.step(1.0)
                ages, newest, delivery = [], [], []
                c0, t0, m0 = cpu_s(), time.monotonic(), g.view.messages
                next_draw = t0
                while time.monotonic() - t0 < seconds:
                    g.step(timeout_s=0.05)
                    now = time.monotonic()
                    if now >= next_draw:
                        render(g.view, now)  # what the operator sees, drawn as the tool does
                        per_draw = [now - sent_s for sent_s, _ in _estimate_times(g)]
                        if per_draw:
                            ages += per_draw
                            newest.append(min(per_draw))
                        delivery += [taken_s - sent_s for sent_s, taken_s in _estimate_times(g)]
                        next_draw = now + 1.0
                wall = time.monotonic() - t0
                cpu = 100.0 * (cpu_s() - c0) / wall
                rate = (g.view.messages - m0) / wall
                rtts = _param_rtts_s(g) if measure_params else []
            recorder.close()
            recorded = recorder.count
    finally:
        fake.kill()
        fake.wait(timeout=10)
    return _watch_result(drones, cpu, rate, recorded, ages, newest, delivery, rtts)


def _estimate_times(g: Ground) -> list[tuple[float, float]]:
    """(sent, taken in) monotonic seconds of every complete estimate the ground shows."""
    return [
        (e.time_boot_ms / 1000.0, e.t_s)
        for v in g.view.vehicles.values()
        if v.companion is not None
        for e in v.companion.estimates.values()
        if e.complete
    ]


def _param_rtts_s(g: Ground) -> list[float]:
    """PARAM_SET -> PARAM_VALUE round trips to companion 1 (the answered ones)."""
    rtts = []
    for k in range(10):
        t_send = time.monotonic()
        answer = g.set_param("SWL_SPEED", 0.5 + 0.01 * (k % 5), [1])[1]
        if answer.ok:
            rtts.append(time.monotonic() - t_send)
    return rtts


def _watch_result(
    drones: int,
    cpu: float,
    rate: float,
    recorded: int,
    ages: list[float],
    newest: list[float],
    delivery: list[float],
    rtts: list[float],
) -> dict:
    """`watch`'s JSON: CPU, message rate, estimate ages and delivery, param round trips."""
    ages_ms = 1000.0 * np.asarray(ages)
    newest_ms = 1000.0 * np.asarray(newest)
    res = {
        "cpu_percent_one_core": round(cpu, 1),
        "messages_per_s": round(rate, 0),
        "record_messages": recorded,
        "estimate_age_ms_p50": _pct(ages_ms, 50),
        "estimate_age_ms_p99": _pct(ages_ms, 99),
        "estimate_age_ms_max": _pct(ages_ms, 100),
        "newest_estimate_age_ms_p50": _pct(newest_ms, 50),
        "estimate_delivery_ms_p50": _pct(1000.0 * np.asarray(delivery), 50),
        "estimate_delivery_ms_p99": _pct(1000.0 * np.asarray(delivery), 99),
        "messages_per_s_nominal": drones * 5 * 10 + drones * (drones - 1) * 4,
    }
    if rtts:
        rtt_ms = 1000.0 * np.asarray(rtts)
        res["param_set_rtt_ms_p50"] = round(float(np.percentile(rtt_ms, 50)), 2)
        res["param_set_rtt_ms_p99"] = round(float(np.percentile(rtt_ms, 99)), 2)
        res["param_sets_answered"] = len(rtts)
    return res


def pipeline(drones: int, repeats: int = 5) -> dict:
    """Per-stage cost of one second of `drones` drones' traffic (see the module docstring)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as apm

    from ground.record import message_record
    from ground.view import SwarmView

    packets = _traffic_packets(apm, drones)
    n_msg = len(packets)

    def per_msg_us(fn: object, items: list) -> float:
        return _per_msg_us(fn, items, repeats)

    rx = apm.MAVLink(_Sink())
    rx.robust_parsing = True
    msgs = [m for p in packets for m in (rx.parse_buffer(p) or [])]
    out = {"parse": per_msg_us(rx.parse_buffer, packets)}
    out["receive"] = _receive_us(packets, counting=True, repeats=repeats)
    out["receive_plain"] = _receive_us(packets, counting=False, repeats=repeats)
    view = SwarmView()
    out["view"] = per_msg_us(lambda m: view.handle(m, "udpin:0.0.0.0:14550", 1.0), msgs)
    with tempfile.TemporaryDirectory() as tmp:
        rec = GroundRecorder(Path(tmp) / "p.mcap")
        out["record"] = per_msg_us(lambda m: rec.message(m, "udpin:0.0.0.0:14550", 1.0), msgs)

        rec.close()
    from companion.jsonsafe import dumps_compact

    def encode(m: object) -> None:  # what changed, alone: building and encoding the record
        dumps_compact(message_record(m, "udpin:0.0.0.0:14550", 1.0))

    def encode_plain(m: object) -> None:  # as before: to_dict(), json.dumps with options
        fields = m.to_dict()  # type: ignore[attr-defined]
        fields.pop("mavpackettype", None)
        body = {"t_s": 1.0, "endpoint": "udpin:0.0.0.0:14550", "sysid": 1, "compid": 1,
                **fields}  # fmt: skip
        json.dumps(body, separators=(",", ":"), allow_nan=False)

    out["record_encode"] = per_msg_us(encode, msgs)
    out["record_encode_plain"] = per_msg_us(encode_plain, msgs)
    pairs = [(s, n) for s in range(1, drones + 1) for n in range(1, drones + 1) if s != n]
    out["truth_ms"] = per_msg_us(lambda _: view.true_relatives(), [0]) / 1000.0
    out["truth_pairwise_ms"] = (
        per_msg_us(lambda _: [view.true_relative(a, b) for a, b in pairs], [0]) / 1000.0
    )
    out["render_ms"] = per_msg_us(lambda _: render(view, 1.0), [0]) / 1000.0
    res = {f"pipeline_{k}": round(v, 2) for k, v in out.items()}
    res["pipeline_messages"] = n_msg
    res["pipeline_speedup"] = {
        "record_encode": round(out["record_encode_plain"] / out["record_encode"], 2),
        "truth": round(out["truth_pairwise_ms"] / out["truth_ms"], 1),
        "receive": round(out["receive_plain"] / out["receive"], 2),
    }
    return res


class _Sink:
    """A MAVLink output that drops what it is given (the packets are only packed)."""

    def write(self, data: bytes) -> None:
        pass


def _traffic_packets(apm: Any, drones: int) -> list[bytes]:
    """One second of `drones` drones' traffic: one of each message per drone and companion,
    4 (N - 1) estimate values per companion."""
    tx = apm.MAVLink(_Sink())
    packets = []
    for s in range(1, drones + 1):
        tx.srcSystem, tx.srcComponent = s, 1
        packets += [m.pack(tx) for m in (
            tx.heartbeat_encode(2, 3, 137, 4, 4),
            tx.sys_status_encode(0, 0, 0, 500, 11800, -1, 87, 0, 0, 0, 0, 0, 0),
            tx.local_position_ned_encode(1000, 0.3 * s, 0.2 * s, -1.0, 0.1, 0.2, 0.0),
            tx.attitude_encode(1000, 0.0, 0.0, 0.1 * s, 0.0, 0.0, 0.0),
        )]  # fmt: skip
        tx.srcComponent = 191
        packets.append(tx.heartbeat_encode(18, 8, 0, 0, 4).pack(tx))
        for n in range(1, drones + 1):
            if n != s:
                for name, value in ((f"R{n}", 2.0), (f"B{n}", 30.0), (f"RSD{n}", 0.3),
                                    (f"BSD{n}", 8.0)):  # fmt: skip
                    packets.append(tx.named_value_float_encode(1000, name.encode(), value).pack(tx))
    return packets


def _per_msg_us(fn: object, items: list, repeats: int) -> float:
    """Microseconds per item of `fn` over `items`, the best of `repeats` passes."""
    best = float("inf")
    for _ in range(repeats):  # the best of a few: the least disturbed by other work
        t = time.perf_counter()
        for item in items:
            fn(item)  # type: ignore[operator]
        best = min(best, time.perf_counter() - t)
    return 1e6 * best / len(items)


def _receive_us(packets: list[bytes], counting: bool, repeats: int) -> float:
    """Microseconds per message read by `recv_match` from a real loopback UDP socket, with
    the ground's counting `post_message` or pymavlink's own (`counting=False`)."""
    from pymavlink import mavutil

    from ground.endpoints import _counting_post

    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    if counting:
        conn.post_message = _counting_post(conn)
    best = float("inf")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
        for _ in range(repeats):
            for p in packets:
                out.sendto(p, ("127.0.0.1", port))
            time.sleep(0.2)  # all queued in the socket before the clock starts
            t, n = time.perf_counter(), 0
            while conn.recv_match(blocking=False) is not None:
                n += 1
            best = min(best, (time.perf_counter() - t) / max(n, 1))
    conn.close()
    return 1e6 * best


def _pct(values: np.ndarray, q: float) -> float | None:
    """A percentile, rounded; None when there is nothing (one drone has no neighbour)."""
    return round(float(np.percentile(values, q)), 1) if values.size else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drones", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--pipeline-only", action="store_true", help="only the in-process stages")
    args = ap.parse_args(argv)
    if args.pipeline_only:
        print(json.dumps({"drones": args.drones, **pipeline(args.drones)}))
        return 0
    load0 = round(os.getloadavg()[0], 2)
    progress(f"baseline: 1 drone, {args.seconds:g} s")
    base = watch(1, args.seconds, measure_params=True)
    progress(f"{args.drones} drones, {args.seconds:g} s")
    full = watch(args.drones, args.seconds, measure_params=True)
    progress("pipeline stages, in this process")
    stages = pipeline(args.drones)
    base_cpu = base["cpu_percent_one_core"]
    print(json.dumps({
        "drones": args.drones,
        "seconds": args.seconds,
        **full,
        "cpu_percent_baseline": base_cpu,
        "cpu_ratio_vs_baseline": round(full["cpu_percent_one_core"] / base_cpu, 2)
        if base_cpu > 0 else None,
        "messages_per_s_baseline": base["messages_per_s"],
        "param_set_rtt_ms_p50_baseline": base.get("param_set_rtt_ms_p50"),
        "param_set_rtt_ms_p99_baseline": base.get("param_set_rtt_ms_p99"),
        "load_average": [load0, round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
        **stages,
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    with sigterm_as_interrupt():
        sys.exit(main())
