"""Processes as the tests see them through ``/proc`` (Linux): no psutil needed."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path


def proc_stats() -> Iterator[tuple[int, list[str]]]:
    """``(pid, fields)`` of every process whose ``/proc/<pid>/stat`` could be read; ``fields`` are the
    ones after the command name: ``[state, ppid, pgrp, ...]``."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            yield int(d.name), (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue


def cmdline(pid: int) -> list[bytes]:
    """The argv of ``pid`` (empty when it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return []
