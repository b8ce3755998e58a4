"""Child-process supervision for full-stack runs: start, watch, report crashes, stop in order.

Every child gets its own process group (so a terminal's Ctrl-C reaches only the supervisor, which
then shuts the children down in order) and `PR_SET_PDEATHSIG = SIGKILL` set through ctypes (so no
child outlives the supervisor, even when the supervisor itself is SIGKILLed). A child's stdout and
stderr go to its own log file, nothing lost; a crash is reported with the child's last log lines.

    with Supervisor(out_dir / "logs") as sup:
        air = sup.start(ChildSpec("air", [sys.executable, "-m", "swarmlink", "air", ...], stage=0))
        sup.wait_for_log(air, "listening", timeout_s=20)
        ...                      # sup.check() raises ChildCrashed if a child died on its own
    # leaving the block stops stage 2 first (all of it at once), then stage 1, then stage 0

PR_SET_PDEATHSIG fires when the *thread* that forked the child exits: call `start` from the main
thread (or a thread that lives as long as the run).

`supervised_popen` is the same start-up (own process group, death with the parent) for callers
that want a plain `subprocess.Popen` with pipes: benchmarks and tests that start processes use
it, so nothing they start outlives them, whatever kills them.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(None, use_errno=True)
_prctl = _libc.prctl
_prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
_prctl.restype = ctypes.c_int


class ProcessError(Exception):
    """Base of the supervision errors."""


class ChildCrashed(ProcessError):
    """A child exited while the run still needed it; carries its exit code and last log lines."""

    def __init__(self, name: str, pid: int, returncode: int, last_lines: Sequence[str]):
        self.name, self.pid, self.returncode = name, pid, returncode
        self.last_lines = list(last_lines)
        how = f"signal {-returncode}" if returncode < 0 else f"exit code {returncode}"
        tail = "\n".join(f"    | {line}" for line in self.last_lines) or "    | (no output)"
        super().__init__(f"{name} (pid {pid}) stopped with {how}; its last log lines:\n{tail}")


class ChildNotReady(ProcessError):
    """A child did not become ready (print its ready line) in time."""


@dataclass(frozen=True)
class ChildSpec:
    """How to start one child: its command line, and how to stop it politely.

    `stage`: children of the highest stage are stopped first, all of one stage at once.
    `stop_signal` is sent first; after `stop_timeout_s` the group gets SIGTERM, then SIGKILL
    (SIGABRT in between for `dump_stacks_on_hang`).
    """

    name: str
    argv: Sequence[str]
    env: Mapping[str, str] | None = None
    cwd: Path | None = None
    stage: int = 0
    stop_signal: int = signal.SIGINT
    stop_timeout_s: float = 8.0
    #: a Python child: run it with faulthandler on, and SIGABRT it before SIGKILL when it
    #: hangs, so its log ends with the stack of every thread (where it was stuck)
    dump_stacks_on_hang: bool = False


@dataclass(frozen=True)
class ChildExit:
    """How a child ended: its exit code and whether it had to be forced (SIGTERM/SIGKILL)."""

    name: str
    pid: int
    returncode: int
    forced: bool
    cpu_s: float | None = None  #: user + system CPU time just before it was asked to stop
    run_s: float | None = None  #: how long it had been running then


@dataclass
class Child:
    """A running child: its spec, process and log file."""

    spec: ChildSpec
    popen: subprocess.Popen[bytes]
    log_path: Path
    stopping: bool = field(default=False)
    started_s: float = field(default_factory=time.monotonic)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def pid(self) -> int:
        return self.popen.pid

    def running(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n_lines: int = 20) -> list[str]:
        """The last `n_lines` lines the child wrote (stdout and stderr together)."""
        return tail_lines(self.log_path, n_lines)


def tail_lines(path: Path, n_lines: int = 20, max_bytes: int = 64_000) -> list[str]:
    """The last lines of a text file (reads at most `max_bytes` from its end)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - max_bytes))
            data = fh.read()
    except FileNotFoundError:
        return []
    lines = data.decode(errors="replace").splitlines()
    return lines[-n_lines:]


def _child_setup(parent_pid: int) -> None:
    """Runs in the forked child before exec: die with the parent (no orphans, even on SIGKILL).

    SIGINT and SIGTERM get their default disposition back: a supervisor started in the
    background by a shell ignores SIGINT, and ignored signals survive exec, but the children
    must hear the polite stop signal.
    """
    _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    if os.getppid() != parent_pid:  # the parent died between fork and prctl
        os._exit(1)


