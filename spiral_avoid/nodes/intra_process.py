"""In-process delivery between the nodes of one container, as rclcpp's intra-process communication.

In a container (:mod:`.container`) the nodes share one DDS participant, yet each message between
two of them still went through the middleware: serialised, taken again, converted back to Python,
and one executor wait per subscriber. On the 40 Hz control path (VPC tick -> ``/vpc/output`` ->
supervisor -> ``/setpoint/active`` -> bridge -> SET_ATTITUDE_TARGET) that was two DDS hops and
several waits: 2.3 ms median from the VPC tick to the wire (``python -m spiral_avoid.bench.graph
--compare-compose all``).

:func:`connect` wires the nodes of a container after they are built, for every stream topic of the
graph's contract (:mod:`.topics`) whose one publisher node is in the container (``/clock``,
``/diagnostics``, the latched topics and rclpy's own topics stay on DDS: a latched message published
while a node was being built, before the wiring, must still reach the others, which DDS's
transient-local durability does; they are low-rate and off the control tick):

* the subscriptions of the container's nodes to that topic are destroyed on DDS; their callbacks
  (the gated ones, so the frame check and the rate limit of :mod:`.input_gate` still apply) are
  called with the published message object itself;
* the publisher still publishes on DDS, so bags, ``ros2 topic``, Foxglove and nodes in other
  processes see exactly what they saw (a topic no one outside listens to is not serialised at all);
* a publisher outside the container on such a topic is not heard inside it: within a composed
  group, a topic that one of its own nodes produces is that node's alone (a rogue publisher of
  ``/setpoint/active`` cannot reach the bridge). The start-up log lists the topics.

Delivery runs on the executor's thread, depth first: a message published by a callback reaches its
subscribers' callbacks before that publish returns, and what they publish in turn within them (so
the supervisor's step and the bridge's send happen inside the VPC tick, before any of them goes on
to its other topics), except to a node whose callback is already running up the stack: that message
waits for the executor, so no callback is ever re-entered. The in-process delivery comes before the
DDS publish: the control path first, observers after. A message published on another thread (the
simulator's loop, the bridge's MAVLink receiver) is queued and delivered by the executor, woken by a
guard condition, or earlier by a tick that takes its pending inputs
(:func:`~.input_history.take_pending`; within a delivery already running, that delivery takes them
in order once the callback returns). Each topic's queue keeps at most its deepest subscription's
keep-last depth, dropping the oldest as a DDS reader would (logged, at most every 5 s); a drain
delivers what was queued when it began, so a thread publishing faster than the executor takes
cannot hold it. A delivered callback that raises stops the container as any raising callback does
(its node is named), not the publisher's callback. :meth:`IntraProcess.close` (the container's
stop, before its nodes are destroyed) sends everything on DDS only from then on.

The input gates' flood pause (:mod:`.input_gate`) takes a subscription out of the executor's wait
set, which in-process delivery does not use: a member publishing a flood still has each message
checked and counted as dropped by the gate, never queued beyond the depth above.

Sim time: the members share one ``/clock`` subscription (:func:`share_clock`), and when the
simulator is a member its ``/clock`` publish sets their clocks itself (:func:`drive_clock`).

Only with the container's single-threaded executor: a multi-threaded one would run the delivered
callbacks outside their callback groups.
"""

from __future__ import annotations

import contextlib
import threading
import weakref
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from rclpy.clock import ROSClock
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import HistoryPolicy
from rclpy.subscription import Subscription
from rclpy.time import Time
from rclpy.time_source import TimeSource
from rosgraph_msgs.msg import Clock

from spiral_avoid.nodes import topics

ON_DDS_ONLY = frozenset({topics.CLOCK.name, topics.DIAGNOSTICS.name})
"""Contract topics never delivered in-process: every node's TimeSource takes ``/clock``, and
``/diagnostics`` has a publisher in every node and in the launcher. Latched topics stay on DDS too
(see :func:`connect`)."""
DEFAULT_QUEUE_DEPTH = 100
"""Messages of one topic queued from other threads, when its subscriptions keep all (KEEP_ALL)."""
QUEUE_FULL_LOG_PERIOD_S = 5.0

_BUS_OF: weakref.WeakKeyDictionary[Subscription, IntraProcess] = weakref.WeakKeyDictionary()


@dataclass
class _Topic:
    name: str
    publisher: Node
    depth: int
    """How many messages from other threads wait at most (the deepest subscription's keep-last depth)."""
    subscribers: list[tuple[Node, Callable[[Any], None]]] = field(default_factory=list)
    pending: deque[tuple[int, Any]] = field(default_factory=deque)
    """(sequence number, message) published on other threads, oldest first; guarded by the bus's lock."""
    dropped: int = 0
    """Oldest messages pushed out of a full ``pending``, as a keep-last DDS reader would."""
    dropped_logged: int = 0
    """``dropped`` as of the last warning about it."""


