"""Real-time scheduling of a node process (Linux ``SCHED_FIFO``), opt-in per node.

Every node takes the read-only parameter ``realtime_priority`` (0 = the kernel's normal scheduling,
the default; 1..98 = ``SCHED_FIFO`` at that priority). :func:`apply_realtime_priority` moves every
thread the process has (the executor's, the DDS middleware's, the simulator's pacing loop and the
bridge's MAVLink receiver) and, by inheritance, every thread it starts later. A woken ``SCHED_FIFO``
thread preempts normally scheduled work at once instead of waiting for its turn, which is what keeps
the 40 Hz period's jitter in the sub-millisecond range on a loaded 2-core flight computer. Each node
still sleeps between messages (its CPU use barely changes), but while one runs, normally scheduled
work on that core (a recorder, a ground-station link, other programs) and lower-priority nodes
wait; the kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``) keeps 5 % of
each core for normal work even if a node were stuck in a loop. On a refusal nothing is changed
(threads already moved are put back).

It needs ``CAP_SYS_NICE`` or an rtprio limit of at least the priority (``ulimit -r``; set it for a
user with ``@group - rtprio 98`` in ``/etc/security/limits.conf``). When refused, the node logs
why and runs with normal scheduling: it is a timing improvement, never a reason not to fly.

:data:`GRAPH_PRIORITIES` is what ``spiral-avoid-launch --realtime`` gives each node: the simulator
(the clock every sim-time timer beats to) highest, then the 40 Hz chain in the order it runs each
period (VPC, supervisor, bridge: at each ``/clock`` they all wake, and the VPC's solve is what the
other two wait for), then the 10 Hz image path.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

PARAM = "realtime_priority"
"""The parameter every node declares (read-only: scheduling is set once, at start-up; its spec is
:data:`spiral_avoid.core.local_params.REALTIME_PRIORITY`)."""

GRAPH_PRIORITIES: dict[str, int] = {
    "quadrotor_sim": 30,
    "vpc_controller": 29,
    "resolution_supervisor": 28,
    "mavlink_bridge": 27,
    "feature_ingest": 26,
    "avoidance_decision": 25,
}
"""``--realtime`` priorities of the launcher's nodes (the recorder and the monitor stay normal)."""


@dataclass(frozen=True)
class RealtimeResult:
    """What :func:`apply_realtime_priority` did: ``applied`` threads, or why not (``error``)."""

    priority: int
    applied: int = 0
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.priority == 0 or (not self.error and self.applied > 0)

    def describe(self) -> str:
        """One line for the log and ``/diagnostics``."""
        if self.priority == 0:
            return "normal scheduling"
        if self.ok:
            return f"SCHED_FIFO priority {self.priority} ({self.applied} threads)"
        return f"normal scheduling (SCHED_FIFO priority {self.priority} refused: {self.error})"


def _thread_ids() -> list[int]:
    return process_thread_ids() or [0]  # no /proc: the calling thread only


def apply_realtime_priority(priority: int) -> RealtimeResult:
    """Put every thread of this process under ``SCHED_FIFO`` at ``priority`` (0: leave scheduling alone).

    Never raises for a refusal: the result says what happened. ``ValueError`` for a priority out of
    1..98 (the parameter's range already rules that out).
    """
    if priority == 0:
        return RealtimeResult(0)
    if not 1 <= priority <= 98:
        raise ValueError(f"{PARAM} must be 0..98, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        return RealtimeResult(priority, error="this platform has no SCHED_FIFO")
    param = os.sched_param(priority)
    moved: list[int] = []
    for tid in _thread_ids():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            moved.append(tid)
        except ProcessLookupError:
            continue  # the thread ended meanwhile
        except PermissionError:
            _restore(moved)
            limit = _rtprio_limit()
            return RealtimeResult(
                priority,
                0,
                f"no permission (needs CAP_SYS_NICE or an rtprio limit >= {priority}; ulimit -r is {limit})",
            )
        except OSError as exc:
            _restore(moved)
            return RealtimeResult(priority, 0, str(exc))
    return RealtimeResult(priority, len(moved))


def _restore(tids: list[int]) -> None:
    """All or nothing: put threads already moved back under normal scheduling."""
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            continue


def _rtprio_limit() -> str:
    try:
        import resource

        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
        return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    except (ImportError, AttributeError, OSError):
        return "unknown"


def process_thread_ids(pid: int | str = "self") -> list[int]:
    """Thread ids of process ``pid`` (default: this one; empty when it is gone or there is no /proc)."""
    try:
        return sorted(int(t) for t in os.listdir(Path("/proc") / str(pid) / "task"))
    except OSError:
        return []