def supervised_popen(argv: Sequence[str], **popen_kwargs: object) -> subprocess.Popen:
    """`subprocess.Popen(argv, ...)` whose child dies with this process (SIGKILL by
    PR_SET_PDEATHSIG, even when this process is SIGKILLed) in its own process group.

    Call it from the main thread, or from a thread that lives as long as the child should (the
    death signal fires when the forking thread exits). Other keyword arguments go to Popen;
    `start_new_session=True` (a session is a process group too) replaces the group.
    """
    parent = os.getpid()
    group = {} if popen_kwargs.get("start_new_session") else {"process_group": 0}
    kwargs: dict[str, object] = {**group, "close_fds": True, **popen_kwargs}
    return subprocess.Popen(list(argv), preexec_fn=lambda: _child_setup(parent), **kwargs)  # type: ignore[call-overload]


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time a live process has used so far (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pid_alive(pid: int) -> bool:
    """True while `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
    except (FileNotFoundError, ProcessLookupError):
        return False
    state = stat.rsplit(b")", 1)[1].split()[0]
    return state not in (b"Z", b"X")


class Supervisor:
    """Starts children, watches them, reports crashes and stops them in stage order."""

    def __init__(self, log_dir: Path, tail_lines: int = 20):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.tail_n = tail_lines
        self.children: list[Child] = []
        self.exits: list[ChildExit] = []
        self._lock = threading.Lock()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self, spec: ChildSpec) -> Child:
        """Start one child with its output going to `<log_dir>/<name>.log`."""
        if any(c.name == spec.name for c in self.children):
            raise ValueError(f"a child named {spec.name!r} is already supervised")
        env = dict(os.environ if spec.env is None else spec.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        if spec.dump_stacks_on_hang:
            env.setdefault("PYTHONFAULTHANDLER", "1")
        log_path = self.log_dir / f"{spec.name}.log"
        with open(log_path, "ab") as log_fh:
            popen = supervised_popen(
                spec.argv,
                stdin=subprocess.DEVNULL,
                stdout=log_fh,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=spec.cwd,
            )
        child = Child(spec, popen, log_path)
        with self._lock:
            self.children.append(child)
        log.info("started %s (pid %d): %s", spec.name, popen.pid, " ".join(spec.argv))
        return child

    def pids(self) -> list[int]:
        """PIDs of every child ever started (running or not)."""
        return [c.pid for c in self.children]

    def check(self) -> None:
        """Raise ChildCrashed for the first child that exited on its own."""
        for child in self.children:
            if not child.stopping and child.popen.poll() is not None:
                child.stopping = True  # report it once
                raise ChildCrashed(child.name, child.pid, child.popen.returncode, child.tail())

    def wait_until(
        self, condition: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.05
    ) -> None:
        """Poll `condition` until true, checking for crashes; ChildNotReady after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            self.check()
            if time.monotonic() > deadline:
                raise ChildNotReady(f"timed out after {timeout_s:g} s waiting for {what}")
            time.sleep(poll_s)

    def wait_for_log(self, child: Child, text: str, timeout_s: float) -> None:
        """Wait until `text` appears in the child's log."""

        def seen() -> bool:
            try:
                return text.encode() in child.log_path.read_bytes()
            except FileNotFoundError:
                return False

        try:
            self.wait_until(seen, timeout_s, f"{child.name} to print {text!r}")
        except ChildNotReady as exc:
            last = "\n".join(f"    | {line}" for line in child.tail(self.tail_n))
            raise ChildNotReady(
                f"{exc}; its last log lines:\n{last or '    | (no output)'}"
            ) from None

    def stop(self, after_stage: Callable[[int], None] | None = None) -> list[ChildExit]:
        """Stop every child, highest stage first; a second Ctrl-C escalates to SIGKILL.

        `after_stage(stage)` runs once each stage has stopped (e.g. to let go of a link to the
        next stage's children before they go).
        """
        stages = sorted({c.spec.stage for c in self.children}, reverse=True)
        try:
            for stage in stages:
                self._stop_group([c for c in self.children if c.spec.stage == stage])
                if after_stage is not None:
                    after_stage(stage)
        except KeyboardInterrupt:
            log.warning("interrupted during shutdown: killing every child")
            self._kill_all()
            raise
        finally:
            self._kill_all()
        return self.exits

    def _stop_group(self, group: list[Child]) -> None:
        live = [c for c in group if c.running()]
        now = time.monotonic()
        usage = {c.pid: (cpu_seconds(c.pid), now - c.started_s) for c in live}
        for c in group:
            c.stopping = True
        for c in live:
            _signal_group(c.pid, c.spec.stop_signal)
        forced: set[str] = set()
        # polite signal -> stop_timeout_s -> SIGTERM -> 3 s -> (SIGABRT: a Python child's
        # faulthandler writes every thread's stack to its log) -> 2 s -> SIGKILL
        steps = [(signal.SIGTERM, None), (signal.SIGABRT, 3.0), (signal.SIGKILL, 2.0)]
        for escalation, wait_s in steps:
            if escalation == signal.SIGABRT:
                targets = [c for c in live if c.spec.dump_stacks_on_hang]
            else:
                targets = live
            timeout = max((c.spec.stop_timeout_s for c in live), default=0.0)
            _wait_all(live, timeout if wait_s is None else wait_s)
            live = [c for c in live if c.running()]
            if not live:
                break
            for c in targets:
                if not c.running():
                    continue
                log.warning("%s did not stop in time: sending %s", c.name, escalation.name)
                forced.add(c.name)
                _signal_group(c.pid, escalation)
        _wait_all(live, 5.0)
        for c in group:
            if not any(e.pid == c.pid for e in self.exits):
                rc = c.popen.poll()
                rc = -signal.SIGKILL if rc is None else rc
                cpu, run = usage.get(c.pid, (None, None))
                self.exits.append(ChildExit(c.name, c.pid, rc, c.name in forced, cpu, run))

    def _kill_all(self) -> None:
        for c in self.children:
            c.stopping = True
            if c.popen.poll() is None:  # never signal a reaped child's id: it may be reused
                _signal_group(c.pid, signal.SIGKILL)
        for c in self.children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(timeout=5.0)


def _signal_group(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def _wait_all(children: list[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for c in children:
        remaining = max(0.0, deadline - time.monotonic())
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.popen.wait(timeout=remaining)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside the block, SIGTERM (and SIGHUP) raise KeyboardInterrupt, so Ctrl-C's cleanup runs."""

    def raise_interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, raise_interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
