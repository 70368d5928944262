"""Input admission before any parsing: per-topic rate limit (token bucket, pausable callback group) and frame."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.subscription import Subscription

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.health import NodeHealth
from spiral_avoid.nodes.native_frames import to_native


class TokenBucket:
    """``rate_hz`` tokens per second, at most ``burst`` held; refilled by whichever of the node clock
    and the wall clock advanced more since the last call (s), so sim time faster than real time is
    not throttled and a frozen sim clock does not starve an input. Pure arithmetic, no locking."""

    def __init__(self, rate_hz: float, burst: int) -> None:
        if not (rate_hz > 0.0 and burst >= 1):
            raise ValueError(f"need rate_hz > 0 and burst >= 1, got {rate_hz!r}, {burst!r}")
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        self.tokens = float(burst)
        self._node_t: float | None = None
        self._wall_t = 0.0

    def take(self, node_t: float, wall_t: float) -> bool:
        """Take one token at node time ``node_t`` and wall time ``wall_t`` (s); False when none is left."""
        if self._node_t is not None:
            # a node clock that jumped back (restarted sim, second replay) refills by the wall clock only
            dt = max(wall_t - self._wall_t, node_t - self._node_t, 0.0)
            self.tokens = min(self.burst, self.tokens + dt * self.rate_hz)
        self._node_t, self._wall_t = node_t, wall_t
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False

    def wait_s(self) -> float:
        """Wall time (s) until half the burst is back, at the latest (at least one token)."""
        return max(0.0, (max(1.0, 0.5 * self.burst) - self.tokens) / self.rate_hz)


class GatedCallbackGroup(MutuallyExclusiveCallbackGroup):
    """A mutually exclusive callback group whose subscriptions an :class:`InputGate` can pause.

    A paused subscription is left out of the executor's wait set until its pause ends (wall clock),
    so the messages that flood it meanwhile stay in (and fall out of) the DDS reader's keep-last
    queue without waking the executor. Its QoS event handlers (deadline, ...) are paused with it:
    with Fast DDS they wait on the subscription's own listener, which every arriving message
    notifies, so leaving them in the wait set woke the executor once per flooding message (measured:
    1100 empty wake-ups per second under a 1 kHz flood, 50-70 % of a core). A tick that takes queued
    messages itself (:func:`~spiral_avoid.nodes.input_history.take_pending`) still gets them, through
    the gate.
    """

    def __init__(self) -> None:
        super().__init__()  # type: ignore[no-untyped-call]
        self._paused_until: dict[int, float] = {}

    def pause(self, entity: Any, until_wall_s: float) -> None:
        """Leave ``entity`` (and a subscription's event handlers) out of the executor's waits until
        ``time.monotonic()`` reaches ``until_wall_s``."""
        self._paused_until[id(entity)] = until_wall_s
        for handler in getattr(entity, "event_handlers", None) or ():
            self._paused_until[id(handler)] = until_wall_s

    def paused(self, entity: Any) -> bool:
        """Whether ``entity`` is paused now."""
        until = self._paused_until.get(id(entity))
        if until is None:
            return False
        if time.monotonic() < until:
            return True
        self._paused_until.pop(id(entity), None)
        return False

    def can_execute(self, entity: Any) -> bool:
        return not self.paused(entity) and bool(super().can_execute(entity))  # type: ignore[no-untyped-call]


class InputGate:
    """Cheap admission of one input's messages, before any parsing: the rate limit, then the frame.

    The rate limit is the topic's token bucket (``rate_limit_hz``, ``rate_burst``; see
    :mod:`~spiral_avoid.nodes.topics`): a message that finds it empty is dropped and counted
    (``dropped_<name>_flood``) and the subscription is paused until a token is back. A message in one
    of the topic's ROS-convention frames (``ros_frames``) is converted in place into the native frame
    (:func:`to_native`), so the callback only ever sees native frames; one in any other frame is
    rejected and counted (``rejected_<name>_frame``; the log names the frame and the accepted ones).
    Both log through :class:`NodeHealth`, rate-limited; conversions are counted (``converted_<name>``).
    """

    def __init__(self, node: Node, health: NodeHealth, name: str, topic: topics.Topic) -> None:
        self.node = node
        self.health = health
        self.name = name
        self.topic = topic
        self.frame_ids = topic.frame_ids
        self.bucket = TokenBucket(topic.rate_limit_hz, topic.rate_burst) if topic.rate_limit_hz > 0.0 else None
        self.group: GatedCallbackGroup | None = None
        self.subscription: Any = None
        self._clock = node.get_clock()

    def admit(self, msg: Any) -> bool:
        """True when ``msg`` may be parsed and used."""
        bucket = self.bucket
        if bucket is not None:
            wall = time.monotonic()
            if not bucket.take(self._clock.now().nanoseconds * 1e-9, wall):
                if self.group is not None and self.subscription is not None:
                    self.group.pause(self.subscription, wall + bucket.wait_s())
                self.health.drop(
                    f"{self.name}_flood",
                    f"{self.topic.name} above {bucket.rate_hz:g} messages/s: message dropped, input paused",
                )
                return False
        if self.frame_ids is not None:
            try:
                kind = to_native(self.topic, msg)
            except InvalidInputError as exc:
                self.health.reject(f"{self.name}_frame", str(exc))
                return False
            if kind != "native":
                self.health.count(f"converted_{self.name}")
        return True


def gated_subscription(
    node: Node,
    health: NodeHealth,
    group: GatedCallbackGroup,
    name: str,
    topic: topics.Topic,
    msg_type: Any,
    callback: Callable[[Any], None],
) -> Subscription:
    """Subscribe ``callback`` to ``topic`` (:func:`~spiral_avoid.nodes.topics.subscription_qos`) behind an
    :class:`InputGate` named ``name``,
    in ``group`` (which the gate pauses under a flood). Returns the subscription; its ``callback``
    (what :func:`~spiral_avoid.nodes.input_history.take_pending` runs) is the gated one."""
    gate = InputGate(node, health, name, topic)

    def gated(msg: Any) -> None:
        if gate.admit(msg):
            callback(msg)

    sub = node.create_subscription(msg_type, topic.name, gated, topics.subscription_qos(topic), callback_group=group)
    gate.group, gate.subscription = group, sub
    health.watch_publishers(name, sub, topic.type_name)
    return sub
