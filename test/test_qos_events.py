"""QoS event handlers come off the executor's wait set, and what they warned about is still reported.

Real DDS in a private context (node_harness): a node's publishers and subscriptions lose their
rclpy default event handlers and still carry messages; a publisher the middleware will not connect
to an input (incompatible QoS, or another type) shows up on the node's ``/diagnostics``.
"""

from __future__ import annotations

from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_harness import Harness, node_status, sim_time_overrides, status_value
from rclpy.event_handler import EventHandler
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from spiral_avoid.nodes import topics
from spiral_avoid.nodes.naming import node_status_name
from spiral_avoid.nodes.qos_events import IncompatiblePublishers, Input, drop_qos_event_handlers, incompatibility
from spiral_avoid.nodes.vpc_controller import VPCControllerNode


def _event_handlers(node: Node) -> list[Any]:
    return [w for w in node.waitables if isinstance(w, EventHandler)]


def test_dropping_the_handlers_empties_the_wait_set_of_them_and_messages_still_flow() -> None:
    with Harness() as h:
        node = h.add(Node("qos_events_subject", context=h.context))
        got: list[float] = []
        pub = node.create_publisher(Float64, "qos_events_x", 10)
        sub = node.create_subscription(Float64, "qos_events_x", lambda m: got.append(m.data), 10)
        before = len(_event_handlers(node))
        assert before >= 4  # rclpy's defaults: incompatible QoS and type on each, plus the node's own
        assert drop_qos_event_handlers(node) == before
        assert _event_handlers(node) == []
        assert drop_qos_event_handlers(node) == 0  # idempotent
        assert h.spin_until(lambda: pub.get_subscription_count() > 0)
        pub.publish(Float64(data=1.5))
        assert h.spin_until(lambda: got == [1.5])
        # Destroying them afterwards does not trip over the handlers that are gone.
        assert node.destroy_subscription(sub)
        assert node.destroy_publisher(pub)


def _reference_qos_volatile() -> QoSProfile:
    return QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def test_incompatibility_rules() -> None:
    latched = topics.subscription_qos(topics.REFERENCE)
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert incompatibility(topics.qos_for(topics.REFERENCE), latched, "a/msg/T", "a/msg/T") is None
    why = incompatibility(_reference_qos_volatile(), latched, "a/msg/T", "a/msg/T")
    assert why is not None and "QoS" in why
    why = incompatibility(topics.qos_for(topics.REFERENCE), latched, "std_msgs/msg/String", "a/msg/T")
    assert why is not None and "std_msgs/msg/String" in why


def test_a_publisher_that_cannot_reach_an_input_is_on_diagnostics() -> None:
    with Harness() as h:
        vpc = VPCControllerNode(context=h.context,
                                parameter_overrides=sim_time_overrides(diagnostics_period_s=0.1))
        h.add(vpc)
        drop_qos_event_handlers(vpc)
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        name = node_status_name(vpc)

        def value(key: str) -> str:
            return status_value(node_status(diags, name), key, "0")

        # A compatible publisher of the contract's type and QoS: heard, nothing reported.
        good = h.probe.create_publisher(JointState, topics.REFERENCE.name, topics.qos_for(topics.REFERENCE))
        assert h.spin_until(lambda: good.get_subscription_count() > 0)
        h.spin_until(lambda: len(diags) >= 3, 3.0)
        assert value("incompatible_publishers_reference") == "0"
        # A volatile publisher of the latched reference (not matched), and one of another type.
        h.probe.create_publisher(JointState, topics.REFERENCE.name, _reference_qos_volatile())
        other = rclpy.Context()  # a participant of its own: DDS refuses two types on one topic in one
        rclpy.init(context=other, signal_handler_options=SignalHandlerOptions.NO)
        try:
            foreign = Node("qos_events_foreign", context=other)
            foreign.create_publisher(String, topics.ATTITUDE.name, 10)
            assert h.spin_until(lambda: value("incompatible_publishers_reference") == "1"
                                and value("incompatible_publishers_attitude") == "1", 5.0)
            st = node_status(diags, name)
            assert st is not None and st.level == DiagnosticStatus.WARN
            assert "not heard" in st.message
            foreign.destroy_node()
        finally:
            rclpy.shutdown(context=other)


def test_a_heartbeat_publisher_the_supervisor_cannot_hear_is_on_its_diagnostics() -> None:
    """The supervisor watches the avoidance nodes' heartbeats on /diagnostics (reliable): a best-effort
    reporter would look like a lost node, so it is named."""
    from spiral_avoid.nodes.resolution_supervisor import ResolutionSupervisorNode

    with Harness() as h:
        sup = ResolutionSupervisorNode(context=h.context,
                                       parameter_overrides=sim_time_overrides(diagnostics_period_s=0.1))
        h.add(sup)
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        name = node_status_name(sup)

        def value() -> str:
            return status_value(node_status(diags, name), "incompatible_publishers_diagnostics", "0")

        h.spin_until(lambda: len(diags) >= 3, 3.0)
        assert value() == "0"  # the probe's and the node's own reporters are heard
        h.probe.create_publisher(DiagnosticArray, topics.DIAGNOSTICS.name,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        assert h.spin_until(lambda: value() == "1", 5.0)


def test_each_incompatible_publisher_is_warned_once_and_forgotten_when_it_leaves() -> None:
    """Memory follows the publishers present: a domain whose publishers come and go cannot grow it."""
    with Harness() as h:
        node = h.add(Node("qos_events_watcher", context=h.context))
        sub = node.create_subscription(JointState, "qos_events_ref", lambda _m: None,
                                       topics.subscription_qos(topics.REFERENCE))
        warnings: list[str] = []
        watch = IncompatiblePublishers(node, [Input("reference", sub, "sensor_msgs/msg/JointState")], warnings.append)
        for round_ in range(3):  # a volatile publisher of a latched input appears, stays, leaves
            pub = h.probe.create_publisher(JointState, "qos_events_ref", _reference_qos_volatile())
            assert h.spin_until(lambda: watch.check()["reference"] == 1, 5.0), round_
            assert watch.check()["reference"] == 1  # still there: no second warning
            assert len(warnings) == round_ + 1 and "not heard" in warnings[-1]
            h.probe.destroy_publisher(pub)
            assert h.spin_until(lambda: watch.check()["reference"] == 0, 5.0), round_
            # forgotten (the only check that catches a set that grows: each round's publisher has a new
            # gid, so the warning count alone would pass either way)
            assert watch._warned == set()
