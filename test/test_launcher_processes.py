"""The launcher's process launcher (:mod:`spiral_avoid.launcher.processes`): a child dies with its parent
(``PR_SET_PDEATHSIG``, even when the parent is SIGKILLed), and the stop sequence ends a child that ignores
SIGINT (SIGTERM, then SIGKILL) and one that is stopped (SIGCONT first)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from spiral_avoid.launcher.processes import Child, process_state, start_child, stop_children

DEADLINE_S = 10.0
"""Wall s within which each awaited condition must hold (far above what it takes)."""


def _until(cond: Callable[[], bool], timeout_s: float = DEADLINE_S) -> bool:
    """Poll ``cond()`` every 10 ms until it holds or ``timeout_s`` of wall time passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() >= deadline:
            return cond()
        time.sleep(0.01)
    return True


def _gone(pid: int) -> bool:
    """The process ``pid`` no longer runs: no ``/proc/<pid>`` (or only its zombie, awaiting its new parent)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return process_state(pid) in (None, "Z")


def _python(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


@pytest.fixture
def children() -> Iterator[list[Child]]:
    """Children a test starts: killed (their whole process group) and reaped at its end whatever happened."""
    started: list[Child] = []
    yield started
    for c in started:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(c.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            c.popen.wait(timeout=5)
        c.log_file.close()


def _start(children: list[Child], tmp_path: Path, name: str, code: str) -> Child:
    """Start ``code`` (Python) as child ``name``; it prints ``ready`` once it has set itself up."""
    c = start_child(name, _python(code), env=dict(os.environ), log_path=tmp_path / f"{name}.log")
    children.append(c)
    assert _until(lambda: "ready" in c.tail()), f"{name} never got ready: {c.tail()!r}"
    return c


def test_a_child_dies_when_its_parent_is_sigkilled(tmp_path: Path) -> None:
    parent_code = f"""
        import os, sys, time
        from pathlib import Path
        from spiral_avoid.launcher.processes import start_child
        c = start_child("sleeper", [sys.executable, "-c", "import time; time.sleep(120)"], env=dict(os.environ),
                        log_path=Path({str(tmp_path / "sleeper.log")!r}))
        print(c.pid, flush=True)
        time.sleep(120)
        """
    parent = subprocess.Popen(_python(parent_code), stdout=subprocess.PIPE, text=True)
    child_pid: int | None = None
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline()
        child_pid = int(line)
        assert not _gone(child_pid)
        assert os.getpgid(child_pid) == child_pid  # its own session and process group
        parent.kill()
        parent.wait(timeout=5)
        assert _until(lambda: _gone(child_pid)), f"child {child_pid} outlived its SIGKILLed parent"
    finally:
        parent.kill()
        parent.wait(timeout=5)
        if child_pid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child_pid, signal.SIGKILL)


def test_the_stop_sequence_escalates_to_sigterm_for_a_child_that_ignores_sigint(
        tmp_path: Path, children: list[Child]) -> None:
    c = _start(children, tmp_path, "deaf_to_sigint", """
        import signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print("ready", flush=True)
        time.sleep(120)
        """)
    t0 = time.monotonic()
    codes = stop_children([c], grace_s=0.5, term_s=5.0)
    assert codes == {"deaf_to_sigint": -signal.SIGTERM}
    assert time.monotonic() - t0 < 0.5 + 5.0  # ended by SIGTERM within its timeout, before any SIGKILL
    assert c.log_file.closed


def test_the_stop_sequence_escalates_to_sigkill_for_a_child_that_ignores_sigint_and_sigterm(
        tmp_path: Path, children: list[Child]) -> None:
    c = _start(children, tmp_path, "deaf", """
        import signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        print("ready", flush=True)
        time.sleep(120)
        """)
    t0 = time.monotonic()
    codes = stop_children([c], grace_s=0.3, term_s=0.3)
    assert codes == {"deaf": -signal.SIGKILL}
    assert time.monotonic() - t0 < 0.3 + 0.3 + 5.0


def test_the_stop_sequence_continues_a_stopped_child_so_that_sigint_ends_it(
        tmp_path: Path, children: list[Child]) -> None:
    c = _start(children, tmp_path, "stopped", """
        import time
        print("ready", flush=True)
        time.sleep(120)
        """)
    os.kill(c.pid, signal.SIGSTOP)
    assert _until(lambda: process_state(c.pid) in ("T", "t"))
    codes = stop_children([c], grace_s=5.0, term_s=5.0)
    assert codes == {"stopped": -signal.SIGINT}  # SIGCONT, then its SIGINT: no SIGTERM, no SIGKILL needed
    assert _gone(c.pid)


def test_output_goes_to_the_log_file_or_nowhere(tmp_path: Path, children: list[Child]) -> None:
    logged = _start(children, tmp_path, "logged", 'import sys; print("ready"); print("oops", file=sys.stderr)')
    assert _until(lambda: logged.poll() is not None)
    assert logged.tail().splitlines() == ["ready", "oops"]
    quiet = start_child("quiet", _python('print("ready")'), env=dict(os.environ), log_path=None)
    children.append(quiet)
    assert _until(lambda: quiet.poll() is not None)
    assert quiet.exit_code == 0 and quiet.log_path == Path(os.devnull) and quiet.tail() == ""
    assert stop_children([logged, quiet]) == {"logged": 0, "quiet": 0}
