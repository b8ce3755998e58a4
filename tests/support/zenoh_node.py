"""One radio node as its own process, for end-to-end tests of the zenoh radio and the air node.

It opens a zenoh radio, waits until it sees the expected peers, sends `--count` frames at
`--rate-hz`, records what it hears until `--idle-s` of silence, prints one JSON summary line, and
then keeps printing peer changes (`{"event": "peers", ...}`) until it is killed or stdin closes.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from radio_drivers import open_radio


async def main(args: argparse.Namespace) -> int:
    expected = set(args.peers.split(",")) if args.peers else set()
    async with open_radio(args.spec) as radio:
        await radio.wait_peers(lambda p: expected <= p, timeout_s=60.0)
        print(json.dumps({"event": "ready", "peers": sorted(radio.peers)}), flush=True)
        await asyncio.sleep(args.settle_s)
        heard: dict[str, list[tuple[float | None, float | None]]] = {}

        async def receive() -> None:
            while True:
                try:
                    frame = await radio.recv(timeout_s=args.idle_s)
                except TimeoutError:
                    return
                heard.setdefault(frame.source, []).append((frame.rssi_dbm, frame.range_m))

        receiver = asyncio.create_task(receive())
        period = 1.0 / args.rate_hz
        loop = asyncio.get_running_loop()
        start = loop.time()
        for i in range(args.count):
            await radio.send(i.to_bytes(4, "little") + radio.address.encode())
            delay = start + (i + 1) * period - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
        await receiver
        summary = {
            "event": "summary",
            "node": radio.address,
            "sent": args.count,
            "dropped": radio.stats.dropped,
            "heard": heard,
        }
        print(json.dumps(summary), flush=True)
        last = radio.peers
        stdin_closed = loop.create_task(asyncio.to_thread(sys.stdin.read))
        while not stdin_closed.done():
            if radio.peers != last:
                last = radio.peers
                print(json.dumps({"event": "peers", "peers": sorted(last)}), flush=True)
            await asyncio.sleep(0.01)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--spec", required=True)
    parser.add_argument("--peers", default="", help="comma-separated peers to wait for")
    parser.add_argument("--count", type=int, default=100)
    parser.add_argument("--rate-hz", type=float, default=200.0)
    parser.add_argument("--settle-s", type=float, default=0.5)
    parser.add_argument("--idle-s", type=float, default=3.0)
    sys.exit(asyncio.run(main(parser.parse_args())))
