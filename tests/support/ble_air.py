"""Test helper: bumble virtual controllers on one LocalLink, opened like real transports.

`VirtualAir.open_transport(name)` is what `BleDriver(open_transport_fn=...)` calls instead of
bumble's `open_transport`: it plugs a new virtual controller into the shared link. `unplug(name)`
does what pulling a dongle does: the controller leaves the air and the host's transport is lost.
"""

from __future__ import annotations

import asyncio

from bumble.controller import Controller
from bumble.link import LocalLink
from bumble.transport.common import AsyncPipeSink, Transport


class _ControllerSource:
    """The host's packet source: the controller, plus the `terminated` future of a transport."""

    def __init__(self, controller: Controller, link: LocalLink) -> None:
        self.controller = controller
        self.link = link
        self.terminated: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def set_packet_sink(self, sink) -> None:
        self.controller.set_packet_sink(sink)

    def close(self) -> None:
        self.lose()

    def lose(self) -> None:
        self.link.controllers.discard(self.controller)
        self.controller.set_packet_sink(None)
        if not self.terminated.done():
            self.terminated.set_result(None)


class VirtualAir:
    """A LocalLink with named virtual controllers that can be unplugged and plugged back."""

    def __init__(self) -> None:
        self.link = LocalLink()
        self.sources: dict[str, _ControllerSource] = {}
        self.unplugged: set[str] = set()

    async def open_transport(self, name: str) -> Transport:
        if name in self.unplugged:
            raise OSError(f"no such controller: {name}")
        controller = Controller(name, link=self.link)
        source = _ControllerSource(controller, self.link)
        self.sources[name] = source
        return Transport(source, AsyncPipeSink(controller))

    def unplug(self, name: str) -> None:
        self.unplugged.add(name)
        self.sources.pop(name).lose()

    def plug(self, name: str) -> None:
        self.unplugged.discard(name)
