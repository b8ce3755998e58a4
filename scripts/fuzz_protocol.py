"""Fuzz the byte parsers that face the air: random and mutated inputs, crashes counted.

Targets (inputs split evenly, random and mutated half each):

- `message`: `companion.protocol` decoding exactly as the daemon does it (`SwarmCodec.decode`
  with two keys, an allow-list, freshness and the replay window), and an unkeyed `decode`;
  the one typed error is `MessageDecodeError`.
- `nlink_frame`: `radio_drivers.nlink.parse_frame`; the typed error is `NLinkFormatError`.
- `nlink_stream`: `NLinkDecoder.feed` with the same inputs cut in random chunks; it must never
  raise at all (it counts what it throws away).

Mutated inputs start from valid messages and frames and flip bits, overwrite, insert, delete,
truncate, splice and set boundary values; a third of the mutated messages are signed again with
the swarm key (an insider's inputs, reaching the checks after the tag) and half of the mutated
NLink frames get their length field and checksum repaired so the parser's inner checks run.
A crash is any other exception; the first few are reported with their input in hex.
Prints one JSON object:
`inputs`, `crashes`, `inputs_per_s`, plus per-target counts.

Usage: `.venv/bin/python scripts/fuzz_protocol.py [--inputs 1000000] [--seed 1]`.
Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from collections import Counter
from collections.abc import Callable

from companion import protocol
from companion.core.types import NeighbourMessage
from companion.errors import MessageDecodeError
from radio_drivers import nlink
from radio_drivers.nlink import NLinkDecoder, NLinkFormatError

T0 = 1_800_000_000.0
INTERESTING = (0x00, 0x01, 0x02, 0x04, 0x05, 0x55, 0x7F, 0x80, 0xFE, 0xFF)


def message_corpus(rng: random.Random, keys: tuple[bytes, bytes], n: int = 200) -> list[bytes]:
    """Valid messages: keyed with either key, and unkeyed, with random field values."""
    out = []
    for i in range(n):
        msg = NeighbourMessage(
            rng.choice((2, 3, 4, 42, 65535, 0)),
            protocol.sequence_start(T0 + rng.uniform(-20, 20)) + i,
            rng.uniform(-327, 327),
            rng.uniform(-327, 327),
            rng.uniform(-10, 10),
            rng.uniform(-327, 327),
            rng.randrange(256),
        )
        key = (None, keys[0], keys[1])[i % 3]
        out.append(protocol.encode(msg, key))
    return out


def nlink_corpus(rng: random.Random, n: int = 120) -> list[bytes]:
    """Valid NodeFrame0/2/3 frames with random nodes."""
    out = []
    for i in range(n):
        count = rng.randrange(0, 6)
        kind = i % 3
        if kind == 0:
            nodes = tuple(
                nlink.NodeData(rng.randrange(256), rng.randbytes(rng.randrange(0, 30)))
                for _ in range(count)
            )
            out.append(nlink.build_frame(nlink.NodeFrame0(rng.randrange(256), nodes)))
            continue
        ranges = tuple(
            nlink.NodeRange(
                rng.randrange(256),
                rng.uniform(0, 8000),
                -rng.uniform(0, 127),
                -rng.uniform(0, 127),
                system_time_ms=rng.randrange(2**32),
            )
            for _ in range(count)
        )
        cls = nlink.NodeFrame2 if kind == 1 else nlink.NodeFrame3
        out.append(nlink.build_frame(cls(rng.randrange(256), ranges)))
    return out


def mutate(rng: random.Random, data: bytes, corpus: list[bytes]) -> bytes:
    """One to four random mutations of `data` (AFL-style havoc, simplified)."""
    buf = bytearray(data)
    for _ in range(rng.randrange(1, 5)):
        op = rng.randrange(8)
        if op == 0 and buf:  # flip a bit
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
        elif op == 1 and buf:  # overwrite a byte
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 2 and buf:  # a boundary value
            buf[rng.randrange(len(buf))] = rng.choice(INTERESTING)
        elif op == 3:  # insert bytes
            at = rng.randrange(len(buf) + 1)
            buf[at:at] = rng.randbytes(rng.randrange(1, 9))
        elif op == 4 and buf:  # delete a range
            at = rng.randrange(len(buf))
            del buf[at : at + rng.randrange(1, 9)]
        elif op == 5:  # truncate
            del buf[rng.randrange(len(buf) + 1) :]
        elif op == 6:  # splice with another corpus item
            other = rng.choice(corpus)
            cut = rng.randrange(len(buf) + 1)
            buf = buf[:cut] + other[rng.randrange(len(other) + 1) :]
        elif op == 7 and buf:  # duplicate a chunk
            at = rng.randrange(len(buf))
            buf[at:at] = buf[at : at + rng.randrange(1, 17)]
    return bytes(buf)


def repair_nlink(rng: random.Random, data: bytes) -> bytes:
    """Fix a mutated frame's header, length field and checksum (so deeper checks run)."""
    if len(data) < 5:
        return data
    buf = bytearray(data)
    buf[0] = nlink.HEADER
    if rng.random() < 0.5:
        buf[1] = rng.choice((0x02, 0x04, 0x05))
    buf[2], buf[3] = len(buf) & 0xFF, len(buf) >> 8 & 0xFF
    buf[-1] = nlink.checksum(buf[:-1])
    return bytes(buf)


