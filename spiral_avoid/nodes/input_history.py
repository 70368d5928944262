"""Inputs before control: the samples of a control tick's own instant, also when a node falls behind.

The in-process pipeline and offline replay step ``t_k`` with the latest input sample stamped at or
before ``t_k``. A sim-time node that falls behind (a loaded machine, a stalled process) finds
several input messages and several ``/clock`` updates queued, and rclpy's executors take one
message per subscription per wait and run ready timers before subscriptions: its ticks would run
on inputs one or more periods old (seen in graph replay: a VPC tick at ``t_k`` used attitude of
``t_{k-3}``). Two pieces restore the rule:

- :func:`take_pending` runs, at the start of a tick, the callback of every message already queued
  on the node's input subscriptions;
- :class:`StampedHistory` keeps the last few samples of an input, so that a tick picks the one of
  its own instant (:meth:`StampedHistory.at`) even when newer ones have arrived.

Under a single-threaded executor (``ros2 run``'s default here) this gives a tick every message
queued when it starts. Under ``--multithreaded`` it is best effort: an input thread may have taken
the message of ``t_k`` and not stored it yet when the tick looks.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable
from typing import Any, Generic, TypeVar

from rclpy.exceptions import InvalidHandle

T = TypeVar("T")

SNAP_S = 1e-6
"""A sample stamped up to this much (s) after the tick's time counts as the tick's own (float stamps)."""
DEFAULT_DEPTH = 8
"""Samples kept per input: 160 ms of 50 Hz telemetry, 0.8 s of 10 Hz features."""
TAKE_LIMIT = 64
"""At most this many queued messages per subscription per call of :func:`take_pending`."""


class StampedHistory(Generic[T]):
    """The last ``depth`` samples of one input to arrive, looked up by stamp (s, node clock); thread-safe.

    The oldest *arrival* goes first, so samples from before a clock jump back (a restarted sim, a
    second replay) or stray future stamps leave after ``depth`` new ones. A sample with the stamp of
    one already held replaces it.
    """

    def __init__(self, depth: int = DEFAULT_DEPTH) -> None:
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self.depth = depth
        self._samples: deque[tuple[float, T]] = deque(maxlen=depth)
        self._lock = threading.Lock()

    def add(self, t: float, value: T) -> None:
        """Store ``value`` stamped ``t`` (s)."""
        with self._lock:
            for i, (s, _) in enumerate(self._samples):
                if s == t:
                    del self._samples[i]
                    break
            self._samples.append((t, value))

    def at(self, t: float) -> T | None:
        """The sample with the newest stamp at or before ``t`` (+ :data:`SNAP_S`); if every stamp is later,
        the one with the earliest stamp (the caller's age check decides whether a sample ahead of its
        clock is usable); None when empty."""
        with self._lock:
            if not self._samples:
                return None
            before = [e for e in self._samples if e[0] <= t + SNAP_S]
            return max(before, key=_stamp)[1] if before else min(self._samples, key=_stamp)[1]

    def latest(self) -> T | None:
        """The sample with the newest stamp, or None."""
        with self._lock:
            return max(self._samples, key=_stamp)[1] if self._samples else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._samples)


def _stamp(entry: tuple[float, Any]) -> float:
    return entry[0]


def take_pending(subscriptions: Iterable[Any], limit: int = TAKE_LIMIT) -> int:
    """Run the callback of every message already queued on ``subscriptions`` (rclpy ``Subscription``
    objects whose callbacks take the message only), oldest first per subscription, at most ``limit``
    each; returns how many ran. A destroyed subscription is skipped."""
    n = 0
    for sub in subscriptions:
        for _ in range(limit):
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:
                break
            if taken is None:
                break
            sub.callback(taken[0])
            n += 1
    return n
