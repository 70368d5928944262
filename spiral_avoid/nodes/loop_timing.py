"""Wall-clock timing of a node's control-rate loop: period jitter and missed ticks, in O(1) per tick.

A node calls :meth:`LoopTiming.tick` with the control instant it serves (sim or node-clock time, s)
and the wall time (``time.monotonic()``, s) at which it served it. Between two consecutive instants
(one control period apart) the wall interval should be the nominal wall period, ``T_s`` divided by
the real-time factor. The node does not know the factor, so the nominal is the mean wall period of
the current unbroken run of ticks (at rate 1 it converges on ``T_s``); the jitter of an interval is
``|interval - nominal|``. Deviations go into a fixed histogram (10 us bins up to 100 ms, the last
bin holding everything beyond), so the node can report percentiles of its whole life at any time
without storing the samples.

Missed ticks: instants skipped between two served ones (the instant jumped by more than one
period). A jump back in time (sim restarted) starts a new run and counts nothing.

Trace: :meth:`LoopTiming.trace_to` also writes every served instant as a CSV line
``instant_s,wall_s`` (``time.monotonic()``, which is one clock for every process of the machine),
so a benchmark can line the loops of several nodes up instant by instant.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import TextIO

BIN_S = 1e-5
"""Histogram bin width, s."""
N_BINS = 10_000
"""Bins; the last one also holds every deviation of ``(N_BINS - 1) * BIN_S`` or more."""
BLOCK = 100
"""Bins per block of the percentile walk (``N_BINS`` is a multiple)."""


class LoopTiming:
    """Period-jitter histogram of one loop (see the module docstring).

    One thread calls :meth:`tick`; reading the summary from another thread (the node's diagnostics
    timer) is safe under the GIL and at worst one tick behind.
    """

    def __init__(self, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be a positive number of seconds, got {period_s!r}")
        self.period_s = float(period_s)
        self.counts = [0] * N_BINS
        self.blocks = [0] * (N_BINS // BLOCK)
        """Deviations per block of :data:`BLOCK` consecutive bins."""
        self.intervals = 0
        """Intervals between consecutive instants measured."""
        self.ticks = 0
        """Distinct instants served."""
        self.missed = 0
        self.max_s = 0.0
        self._last_k: int | None = None
        self._last_wall = 0.0
        self._run_k0 = 0
        self._run_wall0 = 0.0
        self._trace: TextIO | None = None
        self.trace_error = ""
        """Why the trace stopped early (a write failed), or empty."""

    def trace_to(self, path: Path) -> None:
        """Write every served instant to the CSV file ``path`` (created with a header; parents too).

        Raises ``OSError`` when the file cannot be created.
        """
        path.parent.mkdir(parents=True, exist_ok=True)
        f = path.open("w", encoding="utf-8", buffering=1 << 16)
        f.write("instant_s,wall_s\n")
        self._trace = f  # only now: the loop may already be ticking on another thread

    def close(self) -> None:
        """Flush and close the trace file (if any); a failing last flush is recorded, not raised."""
        trace, self._trace = self._trace, None
        if trace is not None:
            try:
                trace.close()
            except OSError as exc:
                self.trace_error = f"closing the trace failed: {exc}"

    def tick(self, instant_s: float, wall_s: float) -> None:
        """Record that the loop served control instant ``instant_s`` (s) at wall time ``wall_s`` (s)."""
        if not (math.isfinite(instant_s) and math.isfinite(wall_s)):
            return
        k = round(instant_s / self.period_s)
        last = self._last_k
        if last is not None and k == last:
            return  # the same instant again (a re-send): the first one counts
        self.ticks += 1
        trace = self._trace
        if trace is not None:
            try:
                trace.write(f"{instant_s:.6f},{wall_s:.6f}\n")
            except ValueError:  # closed by the node's shutdown while this loop still ran
                pass
            except OSError as exc:  # disk full, ...: the loop goes on, the trace stops
                self._trace = None
                self.trace_error = f"trace write failed: {exc}"
                with contextlib.suppress(OSError):
                    trace.close()
        if last is None or k < last:
            self._start_run(k, wall_s)
            return
        if k > last + 1:
            self.missed += k - last - 1
            self._start_run(k, wall_s)
            return
        interval = wall_s - self._last_wall
        self._last_k, self._last_wall = k, wall_s
        if k - self._run_k0 < 2:
            return  # one interval is no estimate of the nominal period yet
        nominal = (wall_s - self._run_wall0) / (k - self._run_k0)
        dev = abs(interval - nominal)
        self.max_s = max(self.max_s, dev)
        self._count(min(N_BINS - 1, int(dev / BIN_S)))
        self.intervals += 1

    def _start_run(self, k: int, wall_s: float) -> None:
        self._last_k, self._last_wall = k, wall_s
        self._run_k0, self._run_wall0 = k, wall_s

    def percentiles_s(self, *qs: float) -> list[float]:
        """The ``q``-th percentiles (0..100) of the deviations, s (upper edge of the bin); NaN before any.

        Each one walks the blocks of :data:`BLOCK` bins, then the bins of its block: at most
        ``N_BINS / BLOCK + BLOCK`` steps. Every heartbeat reads it (10 Hz in the launched graph); a walk
        of every bin up to the worst deviation's took 70-170 us once that was 17 ms. Plain Python on
        purpose: a numpy ``cumsum`` of that size releases the GIL, and in a container every release
        lets another thread in before the executor gets it back.
        """
        n = self.intervals  # once: the loop's thread may add one meanwhile
        if n == 0:
            return [math.nan] * len(qs)
        return [self._percentile(max(1, math.ceil(q * n / 100.0 - 1e-9))) for q in qs]  # nearest rank

    def _percentile(self, rank: int) -> float:
        """Upper edge (s) of the bin holding the ``rank``-th smallest deviation (the max for the last bin)."""
        seen = 0
        blocks = self.blocks
        for b, n in enumerate(blocks):
            if seen + n >= rank:
                counts = self.counts
                for i in range(b * BLOCK, (b + 1) * BLOCK):
                    seen += counts[i]
                    if seen >= rank:  # the overflow bin's only bound is the max
                        return self.max_s if i == N_BINS - 1 else min((i + 1) * BIN_S, self.max_s)
                break
            seen += n
        return self.max_s

    def _count(self, i: int) -> None:
        """One deviation in bin ``i``. The bin before its block, both before ``intervals`` (the caller):
        a reader on another thread then never finds a block short of what its bins hold."""
        self.counts[i] += 1
        self.blocks[i // BLOCK] += 1

    def summary(self) -> dict[str, str]:
        """Diagnostics key-values: ``loop_jitter_{p50,p99,max}_ms``, ``loop_intervals``, ``loop_ticks_missed``."""
        def ms(v: float) -> str:
            return "nan" if math.isnan(v) else f"{1e3 * v:.3f}"

        p50, p99 = self.percentiles_s(50.0, 99.0)
        out = {
            "loop_jitter_p50_ms": ms(p50),
            "loop_jitter_p99_ms": ms(p99),
            "loop_jitter_max_ms": ms(self.max_s if self.intervals else math.nan),
            "loop_intervals": str(self.intervals),
            "loop_ticks_missed": str(self.missed),
        }
        if self.trace_error:
            out["loop_trace_error"] = self.trace_error
        return out
