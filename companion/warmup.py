"""Compile (or load from numba's cache) the core's kernels and say how long it took.

The daemon calls `warm_up()` before it arms, so the first control step is not the one that
compiles; `swarmlink fly --warm-up` does the same once at install time to fill the cache (a
cold compile takes seconds, a warm cache well under one). Timing lives here, not in
`companion.core`, which reads no clock.
"""

from __future__ import annotations

import time
from typing import NamedTuple


class WarmUp(NamedTuple):
    """What the warm-up did: the backend in use and the wall time it took."""

    backend: str  #: "compiled" (numba kernels) or "numpy" (the reference; nothing to compile)
    seconds: float
    reason: str = ""  #: why numpy, when it is


def warm_up() -> WarmUp:
    """Import the core's kernels and call each once (compiling or loading it); timed."""
    t0 = time.perf_counter()
    from companion.core import compiled

    used = compiled.warm_up()
    seconds = time.perf_counter() - t0
    return WarmUp("compiled" if used else "numpy", seconds, compiled.UNAVAILABLE_REASON)
