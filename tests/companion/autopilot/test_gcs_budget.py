"""The companion's unsolicited GCS traffic fits its byte budget, whatever the neighbour count.

A real MAVLink 2 codec packs every message (its true size on the wire); the clock is simulated,
so 120 s of traffic take no time. Bytes/s at 0, 3 and 10 neighbours are printed (`-s`).
"""

from __future__ import annotations

import pytest

from companion.autopilot.codec import MavlinkCodec, mavlink2
from companion.autopilot.gcs import Estimate, GcsComponent


class CountingLink:
    """Packs each message with a real codec and counts its bytes (nothing is sent)."""

    def __init__(self) -> None:
        self.codec = MavlinkCodec(1, 191, None)
        self.mav = self.codec.mav
        self.bytes = 0
        self.kinds: dict[str, int] = {}
        self.texts: list[str] = []

    def send_message(self, msg) -> int:
        n = len(self.codec.pack(msg))
        self.bytes += n
        self.kinds[msg.get_type()] = self.kinds.get(msg.get_type(), 0) + 1
        if msg.get_type() == "STATUSTEXT":
            text = msg.text
            self.texts.append(text.decode() if isinstance(text, bytes) else text)
        return n


class NoParams:
    def names(self) -> list[str]:
        return []

    def get(self, name: str) -> float:
        raise KeyError(name)

    def set(self, name: str, value: float, source: str) -> float:
        raise KeyError(name)


def _fly(n_neighbours: int, seconds: float = 120.0) -> tuple[float, dict[str, int]]:
    link = CountingLink()
    gcs = GcsComponent(link, NoParams(), {}, budget_bps=500.0)
    gcs.set_estimates([Estimate(100 + i, 2.0 + i, 0.1 * i, 0.3, 0.2) for i in range(n_neighbours)])
    t, next_hb, next_text = 0.0, 0.0, 0.0
    while t < seconds:
        if t >= next_hb:  # the link's own 1 Hz heartbeat counts against the budget
            gcs.count_heartbeat(link.send_message(link.mav.heartbeat_encode(18, 8, 0, 0, 4)))
            next_hb += 1.0
        if t >= next_text:  # a chatty daemon: an event every 0.5 s (most are rate-limited)
            gcs.status_text(t, mavlink2.MAV_SEVERITY_INFO, "neighbour 123 heard; a long text")
            next_text += 0.5
        gcs.tick(t, int(t * 1000))
        t += 0.25
    return link.bytes / seconds, link.kinds


@pytest.mark.parametrize("n", [0, 3, 10])
def test_ground_traffic_stays_within_500_bytes_per_second(n: int) -> None:
    rate_bps, kinds = _fly(n)
    print(f"neighbours={n} bytes_per_s={rate_bps:.1f} messages={kinds}")
    assert rate_bps <= 500.0
    if n:  # every neighbour still gets its estimate through, at a lower rate when many
        per_neighbour_hz = kinds["NAMED_VALUE_FLOAT"] / 4 / n / 120.0
        assert per_neighbour_hz > (0.2 if n == 10 else 0.9), per_neighbour_hz


def test_status_texts_are_rate_limited_and_the_dropped_ones_said() -> None:
    link = CountingLink()
    gcs = GcsComponent(link, NoParams(), {})
    sent = [gcs.status_text(0.0, 6, f"text {i}") for i in range(8)]
    assert sent == [True] * 5 + [False] * 3 and gcs.texts_dropped == 3
    assert gcs.status_text(2.0, 6, "later")  # one more per 2 s, saying what was dropped
    assert gcs.texts_dropped == 0
    assert link.texts == [f"SWL: text {i}" for i in range(5)] + ["SWL: later (+3 not shown)"]


def test_a_reply_to_the_ground_station_is_never_dropped_by_the_text_limit() -> None:
    """A refused or unknown parameter is answered even right after a burst of status texts."""
    gcs = GcsComponent(CountingLink(), NoParams(), {})
    assert [gcs.status_text(0.0, 6, f"text {i}") for i in range(5)] == [True] * 5
    assert not gcs.status_text(0.1, 6, "news")  # the burst is spent: news waits
    assert gcs.status_text(0.2, 4, "no parameter SWL_NOPE", reply=True)
    assert not gcs.status_text(0.3, 6, "more news")  # the reply did not refill the budget
