"""In-process delivery in a container (spiral_avoid.nodes.intra_process), over real DDS.

Plain rclpy nodes named like the graph's, with the contract's topics, in one context (as in the
container): what moves in-process, what DDS still carries, what an outside publisher reaches,
the order of nested deliveries, a raising callback, and the shared ``/clock``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import rclpy
from node_harness import Harness
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.nodes import intra_process, topics
from spiral_avoid.nodes.input_history import take_pending
from spiral_avoid.nodes.stamps import time_msg


def _msg(t: float, frame: str = "") -> JointState:
    m = JointState()
    m.header.stamp = time_msg(t)
    m.header.frame_id = frame
    m.name, m.position = ["x"], [t]
    return m


def _stamp(m: Any) -> float:
    return float(m.header.stamp.sec) + 1e-9 * float(m.header.stamp.nanosec)


class _Graph:
    """feature_ingest -> /avoidance/features -> vpc_controller, avoidance_decision; vpc_controller ->
    /vpc/output -> resolution_supervisor -> /setpoint/active -> mavlink_bridge (callbacks recorded)."""

    def __init__(self, h: Harness) -> None:
        self.events: list[tuple[str, float]] = []
        self.depth = 0
        self.max_depth = 0
        self.raise_in: str | None = None
        self.fi = h.add(Node("feature_ingest", context=h.context))
        self.vpc = h.add(Node("vpc_controller", context=h.context))
        self.ad = h.add(Node("avoidance_decision", context=h.context))
        self.sup = h.add(Node("resolution_supervisor", context=h.context))
        self.bridge = h.add(Node("mavlink_bridge", context=h.context))
        self.features_pub = self.fi.create_publisher(JointState, topics.FEATURES.name, 10)
        self.vpc_pub = self.vpc.create_publisher(JointState, topics.VPC_OUTPUT.name, 10)
        self.setpoint_pub = self.sup.create_publisher(JointState, topics.SETPOINT.name, 10)
        self.vpc_features = self.vpc.create_subscription(
            JointState, topics.FEATURES.name, self._record("vpc_features"), 10)
        self.ad.create_subscription(JointState, topics.FEATURES.name, self._record("ad_features"), 10)
        self.sup.create_subscription(JointState, topics.VPC_OUTPUT.name, self._on_vpc_output, 10)
        self.bridge.create_subscription(JointState, topics.SETPOINT.name, self._on_setpoint, 10)
        self.attitude_pub = self.bridge.create_publisher(Imu, topics.ATTITUDE.name, 10)
        self.sup.create_subscription(Imu, topics.ATTITUDE.name, self._on_attitude, 10)
        self.bridge_echoes = False
        self.nodes = [self.fi, self.vpc, self.ad, self.sup, self.bridge]

    def _record(self, what: str) -> Callable[[JointState], None]:
        def cb(m: JointState) -> None:
            if self.raise_in == what:
                raise RuntimeError(f"{what} failed")
            self.events.append((what, _stamp(m)))
        return cb

    def _on_setpoint(self, m: JointState) -> None:
        self._record("bridge_setpoint")(m)
        if self.bridge_echoes:
            a = Imu()
            a.header.stamp = m.header.stamp
            self.attitude_pub.publish(a)

    def _on_attitude(self, m: Imu) -> None:
        self.depth += 1
        self.max_depth = max(self.max_depth, self.depth)
        self.events.append(("sup_attitude", _stamp(m)))
        self.depth -= 1

    def _on_vpc_output(self, m: JointState) -> None:
        self.depth += 1
        self.max_depth = max(self.max_depth, self.depth)
        self.events.append(("sup_vpc_output", _stamp(m)))
        self.setpoint_pub.publish(_msg(_stamp(m), "vpc"))  # nested: delivered after this callback returns
        self.events.append(("sup_published", _stamp(m)))
        self.depth -= 1


@pytest.fixture
def graph() -> Iterator[tuple[Harness, _Graph, intra_process.IntraProcess]]:
    with Harness() as h:
        g = _Graph(h)
        bus = intra_process.connect(g.nodes)
        assert bus is not None
        yield h, g, bus


def test_topics_a_member_publishes_move_in_process_and_their_dds_subscriptions_go(graph: Any) -> None:
    _h, g, bus = graph
    assert sorted(bus.topics) == ["/avoidance/features", "/setpoint/active", "/vehicle/attitude", "/vpc/output"]
    remaining = {s.topic_name for n in g.nodes for s in n.subscriptions}
    assert not remaining & set(bus.topics), remaining


def test_a_publish_on_the_executor_thread_is_delivered_before_it_returns_nested_ones_after(graph: Any) -> None:
    _h, g, _bus = graph
    g.vpc_pub.publish(_msg(1.0))
    # Without any spinning: the supervisor's callback ran, and the setpoint it published reached the
    # bridge within it, before the supervisor went on.
    assert g.events == [("sup_vpc_output", 1.0), ("bridge_setpoint", 1.0), ("sup_published", 1.0)]
    g.features_pub.publish(_msg(2.0))
    assert g.events[-2:] == [("vpc_features", 2.0), ("ad_features", 2.0)]


def test_a_message_back_to_a_node_up_the_stack_waits_for_the_executor(graph: Any) -> None:
    h, g, _bus = graph
    g.bridge_echoes = True  # its setpoint callback publishes an attitude, which the supervisor takes
    g.vpc_pub.publish(_msg(1.5))
    assert ("sup_attitude", 1.5) not in g.events  # the supervisor was still in its callback: no re-entry
    assert g.max_depth == 1
    assert h.spin_until(lambda: ("sup_attitude", 1.5) in g.events)
    assert g.events.index(("sup_attitude", 1.5)) > g.events.index(("sup_published", 1.5))


def test_a_publish_on_another_thread_waits_for_the_executor_or_a_tick_taking_its_inputs(graph: Any) -> None:
    h, g, _bus = graph
    t = threading.Thread(target=lambda: g.features_pub.publish(_msg(3.0)))
    t.start()
    t.join()
    assert g.events == []  # never on the publishing thread
    assert take_pending([g.vpc_features]) == 0  # moved in-process: what is queued is delivered now
    assert g.events == [("vpc_features", 3.0), ("ad_features", 3.0)]
    t = threading.Thread(target=lambda: g.features_pub.publish(_msg(4.0)))
    t.start()
    t.join()
    assert h.spin_until(lambda: ("vpc_features", 4.0) in g.events)  # the guard condition woke the executor


def test_dds_still_carries_the_messages_out_and_an_outside_publisher_is_not_heard_inside(graph: Any) -> None:
    h, g, _bus = graph
    other = rclpy.Context()
    rclpy.init(context=other, signal_handler_options=SignalHandlerOptions.NO)
    try:
        outside = Node("outside_tool", context=other)
        seen: list[float] = []
        outside.create_subscription(JointState, topics.SETPOINT.name, lambda m: seen.append(_stamp(m)), 10)
        rogue = outside.create_publisher(JointState, topics.SETPOINT.name, 10)
        ex = rclpy.executors.SingleThreadedExecutor(context=other)
        ex.add_node(outside)
        assert h.spin_until(lambda: g.setpoint_pub.get_subscription_count() > 0, 5.0)
        g.vpc_pub.publish(_msg(5.0))
        for _ in range(200):  # at most 4 s
            ex.spin_once(timeout_sec=0.02)
            if seen:
                break
        assert seen == [5.0]  # a tool outside the container still sees the setpoint on DDS
        rogue.publish(_msg(6.0, "vpc"))
        h.spin_for(0.3)
        assert ("bridge_setpoint", 6.0) not in g.events  # only the member's own publisher reaches the bridge
        ex.shutdown()
        outside.destroy_node()
    finally:
        rclpy.shutdown(context=other)


def test_a_raising_delivered_callback_fails_the_executor_not_the_publisher(graph: Any) -> None:
    h, g, _bus = graph
    g.raise_in = "bridge_setpoint"
    g.vpc_pub.publish(_msg(7.0))  # the publisher's callback carries on
    assert ("sup_published", 7.0) in g.events
    with pytest.raises(RuntimeError, match="bridge_setpoint failed"):
        for _ in range(50):
            h.executor.spin_once(timeout_sec=0.02)


def test_one_clock_subscription_sets_every_nodes_sim_clock() -> None:
    with Harness() as h:
        sim = [Parameter("use_sim_time", value=True)]
        nodes = [h.add(Node(n, context=h.context, parameter_overrides=sim)) for n in ("vpc_controller",
                                                                                      "resolution_supervisor",
                                                                                      "mavlink_bridge")]

        def clock_subs() -> int:
            return sum(s.topic_name == topics.CLOCK.name for n in nodes for s in n.subscriptions)

        assert clock_subs() == 3
        assert intra_process.share_clock(nodes) is not None
        assert clock_subs() == 1
        pub = h.probe.create_publisher(Clock, topics.CLOCK.name, topics.qos_for(topics.CLOCK))
        assert h.spin_until(lambda: pub.get_subscription_count() > 0)
        pub.publish(Clock(clock=time_msg(42.5)))
        assert h.spin_until(lambda: all(n.get_clock().now().nanoseconds == 42_500_000_000 for n in nodes))


def test_a_member_simulators_clock_sets_the_members_clocks_as_it_publishes() -> None:
    with Harness() as h:
        sim = [Parameter("use_sim_time", value=True)]
        nodes = [h.add(Node(n, context=h.context, parameter_overrides=sim)) for n in ("resolution_supervisor",
                                                                                      "vpc_controller")]
        simulator = h.add(Node("quadrotor_sim", context=h.context))
        clock_pub = simulator.create_publisher(Clock, topics.CLOCK.name, topics.qos_for(topics.CLOCK))
        outside: list[float] = []
        h.probe.create_subscription(Clock, topics.CLOCK.name,
                                    lambda m: outside.append(m.clock.sec + 1e-9 * m.clock.nanosec), 10)
        source = intra_process.share_clock([*nodes, simulator])
        assert source is not None and intra_process.drive_clock([*nodes, simulator], source)
        assert not any(s.topic_name == topics.CLOCK.name for n in nodes for s in n.subscriptions)
        assert h.spin_until(lambda: clock_pub.get_subscription_count() > 0)
        t = threading.Thread(target=lambda: clock_pub.publish(Clock(clock=time_msg(7.25))))
        t.start()
        t.join()
        # Set on the publishing thread itself, before any spin; DDS still carries it to the probe.
        assert all(n.get_clock().now().nanoseconds == 7_250_000_000 for n in nodes)
        assert h.spin_until(lambda: outside == [7.25])


def test_a_callback_that_drains_during_a_drain_takes_the_rest_in_order(graph: Any) -> None:
    _h, g, bus = graph
    drained_inside: list[int] = []
    for t in (1.0, 2.0, 3.0):
        th = threading.Thread(target=lambda t=t: g.features_pub.publish(_msg(t)))
        th.start()
        th.join()
    # The first delivery drains again (as a tick's take_pending does): nothing overtakes, each once.
    first = True

    def draining_record(m: JointState) -> None:
        nonlocal first
        g.events.append(("vpc_features", _stamp(m)))
        if first:
            first = False
            drained_inside.append(len(g.events))
            bus.drain()

    topic = bus.topics["/" + topics.FEATURES.name]
    topic.subscribers[0] = (g.vpc, draining_record)
    bus.drain()
    vpc = [t for what, t in g.events if what == "vpc_features"]
    ad = [t for what, t in g.events if what == "ad_features"]
    assert vpc == [1.0, 2.0, 3.0] and ad == [1.0, 2.0, 3.0]
    assert drained_inside == [1]


def test_the_containers_executor_serves_nodes_in_the_order_they_were_added() -> None:
    from spiral_avoid.nodes.container import OrderedExecutor

    with Harness() as h:
        ex = OrderedExecutor(context=h.context)
        served: list[int] = []
        nodes = [Node(f"ordered_{i}", context=h.context) for i in range(8)]
        guards = [n.create_guard_condition(lambda i=i: served.append(i)) for i, n in enumerate(nodes)]
        try:
            for n in reversed(nodes):
                ex.add_node(n)
            assert ex.get_nodes() == list(reversed(nodes))
            for g in guards:
                g.trigger()
            for _ in range(8):
                ex.spin_once(timeout_sec=1.0)
            assert served == list(reversed(range(8)))  # rclpy's set would serve them by address
            ex.remove_node(nodes[3])
            assert nodes[3] not in ex.get_nodes() and len(ex.get_nodes()) == 7
        finally:
            ex.shutdown()
            for n in nodes:
                n.destroy_node()


def _publish_on_a_thread(publish: Callable[[Any], None], msg: Any) -> BaseException | None:
    """Publish ``msg`` on a thread of its own (as the simulator's loop does); what it raised, if anything."""
    raised: list[BaseException] = []

    def run() -> None:
        try:
            publish(msg)
        except BaseException as exc:  # the test looks at it
            raised.append(exc)

    th = threading.Thread(target=run)
    th.start()
    th.join()
    return raised[0] if raised else None


def test_a_full_queue_drops_its_oldest_as_a_keep_last_reader_would(graph: Any) -> None:
    _h, g, bus = graph
    topic = bus.topics["/" + topics.FEATURES.name]
    assert topic.depth == 10  # the subscriptions' keep-last depth
    for t in range(1, 16):
        assert _publish_on_a_thread(g.features_pub.publish, _msg(float(t))) is None
    bus.drain()
    assert [t for what, t in g.events if what == "vpc_features"] == [float(t) for t in range(6, 16)]
    assert topic.dropped == 5


def test_a_drain_delivers_what_was_queued_when_it_began_the_rest_after(graph: Any) -> None:
    h, g, bus = graph

    def record_and_publish_more(m: JointState) -> None:  # another thread keeps publishing meanwhile
        g.events.append(("vpc_features", _stamp(m)))
        if _stamp(m) < 3.0:
            _publish_on_a_thread(g.features_pub.publish, _msg(_stamp(m) + 1.0))

    topic = bus.topics["/" + topics.FEATURES.name]
    topic.subscribers[0] = (g.vpc, record_and_publish_more)
    _publish_on_a_thread(g.features_pub.publish, _msg(1.0))
    bus.drain()
    assert [t for what, t in g.events if what == "vpc_features"] == [1.0]  # 2.0 came during the drain
    assert h.spin_until(lambda: ("vpc_features", 3.0) in g.events)  # the guard condition brings the rest
    assert [t for what, t in g.events if what == "vpc_features"] == [1.0, 2.0, 3.0]


def test_once_closed_publishes_go_on_dds_only_and_a_gone_guard_node_never_raises(graph: Any) -> None:
    h, g, bus = graph
    g.fi.destroy_node()  # the node that holds the bus's guard condition, as a stopping container destroys it
    h.nodes.remove(g.fi)
    assert _publish_on_a_thread(g.setpoint_pub.publish, _msg(1.0)) is None  # queued; the wake-up is skipped
    bus.close()
    assert _publish_on_a_thread(g.setpoint_pub.publish, _msg(2.0)) is None
    g.setpoint_pub.publish(_msg(3.0))  # on the executor's thread too
    bus.drain()
    assert [t for what, t in g.events if what == "bridge_setpoint"] == []


def test_latched_topics_stay_on_dds_so_a_message_published_before_the_wiring_still_arrives() -> None:
    from std_msgs.msg import String

    with Harness() as h:
        sup = h.add(Node("resolution_supervisor", context=h.context))
        bridge = h.add(Node("mavlink_bridge", context=h.context))
        mode_pub = sup.create_publisher(String, topics.MODE.name, topics.qos_for(topics.MODE))
        mode_pub.publish(String(data="regular"))  # as the supervisor does while it is being built
        got: list[str] = []
        bridge.create_subscription(String, topics.MODE.name, lambda m: got.append(m.data),
                                   topics.subscription_qos(topics.MODE))
        setpoints = sup.create_publisher(JointState, topics.SETPOINT.name, 10)
        bridge.create_subscription(JointState, topics.SETPOINT.name, lambda m: None, 10)
        bus = intra_process.connect([sup, bridge])
        assert bus is not None and sorted(bus.topics) == ["/setpoint/active"]
        assert setpoints.get_subscription_count() == 0  # that one did move in-process
        assert h.spin_until(lambda: got == ["regular"])
