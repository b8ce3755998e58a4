"""Compiled (numba) kernels beside their numpy reference: whether they can be used.

The numpy code in `companion.core` stays the reference; the kernels in this package compute the
same numbers (to rounding, tested at 1e-9) one filter or one drone at a time in machine code.
`enabled()` says whether a Brain chosen now should use them (`brain.select_backend` asks it
once per Brain):

- `SWARMLINK_NO_NUMBA=1` in the environment forces numpy (no warning: it was asked for);
- if numba cannot be imported (or a kernel module fails to load) the core falls back to numpy
  and says so with one `CompiledUnavailableWarning`;
- `use_numpy()` is a context manager that forces numpy inside one process (tests, benchmarks).

Nothing happens at import: numba is imported at the first question. Where numba caches its
machine code, and keeping scipy off the daemon's import path, are the process's business, set
up before that question by `companion.warmup.prepare()` (the daemon, the CLI and the simulators
call it at start).
"""

from __future__ import annotations

import contextlib
import functools
import os
import warnings
from collections.abc import Iterator

#: set to 1 (or anything but "" and "0") to force the numpy reference everywhere
NO_NUMBA_ENV = "SWARMLINK_NO_NUMBA"


class CompiledUnavailableWarning(RuntimeWarning):
    """numba could not be imported or a kernel failed to load: the core runs on numpy."""


@functools.cache
def availability() -> tuple[bool, str]:
    """Can the kernels run in this process: (available, why not). Asked once per process."""
    if os.environ.get(NO_NUMBA_ENV, "") not in ("", "0"):
        return False, f"{NO_NUMBA_ENV} is set"
    try:
        from companion.core.compiled import brain_kernels, ekf_kernels  # noqa: F401
    except Exception as exc:  # ImportError, or numba refusing to set up its cache
        warnings.warn(
            f"compiled kernels unavailable ({type(exc).__name__}: {exc}); companion.core "
            f"runs on numpy (same numbers, slower). Install numba, or set {NO_NUMBA_ENV}=1 "
            f"to silence this.",
            CompiledUnavailableWarning,
            stacklevel=3,
        )
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""


def available() -> bool:
    """Are the kernels importable in this process (whatever `use_numpy` says)?"""
    return availability()[0]


def unavailable_reason() -> str:
    """Why the kernels are not available ("" when they are)."""
    return availability()[1]


_forced_numpy = 0


def enabled() -> bool:
    """Should a backend chosen now use the compiled kernels?"""
    return not _forced_numpy and available()


@contextlib.contextmanager
def use_numpy() -> Iterator[None]:
    """Choose the numpy reference inside this block (Brains built and EKF functions called in
    it; this process, not thread-safe)."""
    global _forced_numpy
    _forced_numpy += 1
    try:
        yield
    finally:
        _forced_numpy -= 1