class Target:
    """One parser under fuzz: counts outcomes and keeps the first crashes."""

    def __init__(self, name: str, call: Callable[[bytes], object], typed: type[Exception]) -> None:
        self.name, self.call, self.typed = name, call, typed
        self.inputs = self.accepted = self.crashes = 0
        self.rejected: Counter[str] = Counter()
        self.examples: list[dict[str, str]] = []

    def run(self, data: bytes) -> None:
        self.inputs += 1
        try:
            self.call(data)
        except self.typed as exc:
            self.rejected[getattr(exc, "reason", type(exc).__name__)] += 1
            return
        except Exception as exc:  # the point of the exercise: anything else is a crash
            self.crashes += 1
            if len(self.examples) < 5:
                self.examples.append({"input_hex": data.hex(), "error": repr(exc)})
            return
        self.accepted += 1

    def summary(self) -> dict[str, object]:
        return {
            "inputs": self.inputs,
            "accepted": self.accepted,
            "rejected": dict(sorted(self.rejected.items())),
            "crashes": self.crashes,
            "crash_examples": self.examples,
        }


class _NeverRaises(Exception):
    """A typed error nothing raises: for the stream decoder, every exception is a crash."""


def resign(data: bytes, key: bytes) -> bytes:
    """The first 16 bytes with a valid tag (what only a key holder can make)."""
    body = data[: protocol.BODY_BYTES]
    return body + protocol._tag(key, body) if len(body) == protocol.BODY_BYTES else data


def build_targets(
    rng: random.Random,
) -> tuple[list[Target], dict[str, list[bytes]], tuple[bytes, bytes]]:
    keys = (rng.randbytes(32), rng.randbytes(16))
    clock = [T0]
    codec = protocol.SwarmCodec(
        keys[0],
        accept=(keys[1],),
        allowed_senders={2, 3, 4},
        freshness=protocol.Freshness(5.0, 5.0),
        wall_clock=lambda: clock[0],
    )
    stream = NLinkDecoder()

    def message(data: bytes) -> None:
        clock[0] = T0 + rng.uniform(-15.0, 15.0)  # corpus seqs are T0 +- 20 s: some fresh
        if data[:1] == b"\x00":  # one input in 256 also through the unkeyed decode
            protocol.decode(data)
        codec.decode(data)

    def feed(data: bytes) -> None:
        cut = rng.randrange(len(data) + 1)
        stream.feed(data[:cut])
        stream.feed(data[cut:])

    targets = [
        Target("message", message, MessageDecodeError),
        Target("nlink_frame", nlink.parse_frame, NLinkFormatError),
        Target("nlink_stream", feed, _NeverRaises),
    ]
    corpora = {"message": message_corpus(rng, keys), "nlink": nlink_corpus(rng)}
    return targets, corpora, keys


def fuzz(n_inputs: int, seed: int, progress: bool = True) -> dict[str, object]:
    """Run `n_inputs` inputs over the targets; the JSON-ready result."""
    rng = random.Random(seed)
    targets, corpora, keys = build_targets(rng)
    message_t, frame_t, stream_t = targets
    t_start = time.perf_counter()
    last = t_start
    for i in range(n_inputs):
        kind = i % 4  # message random, message mutated, nlink random, nlink mutated
        if kind == 0:
            message_t.run(rng.randbytes(rng.choice((16, 24, rng.randrange(0, 40)))))
        elif kind == 1:
            data = mutate(rng, rng.choice(corpora["message"]), corpora["message"])
            if rng.random() < 1 / 3:
                data = resign(data, keys[i % 8 == 1])
            message_t.run(data)
        else:
            if kind == 2:
                data = rng.randbytes(rng.randrange(0, 300))
                if data and rng.random() < 0.5:
                    data = bytes([nlink.HEADER]) + data[1:]
            else:
                data = mutate(rng, rng.choice(corpora["nlink"]), corpora["nlink"])
            if rng.random() < 0.5:
                data = repair_nlink(rng, data)
            (frame_t if i % 8 < 4 else stream_t).run(data)
        now = time.perf_counter()
        if progress and now - last >= 2.0:
            last = now
            rate = (i + 1) / (now - t_start)
            left = (n_inputs - i - 1) / rate
            print(
                f"fuzz: {i + 1:,}/{n_inputs:,} inputs, {rate:,.0f}/s, "
                f"{sum(t.crashes for t in targets)} crashes, about {left:.0f} s left",
                file=sys.stderr,
                flush=True,
            )
    seconds = time.perf_counter() - t_start
    return {
        "inputs": n_inputs,
        "crashes": sum(t.crashes for t in targets),
        "inputs_per_s": round(n_inputs / seconds, 1) if seconds > 0 else None,
        "seconds": round(seconds, 3),
        "seed": seed,
        "targets": {t.name: t.summary() for t in targets},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--inputs", type=int, default=1_000_000, help="how many inputs in all")
    parser.add_argument("--seed", type=int, default=1, help="seed of every random choice")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    args = parser.parse_args(argv)
    if args.inputs < 1:
        parser.error(f"--inputs {args.inputs} must be at least 1")
    result = fuzz(args.inputs, args.seed, progress=not args.quiet)
    print(json.dumps(result))
    return 0 if result["crashes"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
