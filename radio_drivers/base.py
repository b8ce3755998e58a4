"""The one interface every radio medium implements, and the shared work behind it.

A driver moves opaque payloads (it never decodes the swarm message) and says, per received frame,
how strong (`rssi_dbm`) or how far (`range_m`) the sender was, when the medium measures it.

    async with open_radio("zenoh:demo/1?connect=tcp/127.0.0.1:7447") as radio:
        await radio.send(payload)
        async for frame in radio:          # ends when the driver is closed
            ...

A subclass implements `capabilities`, `_open`, `_close` and `_send`, and hands received frames
to `_deliver` (from the event loop) or `_deliver_threadsafe` (from a library's own thread). The
base class owns the bounded receive queue (the oldest frame is dropped when full, and counted),
background tasks (a task that dies fails the driver, as `fail()` does: the reader gets a
RadioLinkError), the set
of peers a medium can see (`peers`, `wait_peers`), and translating unexpected exceptions raised
while opening or sending into `RadioLinkError`.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import logging
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, ClassVar, Self

from radio_drivers.errors import (
    PayloadTooLargeError,
    RadioClosedError,
    RadioError,
    RadioLinkError,
    RadioSpecError,
)

log = logging.getLogger(__name__)

DEFAULT_QUEUE_FRAMES = 1024


@dataclass(frozen=True, slots=True)
class Frame:
    """One received payload and what the medium measured about it."""

    payload: bytes
    source: str  #: link-level address of the sender (zenoh node name, BLE address, UWB id)
    rx_time_s: float  #: the driver's clock (time.monotonic by default) when it arrived
    rssi_dbm: float | None = None  #: None when the medium does not measure signal strength
    range_m: float | None = None  #: None when the medium does not measure distance
    raw: Any = None  #: driver-specific extras (e.g. the zenoh attachment, a BLE report)


@dataclass(frozen=True, slots=True)
class Capabilities:
    """What a medium can do: measure RSSI, measure range, how many bytes fit in one frame."""

    measures_rssi: bool
    measures_range: bool
    max_payload_bytes: int
    can_send: bool = True  #: False for receive-only media (e.g. a scanner)


@dataclass(slots=True)
class RadioStats:
    """Counters a driver keeps: frames sent, received (queued) and dropped (queue full)."""

    sent: int = 0
    received: int = 0
    dropped: int = 0
    extra: dict[str, int] = field(default_factory=dict)  #: driver-specific counters


class RadioDriver(abc.ABC):
    """Base class of all radio drivers: an async context manager with `send` and a frame stream."""

    #: the spec scheme this driver answers to (`zenoh`, `ble`, `mem`, ...)
    scheme: ClassVar[str] = ""

    def __init__(
        self, *, queue_frames: int = DEFAULT_QUEUE_FRAMES, clock: Callable[[], float] | None = None
    ) -> None:
        if queue_frames < 1:
            raise ValueError(f"queue_frames must be at least 1, got {queue_frames}")
        self.queue_frames = queue_frames
        self.clock: Callable[[], float] = clock or time.monotonic
        self.stats = RadioStats()
        self._queue: collections.deque[Frame] = collections.deque()
        self._state = "new"  # new -> open -> closed
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wakeup: asyncio.Event | None = None
        self._failure: BaseException | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._peers: set[str] = set()

    # ---- what a driver implements ------------------------------------------------------------

    @classmethod
    def from_spec(cls, body: str, **options: Any) -> Self:
        """Build the driver from the part of a spec after `scheme:` (each driver documents it)."""
        raise RadioSpecError(f"driver {cls.__name__} cannot be built from a spec string")

    @property
    @abc.abstractmethod
    def capabilities(self) -> Capabilities:
        """What this medium measures and carries."""

    @property
    @abc.abstractmethod
    def address(self) -> str:
        """This radio's own link-level address (what receivers see as `Frame.source`)."""

    @abc.abstractmethod
    async def _open(self) -> None:
        """Acquire the medium; called once by `open()` on the running loop."""

    @abc.abstractmethod
    async def _close(self) -> None:
        """Release the medium; called once by `close()` after background tasks are cancelled."""

    @abc.abstractmethod
    async def _send(self, payload: bytes) -> None:
        """Put one payload on the air (length already checked)."""

    # ---- public API --------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    async def open(self) -> Self:
        """Open the medium; RadioLinkError (or a more precise RadioError) when it cannot."""
        if self._state != "new":
            raise RadioClosedError(f"{self!r} was already opened once; make a new driver")
        self._loop = asyncio.get_running_loop()
        self._wakeup = asyncio.Event()
        self._state = "open"
        try:
            await self._open()
        except BaseException as exc:
            self._state = "closed"
            await self._cancel_tasks()
            if isinstance(exc, RadioError | asyncio.CancelledError):
                raise
            raise RadioLinkError(f"cannot open {self!r}: {exc}") from exc
        return self

    async def close(self) -> None:
        """Close the medium (idempotent); readers waiting in `recv` end with RadioClosedError."""
        if self._state != "open":
            self._state = "closed"
            return
        self._state = "closed"
        await self._cancel_tasks()
        try:
            await self._close()
        finally:
            self._peers.clear()
            if self._wakeup is not None:
                self._wakeup.set()

    async def __aenter__(self) -> Self:
        return await self.open()

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def send(self, payload: bytes) -> None:
        """Transmit one payload to whoever can hear this radio."""
        self._check_usable()
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        caps = self.capabilities
        if not caps.can_send:
            raise RadioLinkError(f"{self!r} is receive-only")
        if len(payload) > caps.max_payload_bytes:
            raise PayloadTooLargeError(
                f"{len(payload)} bytes do not fit one {self.scheme} frame "
                f"(at most {caps.max_payload_bytes})"
            )
        try:
            await self._send(bytes(payload))
        except RadioError:
            raise
        except Exception as exc:
            raise RadioLinkError(f"send on {self!r} failed: {exc}") from exc
        self.stats.sent += 1

    async def recv(self, timeout_s: float | None = None) -> Frame:
        """The next frame; TimeoutError after `timeout_s`; RadioClosedError once closed, empty."""
        deadline = None if timeout_s is None else asyncio.get_running_loop().time() + timeout_s
        while True:
            if self._queue:
                return self._queue.popleft()
            self._check_usable()
            assert self._wakeup is not None
            self._wakeup.clear()
            if deadline is None:
                await self._wakeup.wait()
            else:
                remaining = deadline - asyncio.get_running_loop().time()
                if remaining <= 0:
                    raise TimeoutError(f"no frame on {self!r} within {timeout_s} s")
                try:
                    await asyncio.wait_for(self._wakeup.wait(), remaining)
                except TimeoutError:
                    continue

    def __aiter__(self) -> _FrameIterator:
        return _FrameIterator(self)

    def pending(self) -> int:
        """How many frames wait in the receive queue."""
        return len(self._queue)

    @property
    def peers(self) -> frozenset[str]:
        """Addresses of the radios this medium currently knows to be alive (if it can tell)."""
        return frozenset(self._peers)

    async def wait_peers(
        self, condition: Callable[[frozenset[str]], bool], timeout_s: float
    ) -> frozenset[str]:
        """Wait until `condition(peers)` holds; TimeoutError after `timeout_s`."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not condition(self.peers):
            self._check_usable()
            assert self._wakeup is not None
            self._wakeup.clear()
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise TimeoutError(f"peers of {self!r} still {sorted(self.peers)}")
            try:
                await asyncio.wait_for(self._wakeup.wait(), remaining)
            except TimeoutError:
                pass
        return self.peers

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.scheme}:{self.address} {self._state}>"

    # ---- helpers for subclasses --------------------------------------------------------------

    def _check_usable(self) -> None:
        if self._failure is not None:
            raise RadioLinkError(f"{self!r} failed: {self._failure}") from self._failure
        if self._state != "open":
            raise RadioClosedError(f"{self!r} is not open (use `async with` or `await open()`)")

    def _deliver(self, frame: Frame) -> None:
        """Queue a received frame (call on the event loop); drops the oldest when full."""
        if self._state != "open":
            return
        if len(self._queue) >= self.queue_frames:
            self._queue.popleft()
            self.stats.dropped += 1
        self._queue.append(frame)
        self.stats.received += 1
        self._notify()

    def _deliver_threadsafe(self, frame: Frame) -> None:
        """Queue a received frame from any thread (e.g. a library callback)."""
        self._call_threadsafe(self._deliver, frame)

    def _peer_up(self, address: str) -> None:
        if address != self.address and address not in self._peers:
            self._peers.add(address)
            log.debug("%r: peer %s up", self, address)
            self._notify()

    def _peer_down(self, address: str) -> None:
        if address in self._peers:
            self._peers.discard(address)
            log.debug("%r: peer %s down", self, address)
            self._notify()

    def _call_threadsafe(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is None or self._state != "open":
            return
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop is closing: nothing can take the frame any more
            self.stats.dropped += 1

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]:
        """Run a background task owned by the driver; if it dies, the driver fails."""
        task = asyncio.get_running_loop().create_task(self._guard(coro), name=f"{self!r} {name}")
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        # a task cancelled before its first step never awaits `coro`: close it (no warning)
        task.add_done_callback(lambda _: coro.close())
        return task

    async def _guard(self, coro: Coroutine[Any, Any, None]) -> None:
        try:
            await coro
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            log.error("%r: background task failed: %s", self, exc)
            self.fail(exc)

    def fail(self, exc: BaseException) -> None:
        """Mark the driver failed: readers and senders get a RadioLinkError from now on.

        Public so that a user of the driver can fail it too (e.g. a send that hung): its reader
        then sees a RadioLinkError and can restart the driver. Call on the event loop.
        """
        if self._failure is None:
            self._failure = exc
        self._notify()

    def _notify(self) -> None:
        if self._wakeup is not None:
            self._wakeup.set()

    async def _cancel_tasks(self) -> None:
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)


class _FrameIterator:
    """`async for frame in radio`: yields frames until the driver is closed."""

    def __init__(self, radio: RadioDriver) -> None:
        self._radio = radio

    def __aiter__(self) -> _FrameIterator:
        return self

    async def __anext__(self) -> Frame:
        try:
            return await self._radio.recv()
        except RadioClosedError:
            if self._radio._state == "closed":
                raise StopAsyncIteration from None
            raise
