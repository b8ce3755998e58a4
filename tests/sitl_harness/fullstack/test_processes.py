"""Child supervision: no orphan after SIGINT/SIGTERM/SIGKILL of the parent, crash reports, order."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from sitl_harness.fullstack.processes import (
    ChildCrashed,
    ChildNotReady,
    ChildSpec,
    Supervisor,
    pid_alive,
)

#: a child that announces itself, records the stop signal it gets in ORDER_FILE, then exits
CHILD = textwrap.dedent(
    """
    import signal, sys, time
    name, order_file = sys.argv[1], sys.argv[2]
    def record(what):
        with open(order_file, "a") as fh:
            fh.write(f"{name} {what}\\n")
    # SIGINT: Python's own KeyboardInterrupt (which exists only if SIGINT was not ignored)
    signal.signal(signal.SIGTERM, lambda *_: (record("SIGTERM"), sys.exit(0)))
    print(f"{name} ready", flush=True)
    try:
        while True:
            time.sleep(0.1)
    except KeyboardInterrupt:
        record("SIGINT")
    """
)

#: a parent that supervises two children in two stages and prints their PIDs
PARENT = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from sitl_harness.fullstack.processes import ChildSpec, Supervisor, sigterm_as_interrupt
    log_dir, order_file, child_code = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    with sigterm_as_interrupt():
        try:
            with Supervisor(log_dir) as sup:
                kids = []
                for stage, name in enumerate(["first", "second"]):
                    argv = [sys.executable, "-c", child_code, name, order_file]
                    kids.append(sup.start(ChildSpec(name, argv, stage=stage)))
                for kid in kids:
                    sup.wait_for_log(kid, "ready", timeout_s=60)
                print(json.dumps(sup.pids()), flush=True)
                while True:
                    time.sleep(0.1)
        except KeyboardInterrupt:
            print("parent stopped children", flush=True)
    """
)


def _wait_dead(pids: list[int], timeout_s: float = 30.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = [p for p in pids if pid_alive(p)]
        if not alive:
            return []
        time.sleep(0.05)
    return [p for p in pids if pid_alive(p)]


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a shell does for `cmd &`


@pytest.fixture
def parent(tmp_path, request):
    """A supervising parent process and its children's PIDs; everything killed afterwards.

    With `indirect` param "background", the parent starts with SIGINT ignored (inherited).
    """
    order_file = tmp_path / "order.txt"
    background = getattr(request, "param", None) == "background"
    proc = subprocess.Popen(
        [sys.executable, "-c", PARENT, str(tmp_path / "logs"), str(order_file), CHILD],
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=_ignore_sigint if background else None,
    )
    try:
        line = proc.stdout.readline()
        pids = json.loads(line)
        yield proc, pids, order_file
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
        for pid in _wait_dead(locals().get("pids", []), 10.0):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_parent_signal_stops_children_in_stage_order(parent, sig):
    proc, pids, order_file = parent
    assert len(pids) == 2 and all(pid_alive(p) for p in pids)
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=60)
    assert "parent stopped children" in out
    assert _wait_dead(pids) == []
    # the higher stage goes first, and each child got the polite signal (SIGINT), not a kill
    assert order_file.read_text().split("\n")[:2] == ["second SIGINT", "first SIGINT"]


@pytest.mark.parametrize("parent", ["background"], indirect=True)
def test_children_hear_sigint_even_when_the_parent_ignores_it(parent):
    proc, pids, order_file = parent
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=60)
    assert _wait_dead(pids) == []
    assert order_file.read_text().split("\n")[:2] == ["second SIGINT", "first SIGINT"]


def test_sigkill_of_parent_leaves_no_orphan(parent):
    proc, pids, _ = parent
    proc.kill()
    proc.wait(timeout=30)
    assert _wait_dead(pids) == []


def test_crash_is_reported_with_last_lines(tmp_path):
    code = "import sys\nfor i in range(30): print(f'line {i}')\nsys.exit(3)"
    with Supervisor(tmp_path, tail_lines=20) as sup:
        child = sup.start(ChildSpec("crasher", [sys.executable, "-c", code]))
        with pytest.raises(ChildCrashed) as info:
            sup.wait_until(lambda: False, timeout_s=60, what="a crash")
    err = info.value
    assert err.name == "crasher" and err.returncode == 3 and err.pid == child.pid
    assert err.last_lines == [f"line {i}" for i in range(10, 30)]
    assert "exit code 3" in str(err) and "line 29" in str(err)


def test_stubborn_child_is_forced_and_ready_timeout_names_it(tmp_path):
    code = (
        "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        "print('booting', flush=True)\nwhile True: time.sleep(0.1)"
    )
    sup = Supervisor(tmp_path)
    child = sup.start(ChildSpec("stubborn", [sys.executable, "-c", code], stop_timeout_s=0.5))
    try:
        sup.wait_for_log(child, "booting", timeout_s=60)
        with pytest.raises(ChildNotReady, match="(?s)stubborn.*never-printed.*booting"):
            sup.wait_for_log(child, "never-printed", timeout_s=0.3)
    finally:
        exits = sup.stop()
    assert [(e.name, e.forced) for e in exits] == [("stubborn", True)]
    assert exits[0].returncode == -signal.SIGTERM
    assert exits[0].cpu_s is not None and exits[0].cpu_s >= 0 and exits[0].run_s > 0
    assert not pid_alive(child.pid)


def test_duplicate_names_refused(tmp_path):
    with Supervisor(tmp_path) as sup:
        sup.start(ChildSpec("a", [sys.executable, "-c", "pass"]))
        with pytest.raises(ValueError, match="already supervised"):
            sup.start(ChildSpec("a", [sys.executable, "-c", "pass"]))


def test_hung_python_child_leaves_its_stacks_in_the_log(tmp_path):
    code = (
        "import signal, time\n"
        "for s in (signal.SIGINT, signal.SIGTERM):\n"
        "    signal.signal(s, signal.SIG_IGN)\n"
        "def stuck_here():\n"
        "    print('hanging', flush=True)\n"
        "    while True: time.sleep(0.1)\n"
        "stuck_here()\n"
    )
    spec = ChildSpec(
        "hung", [sys.executable, "-c", code], stop_timeout_s=0.3, dump_stacks_on_hang=True
    )
    with Supervisor(tmp_path) as sup:
        child = sup.start(spec)
        sup.wait_for_log(child, "hanging", timeout_s=60)
    exit_ = sup.exits[0]
    assert exit_.forced and exit_.returncode == -signal.SIGABRT
    text = child.log_path.read_text()
    assert "most recent call first" in text and "stuck_here" in text
