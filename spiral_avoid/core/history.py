"""One stamped history: the samples of one input kept in stamp order, looked up by stamp (no rclpy).

Used by the nodes (a tick takes the sample of its own instant, a camera frame the attitude nearest
its stamp) and by offline replay (every sample of a bag, integer nanosecond stamps), so both pick
samples by the same rules:

- :meth:`StampedHistory.at`: the sample with the newest stamp at or before ``t`` (+ ``snap_s``);
- :meth:`StampedHistory.nearest`: the sample whose stamp is nearest ``t`` (the earlier on a tie).

Stamps are in whatever unit the caller uses (s in the nodes, ns offline), consistently.
"""

from __future__ import annotations

import threading
from bisect import bisect_left, bisect_right
from collections import deque
from typing import Generic, TypeVar

from spiral_avoid.core.errors import InvalidInputError

T = TypeVar("T")

SNAP_S = 1e-6
"""A sample stamped up to this much (s) after the tick's time counts as the tick's own (float stamps)."""
DEFAULT_DEPTH = 8
"""Samples kept per input: 160 ms of 50 Hz telemetry, 0.8 s of 10 Hz features."""


def age_ok(now: float, stamp: float, max_age_s: float, *, max_ahead_s: float = 0.0) -> bool:
    """True when ``stamp`` lies in ``[now - max_age_s, now + max_ahead_s]`` (s): fresh enough to use at ``now``."""
    return now - max_age_s <= stamp <= now + max_ahead_s


class StampedHistory(Generic[T]):
    """The last ``depth`` samples of one input to arrive (every sample when ``depth`` is None), kept
    sorted by stamp; thread-safe.

    The oldest *arrival* goes first, so samples from before a clock jump back (a restarted sim, a
    second replay) or stray future stamps leave after ``depth`` new ones. A sample with the stamp of
    one already held replaces it. ``what`` names the input in :meth:`nearest`'s errors.
    """

    def __init__(self, depth: int | None = DEFAULT_DEPTH, *, what: str = "sample") -> None:
        if depth is not None and depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.depth = depth
        self.what = what
        self._stamps: list[float] = []
        self._values: list[T] = []
        self._arrivals: deque[float] = deque()
        self._lock = threading.Lock()

    def add(self, t: float, value: T) -> None:
        """Store ``value`` stamped ``t``."""
        with self._lock:
            i = bisect_left(self._stamps, t)
            if i < len(self._stamps) and self._stamps[i] == t:
                self._values[i] = value
                self._arrivals.remove(t)
            else:
                if self.depth is not None and len(self._stamps) >= self.depth:
                    self._drop(self._arrivals.popleft())
                    i = bisect_left(self._stamps, t)
                self._stamps.insert(i, t)
                self._values.insert(i, value)
            self._arrivals.append(t)

    def _drop(self, t: float) -> None:
        i = bisect_left(self._stamps, t)
        del self._stamps[i]
        del self._values[i]

    def at(self, t: float, *, snap_s: float = SNAP_S, or_earliest: bool = True) -> T | None:
        """The sample with the newest stamp at or before ``t + snap_s``; if every stamp is later, the
        one with the earliest stamp when ``or_earliest`` (the caller's age check decides whether a
        sample ahead of its clock is usable), else None; None when empty."""
        with self._lock:
            i = bisect_right(self._stamps, t + snap_s) - 1
            if i >= 0:
                return self._values[i]
            return self._values[0] if or_earliest and self._values else None

    def nearest_entry(self, t: float) -> tuple[float, T] | None:
        """``(stamp, sample)`` with the stamp nearest ``t`` (the earlier one on a tie), or None when empty."""
        with self._lock:
            i = bisect_left(self._stamps, t)
            candidates = [j for j in (i - 1, i) if 0 <= j < len(self._stamps)]
            if not candidates:
                return None
            best = min(candidates, key=lambda j: abs(self._stamps[j] - t))  # min keeps the earlier on a tie
            return self._stamps[best], self._values[best]

    def nearest(self, t: float, max_gap_s: float) -> T:
        """The sample nearest ``t`` (s); raises :class:`InvalidInputError` if none is within ``max_gap_s``."""
        entry = self.nearest_entry(t)
        if entry is None:
            raise InvalidInputError(f"no {self.what} received yet")
        gap = abs(entry[0] - t)
        if gap > max_gap_s:
            raise InvalidInputError(
                f"nearest {self.what} is {gap:.3f} s away from t={t:.3f} s (limit {max_gap_s:.3f} s)"
            )
        return entry[1]

    def latest(self) -> T | None:
        """The sample with the newest stamp, or None."""
        with self._lock:
            return self._values[-1] if self._values else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._stamps)
