"""Compiled (numba) kernels beside their numpy reference: whether they are in use, and warm-up.

The numpy code in `companion.core` stays the reference; the kernels in this package compute the
same numbers (to rounding, tested at 1e-9) one filter or one drone at a time in machine code,
which removes the ~1-2 us per numpy operation that dominated small batches (a daemon's few
neighbours). `enabled()` says whether callers should use them:

- `SWARMLINK_NO_NUMBA=1` in the environment forces numpy (no warning: it was asked for);
- if numba cannot be imported (or a kernel module fails to load) the core falls back to numpy
  and says so with one `CompiledUnavailableWarning`;
- `use_numpy()` is a context manager that forces numpy inside one process (tests, benchmarks).

Kernels are compiled with `cache=True`: the first process compiles (seconds) and stores machine
code; later ones load it (a fraction of a second). numba caches next to the sources
(`__pycache__`); when the package directory is not writable (a system install) and
`NUMBA_CACHE_DIR` is unset, it is pointed at `$XDG_CACHE_HOME/swarmlink/numba` (default
`~/.cache/swarmlink/numba`) before numba is imported. `warm_up()` calls every kernel once on
tiny inputs so that a daemon compiles (or loads) them before it arms; the caller times it
(nothing in the core reads a clock).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import warnings
from collections.abc import Iterator, Mapping, MutableMapping
from pathlib import Path

#: set to 1 (or anything but "" and "0") to force the numpy reference everywhere
NO_NUMBA_ENV = "SWARMLINK_NO_NUMBA"


class CompiledUnavailableWarning(RuntimeWarning):
    """numba could not be imported or a kernel failed to load: the core runs on numpy."""


def select_cache_dir(package_dir: Path, environ: Mapping[str, str]) -> str | None:
    """The NUMBA_CACHE_DIR to set, or None to leave numba's default (next to the sources).

    None when the environment already sets one or `package_dir/__pycache__` is writable;
    otherwise the user cache directory (`$XDG_CACHE_HOME` or `~/.cache`) + `swarmlink/numba`.
    """
    if environ.get("NUMBA_CACHE_DIR"):
        return None
    if _writable(package_dir / "__pycache__"):
        return None
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "swarmlink", "numba")


def _writable(directory: Path) -> bool:
    """Can files be created in `directory` (made if missing)? Tried for real, not os.access
    (which says yes to root on a read-only mount)."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".swarmlink-probe-"):
            pass
    except OSError:
        return False
    return True


def _load(environ: MutableMapping[str, str]) -> tuple[bool, str]:
    """Import numba and the kernel modules; (available, why not)."""
    if environ.get(NO_NUMBA_ENV, "") not in ("", "0"):
        return False, f"{NO_NUMBA_ENV} is set"
    cache_dir = select_cache_dir(Path(__file__).resolve().parent, environ)
    if cache_dir is not None:
        environ["NUMBA_CACHE_DIR"] = cache_dir
    try:
        _import_numba_without_scipy()
        from companion.core.compiled import ekf_kernels  # noqa: F401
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


@contextlib.contextmanager
def _scipy_hidden() -> Iterator[None]:
    """`import scipy` fails inside this block unless scipy is loaded already."""
    if "scipy" in sys.modules:
        yield
        return
    sys.modules["scipy"] = None  # type: ignore[assignment]  # import scipy -> ImportError
    try:
        yield
    finally:
        if sys.modules.get("scipy", 0) is None:
            del sys.modules["scipy"]


def _import_numba_without_scipy() -> None:
    """Import numba; if scipy is not loaded yet, hide it meanwhile.

    numba imports scipy (and scipy.linalg) only to check its version and to offer BLAS-backed
    `np.linalg`, which no kernel here uses; on a dev machine with the `sim` extra that would put
    scipy on the daemon's import path (~15 MB, tens of ms). A process that has scipy already
    (simulator, reports) is left as it is. Compiling or loading a kernel looks for scipy too:
    `warm_up` hides it the same way.
    """
    with _scipy_hidden():
        import numba  # noqa: F401


AVAILABLE, UNAVAILABLE_REASON = _load(os.environ)
_forced_numpy = 0


def enabled() -> bool:
    """Should the core use the compiled kernels right now?"""
    return AVAILABLE and not _forced_numpy


@contextlib.contextmanager
def use_numpy() -> Iterator[None]:
    """Run the numpy reference inside this block (this process, not thread-safe)."""
    global _forced_numpy
    _forced_numpy += 1
    try:
        yield
    finally:
        _forced_numpy -= 1


def warm_up() -> bool:
    """Compile (or load from the cache) every kernel by calling it on tiny inputs.

    Returns whether the kernels are in use (False: numpy, nothing to warm). The caller times it.
    """
    if not AVAILABLE:
        return False
    from companion.core.compiled import warm

    with _scipy_hidden():
        warm.run()
    return True
