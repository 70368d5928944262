"""The process launcher: children in their own session that die with their parent, and the stop sequence.

A child (:func:`start_child`) runs in its own session (process group) with its output in a log file (or
discarded) and ``PR_SET_PDEATHSIG`` so that even a SIGKILLed parent leaves no child behind. Stopping
(:func:`stop_children`): SIGCONT (a stopped child acts on no other signal), SIGINT to each process group,
wait, SIGTERM, wait, SIGKILL, then SIGKILL to whatever is left of each group. Also the graph's
environment (:func:`graph_env`), a free UDP port and a process's state and end signal.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

_PR_SET_PDEATHSIG = 1


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free right now (the kernel's choice for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def graph_env(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of the graph's processes: localhost discovery, own domain, this package importable."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; conflicts with the discovery range
    env["ROS_DOMAIN_ID"] = str(domain_id)
    pkg_root = str(Path(__file__).resolve().parents[2])
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if pkg_root not in parts:
        env["PYTHONPATH"] = os.pathsep.join([pkg_root, *parts])
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    return env


try:
    _LIBC: Any = ctypes.CDLL(None)
except OSError:  # pragma: no cover - not Linux/glibc
    _LIBC = None


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """preexec_fn: SIGTERM this child when the launcher dies (Linux ``PR_SET_PDEATHSIG``); nothing else."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


@dataclass
class Child:
    """One node process."""

    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    exit_code: int | None = None

    @property
    def pid(self) -> int:
        return int(self.popen.pid)

    def poll(self) -> int | None:
        if self.exit_code is None:
            self.exit_code = self.popen.poll()
        return self.exit_code

    def tail(self, n: int = 15) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


def start_child(name: str, cmd: Sequence[str], *, env: Mapping[str, str], log_path: Path | None) -> Child:
    """Start ``cmd`` as child ``name``: stdin closed, stdout and stderr into ``log_path`` (None: discarded),
    in its own session (process group) and ``PR_SET_PDEATHSIG`` (it dies with this process).

    Call it before any thread exists in this process (``preexec_fn`` runs between fork and exec).
    """
    path = Path(os.devnull) if log_path is None else log_path
    log_file = path.open("wb")
    popen = subprocess.Popen(
        list(cmd),
        stdin=subprocess.DEVNULL,
        stdout=log_file,
        stderr=subprocess.STDOUT,
        env=dict(env),
        start_new_session=True,
        preexec_fn=_die_with_parent,
    )
    return Child(name, popen, path, log_file)


def unique_children(children: Iterable[Child]) -> list[Child]:
    """Each child process once (the nodes of a ``--compose`` group share theirs), in order."""
    return list({id(c): c for c in children}.values())


def continue_children(children: Iterable[Child]) -> None:
    """SIGCONT every live child's process group: a stopped (SIGSTOP) child acts on no other signal."""
    for c in children:
        if c.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.pid, signal.SIGCONT)


def escalate(children: Sequence[Child], *, grace_s: float, term_s: float) -> None:
    """SIGINT to every live child's process group, wait up to ``grace_s`` (wall s), then SIGTERM and up to
    ``term_s``, then SIGKILL and up to 5 s; stops as soon as every child has exited."""
    for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, term_s), (signal.SIGKILL, 5.0)):
        live = [c for c in children if c.poll() is None]
        if not live:
            break
        for c in live:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(c.pid, sig)
        deadline = time.monotonic() + wait_s
        for c in live:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            c.poll()


def reap_children(children: Iterable[Child]) -> None:
    """SIGKILL whatever is left in each child's process group (it had none) and close its log file."""
    for c in children:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(c.pid, signal.SIGKILL)  # anything left in the child's group (it had none)
        c.log_file.close()


def stop_children(children: Sequence[Child], *, grace_s: float = 10.0, term_s: float = 3.0) -> dict[str, int | None]:
    """The whole stop sequence for one group of children (:func:`continue_children`, :func:`escalate`,
    :func:`reap_children`); returns each child's exit code by name (negative: the signal that ended it)."""
    once = unique_children(children)
    continue_children(once)
    escalate(once, grace_s=grace_s, term_s=term_s)
    reap_children(once)
    return {c.name: c.exit_code for c in children}


def process_state(pid: int) -> str | None:
    """The state letter of ``pid`` in ``/proc/<pid>/stat`` (``R``, ``S``, ``T`` stopped, ``Z``, ...); None if gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def signal_name(exit_code: int | None) -> str | None:
    """The signal that ended a child (``SIGKILL`` for exit code -9), None when it exited by itself."""
    if exit_code is None or exit_code >= 0:
        return None
    try:
        return signal.Signals(-exit_code).name
    except ValueError:
        return f"signal {-exit_code}"
