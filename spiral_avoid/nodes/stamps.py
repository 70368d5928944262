"""Time helpers of the nodes: seconds <-> ``builtin_interfaces/Time``, the node clock, stamp age checks."""

from __future__ import annotations

from builtin_interfaces.msg import Time as TimeMsg
from rclpy.node import Node

from spiral_avoid.core.history import age_ok

__all__ = ["age_ok", "now_s", "time_msg"]


def time_msg(t: float) -> TimeMsg:
    """Seconds -> builtin_interfaces/Time (``t`` >= 0)."""
    ns = max(0, round(t * 1e9))
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def now_s(node: Node) -> float:
    """The node clock's time in seconds (sim time when ``use_sim_time`` is set)."""
    return float(node.get_clock().now().nanoseconds) * 1e-9
