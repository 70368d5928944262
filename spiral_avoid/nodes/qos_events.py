"""QoS event handlers off the executor's path; incompatible publishers found by a slow graph check.

rclpy gives every publisher and subscription default QoS event handlers (incompatible QoS and
incompatible type, each of which only logs a warning). Each handler is a waitable, and rclpy's
executors rebuild the wait set in Python at *every* wait: measured with the pinned Jazzy rclpy
(``SingleThreadedExecutor.spin_once`` woken by a guard condition), a node with 40 publishers took
553 us per wait with the default handlers and 55 us without; 20 subscriptions 343 us and 147 us.
The graph's nodes wait several hundred times a second, so these handlers were most of their CPU
and of the delay between ``/clock`` and the 40 Hz control tick.

:func:`drop_qos_event_handlers` detaches them once a node is built. What the subscription handlers
warned about is still reported: :class:`IncompatiblePublishers` looks at the publishers of a node's
input topics at its diagnostics rate (``get_publishers_info_by_topic``), checks each one's QoS with
rclpy's own ``qos_check_compatible`` (the rule the middleware applies) and its type, and logs a
warning once per new incompatible publisher (as rclpy's default handler did) and counts them on
``/diagnostics`` (``incompatible_publishers_<input>``). Publishers lose nothing a user saw: the
subscriber side of an incompatible pair (this project's nodes, ``ros2 topic echo``, rosbag2) warns.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import cast

from rclpy.event_handler import EventHandler
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSCompatibility, QoSProfile, qos_check_compatible
from rclpy.subscription import Subscription

CHECK_PERIOD_S = 1.0
"""Graph look-ups at most this often (wall s), whatever the diagnostics rate (the launcher's is 10 Hz)."""


def drop_qos_event_handlers(node: Node) -> int:
    """Detach and destroy the QoS event handlers of every publisher and subscription of ``node``.

    Returns how many were dropped. Entities created afterwards keep theirs (call again to drop them).
    """
    dropped = 0
    entities: list[Publisher | Subscription] = [*node.publishers, *node.subscriptions]
    for entity in entities:
        handlers = list(cast("list[EventHandler]", entity.event_handlers))  # rclpy annotates one handler
        entity.event_handlers = cast(EventHandler, [])  # Node.destroy_* remove what is listed here
        for handler in handlers:
            node.remove_waitable(handler)
            handler.destroy()
            dropped += 1
    return dropped


@dataclass(frozen=True)
class Input:
    """One watched input: its name in the node's diagnostics and its subscription."""

    name: str
    subscription: Subscription
    type_name: str
    """``pkg/msg/Type`` of the subscription."""


class IncompatiblePublishers:
    """Find publishers of the watched inputs that the middleware will not connect (see the module doc)."""

    def __init__(self, node: Node, inputs: Iterable[Input], warn: Callable[[str], None]) -> None:
        self.node = node
        self.inputs = tuple(inputs)
        self.warn = warn
        self._warned: set[tuple[str, bytes]] = set()
        """(input, endpoint gid) of the incompatible publishers found at the last check, each warned about once.
        Only those still there are kept, so churning publishers cannot grow it."""
        self._counts: dict[str, int] = {}
        self._next_check = -math.inf

    def check(self, wall_s: float | None = None) -> dict[str, int]:
        """``{input name: incompatible publishers}``, looked up at most every :data:`CHECK_PERIOD_S` of
        wall time ``wall_s`` (``time.monotonic()``; None = look now); warns once per newly seen one."""
        if wall_s is not None:
            if wall_s < self._next_check:
                return self._counts
            self._next_check = wall_s + CHECK_PERIOD_S
        counts: dict[str, int] = {}
        present: set[tuple[str, bytes]] = set()
        for inp in self.inputs:
            try:
                topic = inp.subscription.topic_name
            except InvalidHandle:  # destroyed (a container delivers it in-process now): nothing to match
                self.inputs = tuple(i for i in self.inputs if i is not inp)
                continue
            sub_qos = inp.subscription.qos_profile
            n = 0
            for info in self.node.get_publishers_info_by_topic(topic):
                why = incompatibility(info.qos_profile, sub_qos, info.topic_type, inp.type_name)
                if why is None:
                    continue
                n += 1
                key = (inp.name, bytes(info.endpoint_gid))
                present.add(key)
                if key not in self._warned:
                    self.warn(f"publisher {info.node_namespace.rstrip('/')}/{info.node_name} on '{topic}' "
                              f"is not heard: {why}")
            counts[inp.name] = n
        self._warned = present  # a publisher that left is forgotten (warned again if it comes back)
        self._counts = counts
        return counts


def incompatibility(pub_qos: QoSProfile, sub_qos: QoSProfile, pub_type: str, sub_type: str) -> str | None:
    """Why a publisher (``pub_qos``, ``pub_type``) cannot reach a subscription, or None if it can."""
    if pub_type != sub_type:
        return f"it publishes {pub_type}, this node takes {sub_type}"
    compat, reason = qos_check_compatible(pub_qos, sub_qos)
    if compat == QoSCompatibility.ERROR:
        return f"incompatible QoS ({reason.strip() or 'offered below requested'})"
    return None
