"""Witness of machine stalls: processes that only sleep, one pinned to each CPU, recording late wake-ups.

A process that does nothing but ``time.sleep(tick_s)`` in a loop, under ``SCHED_FIFO`` above every
node of the graph (when permitted) and pinned to one CPU, can only wake late when that CPU was taken
from everything: by the hypervisor or the kernel. It is its own process, so no interpreter lock of
the benchmark delays it. Each late wake-up is recorded as ``(cpu, monotonic time the sleep began,
how late it woke)`` (s).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from typing import Any


def _watch(cpu: int, tick_s: float, threshold_s: float, priority: int, stop: Any, out: Any) -> None:
    with_priority = False
    try:
        os.sched_setaffinity(0, {cpu})
        if priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            with_priority = True
    except OSError:
        pass
    stalls: list[tuple[int, float, float]] = []
    last = time.monotonic()
    while not stop.is_set():
        time.sleep(tick_s)
        now = time.monotonic()
        late = now - last - tick_s
        if late > threshold_s:
            stalls.append((cpu, last, late))
        last = now
    out.put((cpu, with_priority, stalls))


class StallWitness:
    """One witness process per CPU this process may run on (see the module docstring)."""

    def __init__(self, *, tick_s: float = 0.002, threshold_s: float = 0.01, realtime_priority: int = 0) -> None:
        self.tick_s, self.threshold_s = tick_s, threshold_s
        self.stalls: list[tuple[float, float]] = []
        """(monotonic time the sleep began, how late it woke), s, of every CPU, sorted."""
        self.per_cpu: dict[int, int] = {}
        self.above_the_graph = False
        """Whether every witness got its ``SCHED_FIFO`` priority (otherwise the graph's load can delay it)."""
        ctx = mp.get_context("spawn")  # never fork a process with DDS threads
        self._stop = ctx.Event()
        self._out: Any = ctx.Queue()
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
        self._procs = [
            ctx.Process(target=_watch, args=(c, tick_s, threshold_s, realtime_priority, self._stop, self._out),
                        name=f"stall-witness-{c}", daemon=True)
            for c in cpus
        ]
        for p in self._procs:
            p.start()
        self._closed = False

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the witnesses and collect what they saw (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        got_priority = []
        for _ in self._procs:
            try:
                cpu, with_priority, stalls = self._out.get(timeout=timeout_s)
            except queue.Empty:  # a witness that died: its CPU goes unwatched
                continue
            got_priority.append(with_priority)
            self.per_cpu[cpu] = len(stalls)
            self.stalls.extend((t, late) for _c, t, late in stalls)
        for p in self._procs:
            p.join(timeout=timeout_s)
            if p.is_alive():
                p.kill()
        self.stalls.sort()
        self.above_the_graph = bool(got_priority) and all(got_priority) and len(got_priority) == len(self._procs)

    def near(self, t: float, window_s: float) -> bool:
        """True when a stall began within ``window_s`` before ``t`` (or lasted over it)."""
        return any(s <= t <= s + late + window_s for s, late in self.stalls)