class IntraProcess:
    """The in-process delivery of one container (see the module doc); built by :func:`connect`."""

    def __init__(self, guard_node: Node) -> None:
        self._thread = threading.get_ident()
        self._lock = threading.Lock()
        """Guards the topics' ``pending`` queues and the sequence (other threads add, the executor takes)."""
        self._seq = 0
        self._closed = False
        self._logger = guard_node.get_logger()
        self._deferred: deque[tuple[Node, Callable[[Any], None], Any]] = deque()
        """For a node whose callback was running up the stack when its message came (a cycle)."""
        self._busy: list[Node] = []
        """Nodes with a callback on the executor thread's stack that delivery knows of."""
        self._draining = False
        self._failure: BaseException | None = None
        self.topics: dict[str, _Topic] = {}
        self._guard = guard_node.create_guard_condition(self._on_guard)

    # --- delivery --------------------------------------------------------------------------------

    def publish(self, topic: _Topic, dds_publish: Callable[[Any], None], publisher: Publisher, msg: Any) -> None:
        """Deliver ``msg`` in-process, then publish it on DDS when someone outside listens.

        On the executor's thread the subscribers' callbacks run now, each one's own publishes within it
        (so the setpoint reaches the bridge before the supervisor goes on to its other topics), except
        to a node already running up the stack, whose message waits for the executor. From any other
        thread the message is queued and the executor woken.
        """
        if self._closed:
            pass  # the container is stopping: DDS only
        elif threading.get_ident() != self._thread:
            self._enqueue(topic, msg)
            self._wake()
        else:
            self._busy.append(topic.publisher)
            try:
                self._deliver(topic, msg)
            finally:
                self._busy.pop()
        if publisher.get_subscription_count() > 0:
            dds_publish(msg)

    def _enqueue(self, topic: _Topic, msg: Any) -> None:
        """Queue ``msg`` for the executor; a full queue drops its oldest message (keep-last, as DDS would)."""
        with self._lock:
            self._seq += 1
            q = topic.pending
            if len(q) >= topic.depth:
                q.popleft()
                topic.dropped += 1
            q.append((self._seq, msg))

    def _take_queued(self) -> list[tuple[int, _Topic, Any]]:
        """Everything queued now, in publication order (what comes in meanwhile waits for the next drain)."""
        with self._lock:
            batch = [(seq, t, m) for t in self.topics.values() for seq, m in t.pending]
            for t in self.topics.values():
                t.pending.clear()
        batch.sort(key=lambda e: e[0])
        return batch

    def _wake(self) -> None:
        with contextlib.suppress(InvalidHandle):  # its node destroyed: the container is stopping
            self._guard.trigger()

    def close(self) -> None:
        """Stop delivering in-process (the container is stopping): from now on publishes go on DDS only,
        so the threads still running (the simulator's loop, the bridge's receiver) never touch a
        destroyed guard condition or callback."""
        self._closed = True
        with self._lock:
            for t in self.topics.values():
                t.pending.clear()

    def _report_drops(self) -> None:
        for t in self.topics.values():
            if t.dropped > t.dropped_logged:
                t.dropped_logged = t.dropped
                self._logger.warning(
                    f"in-process queue of {t.name} full ({t.depth}): {t.dropped} oldest message(s) dropped so far",
                    throttle_duration_sec=QUEUE_FULL_LOG_PERIOD_S,
                )

    def _deliver(self, topic: _Topic, msg: Any) -> None:
        for node, callback in topic.subscribers:
            self._call(node, callback, msg)

    def _call(self, node: Node, callback: Callable[[Any], None], msg: Any) -> None:
        if self._failure is not None:
            return  # the container is stopping
        if node in self._busy:
            self._deferred.append((node, callback, msg))
            self._wake()
            return
        self._busy.append(node)
        try:
            callback(msg)
        except Exception as exc:  # the container's rule: a raising callback stops it
            self._failure = exc
            self._wake()
        finally:
            self._busy.pop()

    def drain(self) -> None:
        """Deliver, on the executor's thread, what other threads published and what was deferred."""
        if threading.get_ident() != self._thread or self._draining:
            return  # a drain further up the stack delivers the rest, in order, once this callback returns
        self._draining = True
        try:
            for _seq, topic, msg in self._take_queued():
                if self._closed:
                    return
                self._deliver(topic, msg)
            self._report_drops()
            for _ in range(len(self._deferred)):  # bounded: a node still busy defers its message again
                self._call(*self._deferred.popleft())
        finally:
            self._draining = False

    def _on_guard(self) -> None:
        failure, self._failure = self._failure, None
        if failure is not None:
            raise failure  # spin() raises it: the container names the node from its traceback
        self.drain()


