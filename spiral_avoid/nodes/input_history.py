"""Inputs before control: the samples of a control tick's own instant, also when a node falls behind.

The in-process pipeline and offline replay step ``t_k`` with the latest input sample stamped at or
before ``t_k``. A sim-time node that falls behind (a loaded machine, a stalled process) finds
several input messages and several ``/clock`` updates queued, and rclpy's executors take one
message per subscription per wait and run ready timers before subscriptions: its ticks would run
on inputs one or more periods old (seen in graph replay: a VPC tick at ``t_k`` used attitude of
``t_{k-3}``). Two pieces restore the rule:

- :func:`take_pending` runs, at the start of a tick, the callback of every message already queued
  on the node's input subscriptions;
- :class:`~spiral_avoid.core.history.StampedHistory` (pure, shared with offline replay) keeps the
  last few samples of an input, so that a tick picks the one of its own instant
  (:meth:`~spiral_avoid.core.history.StampedHistory.at`) even when newer ones have arrived.

Under a single-threaded executor (``ros2 run``'s default here) this gives a tick every message
queued when it starts. Under ``--multithreaded`` it is best effort: an input thread may have taken
the message of ``t_k`` and not stored it yet when the tick looks.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from rclpy.exceptions import InvalidHandle

from spiral_avoid.nodes.intra_process import drain_for

TAKE_LIMIT = 64
"""At most this many queued messages per subscription per call of :func:`take_pending`."""


def take_pending(subscriptions: Iterable[Any], limit: int = TAKE_LIMIT) -> int:
    """Run the callback of every message already queued on ``subscriptions`` (rclpy ``Subscription``
    objects whose callbacks take the message only), oldest first per subscription, at most ``limit``
    each; returns how many ran. A destroyed subscription is skipped; one a container moved in-process
    (:mod:`.intra_process`) has what other threads published delivered now."""
    n = 0
    for sub in subscriptions:
        if drain_for(sub):  # moved in-process in a container: what another thread published is queued there
            continue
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