def connect(nodes: Sequence[Node]) -> IntraProcess | None:
    """Wire in-process delivery between ``nodes`` (built, not spinning yet; see the module doc).

    Returns the wiring, or None when no topic has both its publisher and a subscriber among them.
    Must be called on the thread that will spin the container's single-threaded executor.
    """
    by_name = {n.get_name(): n for n in nodes}
    contract = {t.name: t for t in topics.ALL_TOPICS if t.name not in ON_DDS_ONLY}
    pubs: dict[str, tuple[Node, Publisher]] = {}
    for node in nodes:
        for pub in node.publishers:
            local = _contract_name(node, pub.topic_name)
            t = contract.get(local)
            if t is not None and not t.latched and by_name.get(t.publisher) is node:
                pubs[pub.topic_name] = (node, pub)
    subs = [(node, sub) for node in nodes for sub in node.subscriptions if sub.topic_name in pubs]
    if not subs:
        return None
    bus = IntraProcess(nodes[0])
    for node, sub in subs:
        publisher_node, pub = pubs[sub.topic_name]
        if sub.msg_type is not pub.msg_type:
            continue  # not the contract's type: left on DDS (its own checks report it)
        entry = bus.topics.setdefault(sub.topic_name, _Topic(sub.topic_name, publisher_node, 0))
        entry.depth = max(entry.depth, _queue_depth(sub))
        entry.subscribers.append((node, sub.callback))
        _BUS_OF[sub] = bus
        node.destroy_subscription(sub)
    for name, entry in bus.topics.items():
        _, pub = pubs[name]
        dds_publish = pub.publish

        def publish(msg: Any, entry: _Topic = entry, dds: Callable[[Any], None] = dds_publish,
                    p: Publisher = pub) -> None:
            bus.publish(entry, dds, p, msg)

        pub.publish = publish  # type: ignore[method-assign]
    return bus


def _queue_depth(sub: Subscription) -> int:
    """What a subscription's reader would have kept: its keep-last depth (:data:`DEFAULT_QUEUE_DEPTH` for keep-all)."""
    qos = sub.qos_profile
    keep_last = qos.history == HistoryPolicy.KEEP_LAST
    return int(qos.depth) if keep_last and qos.depth > 0 else DEFAULT_QUEUE_DEPTH


def share_clock(nodes: Sequence[Node]) -> TimeSource | None:
    """One ``/clock`` subscription for every sim-time node of a container, instead of one each.

    Every rclpy node's TimeSource subscribes ``/clock`` itself: six takes and six executor callbacks
    per control step in a container of six. Here the first node's TimeSource sets the clocks of
    the others (``TimeSource.attach_clock``, rclpy's API for a clock driven by another node's
    subscription) and theirs unsubscribe. Returns the shared TimeSource (None: fewer than two
    sim-time nodes). ``use_sim_time`` is meant to be set at start: changed at run time afterwards, on
    the first node it switches every member's clock (the shared TimeSource drives them all), on
    another member only that member's own, and once :func:`drive_clock` took over, setting it back
    to true brings no ``/clock`` subscription back.
    """
    sources = [(n, getattr(n, "_time_source", None)) for n in nodes]
    active = [(n, ts) for n, ts in sources if isinstance(ts, TimeSource) and ts.ros_time_is_active]
    if len(active) < 2:
        return None
    _, shared = active[0]
    for node, ts in active[1:]:
        clock = node.get_clock()
        if isinstance(clock, ROSClock):
            ts.detach_node()
            shared.attach_clock(clock)
    return shared


def drive_clock(nodes: Sequence[Node], source: TimeSource) -> bool:
    """When the simulator is a member: its ``/clock`` sets the members' clocks as it publishes.

    The publish (on the simulator's loop thread) then sets the members' clocks itself, as the shared
    subscription's callback would, in the order of ``nodes`` (the executor's: rcl wakes it at the
    first clock set, so that node's timer is the first served), and still goes on DDS for everyone
    outside; the shared subscription is dropped. Sim time reaches the members' timers without a DDS
    hop or an executor wait (rcl wakes the executor when a timer's clock jumps). Returns whether
    there was such a publisher.
    """
    sim = [n for n in nodes if n.get_name() == topics.CLOCK.publisher]
    pub = next((p for n in sim for p in n.publishers if p.msg_type is Clock), None)
    if pub is None:
        return False
    dds_publish = pub.publish
    clocks = [c for c in (n.get_clock() for n in nodes) if isinstance(c, ROSClock)]

    def publish(msg: Clock) -> None:
        t = Time.from_msg(msg.clock)
        for clock in clocks:  # in the executor's order: rcl wakes it at the first, whose timer runs first
            clock.set_ros_time_override(t)
        if pub.get_subscription_count() > 0:
            dds_publish(msg)

    pub.publish = publish  # type: ignore[method-assign]
    source.detach_node()  # its subscription: the clock comes from the publish now
    return True


def drain_for(subscription: Any) -> bool:
    """Deliver what is queued in-process if ``subscription`` was moved in-process; whether it was."""
    bus = _BUS_OF.get(subscription)
    if bus is None:
        return False
    bus.drain()
    return True


def _contract_name(node: Node, resolved: str) -> str:
    """The contract's name (relative, as in :mod:`.topics`) of a resolved topic name of ``node``."""
    prefix = node.get_namespace().rstrip("/") + "/"
    return resolved[len(prefix):] if resolved.startswith(prefix) else resolved
