"""Inputs before control (``spiral_avoid.nodes.input_history``): the sample of a tick's own instant, and
the messages already queued taken before a tick computes, also in a real VPC node that fell behind."""

from __future__ import annotations

import math
import threading
import time

import pytest
from node_harness import Harness, sim_time_overrides, stamp_s
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from spiral_avoid.core.history import SNAP_S, StampedHistory
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.input_history import take_pending
from spiral_avoid.nodes.vpc_controller import VPCControllerNode

# --- StampedHistory ---------------------------------------------------------------------------------

STAMPS = (1.0, 1.025, 1.05)


@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (1.05, 1.05),  # the tick's own sample
        (1.05 - SNAP_S / 2, 1.05),  # float stamps within SNAP_S of the tick count as its own
        (1.04, 1.025),  # between samples: the one before
        (1.025, 1.025),  # newer samples have arrived: not used
        (2.0, 1.05),  # after the newest: the newest
        (0.5, 1.0),  # before every sample: the oldest (the caller's age check decides)
    ],
)
def test_at_is_the_newest_sample_stamped_at_or_before_t(t: float, expected: float) -> None:
    h: StampedHistory[float] = StampedHistory()
    for s in (1.05, 1.0, 1.025):  # arrival order does not matter
        h.add(s, s)
    assert h.at(t) == expected


def test_empty_history_has_no_sample() -> None:
    h: StampedHistory[str] = StampedHistory()
    assert h.at(1.0) is None and h.latest() is None and len(h) == 0


def test_a_sample_with_a_held_stamp_replaces_it_and_depth_drops_the_first_arrival() -> None:
    h: StampedHistory[str] = StampedHistory(depth=3)
    for s in STAMPS:
        h.add(s, f"first {s}")
    h.add(1.025, "second")  # replaces, and now arrived last
    assert len(h) == 3 and h.at(1.03) == "second"
    h.add(1.075, "newest")
    assert len(h) == 3
    assert h.at(0.0) == "second"  # 1.0 (the first to arrive) went: the earliest stamp kept is 1.025
    assert h.latest() == "newest"


def test_after_the_clock_jumps_back_new_samples_are_used_and_the_old_ones_leave() -> None:
    """A restarted sim (or a second replay into the same nodes) starts its stamps at 0 again."""
    h: StampedHistory[float] = StampedHistory(depth=4)
    for i in range(4):
        h.add(100.0 + i, 100.0 + i)
    h.add(0.0, 0.0)
    assert h.at(0.0) == 0.0
    for i in range(1, 4):
        h.add(0.025 * i, 0.025 * i)
    assert h.latest() == pytest.approx(0.075) and h.at(100.0) == pytest.approx(0.075)


def test_a_stray_future_stamp_is_never_taken_for_the_present_and_leaves() -> None:
    h: StampedHistory[float] = StampedHistory(depth=3)
    h.add(1e9, 1e9)  # e.g. a wall-clock stamp among sim-time ones
    for t in (1.0, 1.025):
        h.add(t, t)
    assert h.at(1.03) == 1.025
    h.add(1.05, 1.05)  # the stray one arrived first: it goes
    assert h.latest() == 1.05


def test_depth_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="depth"):
        StampedHistory(depth=0)


def test_concurrent_adds_keep_the_order_of_stamps() -> None:
    h: StampedHistory[int] = StampedHistory(depth=1000)

    def add(offset: int) -> None:
        for i in range(offset, 1000, 4):
            h.add(i * 0.01, i)

    threads = [threading.Thread(target=add, args=(o,)) for o in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(h) == 1000
    assert [h.at(i * 0.01) for i in range(1000)] == list(range(1000))


# --- take_pending -------------------------------------------------------------------------------------


def _queue_messages(h: Harness, node: Node, values: list[float]) -> tuple[list[float], object]:
    """A subscription of ``node`` (which no executor spins) with ``values`` published to it."""
    got: list[float] = []
    sub = node.create_subscription(Float64, "/input_history_test", lambda m: got.append(m.data), 10)
    pub = h.probe.create_publisher(Float64, "/input_history_test", 10)
    deadline = time.monotonic() + 5.0
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        h.spin_for(0.01)
    for v in values:
        pub.publish(Float64(data=v))
    return got, sub


def test_take_pending_runs_every_queued_message_in_order_and_then_nothing() -> None:
    with Harness() as h:
        node = Node("input_history_test", context=h.context)  # not added to the executor: nothing takes for it
        try:
            got, sub = _queue_messages(h, node, [1.0, 2.0, 3.0, 4.0])
            deadline = time.monotonic() + 5.0
            while len(got) < 4 and time.monotonic() < deadline:  # DDS delivers asynchronously
                take_pending([sub])
                time.sleep(0.005)
            assert got == [1.0, 2.0, 3.0, 4.0]
            assert take_pending([sub]) == 0
        finally:
            node.destroy_node()


def test_take_pending_takes_at_most_limit_per_subscription() -> None:
    with Harness() as h:
        node = Node("input_history_test", context=h.context)
        try:
            got, sub = _queue_messages(h, node, [float(i) for i in range(6)])
            time.sleep(0.2)  # let all six reach the reader's queue
            assert take_pending([sub], limit=2) == 2
            assert got == [0.0, 1.0]
            node.destroy_subscription(sub)
            assert take_pending([sub]) == 0  # a destroyed subscription is skipped
        finally:
            node.destroy_node()


# --- a VPC node that fell behind ----------------------------------------------------------------------

T_S = 0.025
SIGMA_REF, GAMMA_REF = math.pi / 2 - math.radians(35.0), 2.0


def test_a_vpc_tick_uses_the_heading_of_its_own_instant_when_newer_inputs_are_queued() -> None:
    """The bridge has sent attitude of later instants (and a stalled VPC has them all queued) when the
    tick of t_k runs: psi_0 of the output is the heading stamped t_k, not the newest."""
    with Harness() as h:
        node = h.add(VPCControllerNode(context=h.context, parameter_overrides=sim_time_overrides()))
        outputs: list[JointState] = h.collect(topics.VPC_OUTPUT, JointState)
        t0 = 40.0
        h.set_time(t0 - 0.5, wait_for=[node])  # inputs stamped ahead of it: no output yet
        h.publish_reference(t0 - 0.2, SIGMA_REF, GAMMA_REF, 0.2)
        h.publish_features(t0 - 0.1, math.pi / 2, 1.5, 0.0, 0.01, ready=True)
        for i in range(4):  # headings of t0, t0 + T_S, ...: 0.2, 0.3, 0.4, 0.5 rad
            h.publish_attitude(t0 + i * T_S, yaw=0.2 + 0.1 * i, yaw_rate=0.0)
            h.publish_velocity(t0 + i * T_S, z_dot=0.0)
        assert h.spin_until(lambda: node.reference is not None and len(node.attitude_history) == 4
                            and len(node.velocity_history) == 4 and node.feature_history.latest() is not None)
        h.set_time(t0, wait_for=[node])
        assert h.spin_until(lambda: len(outputs) >= 1)
        assert len(outputs) == 1
        out = outputs[0]
        assert stamp_s(out.header.stamp) == pytest.approx(t0, abs=1e-9)
        assert out.position[3] == pytest.approx(0.2, abs=1e-12)  # psi_0: the heading of t0


def test_a_vpc_tick_takes_the_inputs_still_queued_when_it_runs() -> None:
    """Timers run before subscriptions in one executor wait: a tick whose instant's attitude is still in the
    node's reader queue takes it first (psi_0 is the heading of t_k, not of t_k - T_s)."""
    with Harness() as h:
        node = h.add(VPCControllerNode(context=h.context, parameter_overrides=sim_time_overrides()))
        outputs: list[JointState] = h.collect(topics.VPC_OUTPUT, JointState)
        t0 = 60.0
        h.set_time(t0 - T_S, wait_for=[node])
        h.publish_reference(t0 - 0.2, SIGMA_REF, GAMMA_REF, 0.2)
        h.publish_features(t0 - 0.1, math.pi / 2, 1.5, 0.0, 0.01, ready=True)
        h.publish_attitude(t0 - T_S, yaw=0.1, yaw_rate=0.0)
        h.publish_velocity(t0 - T_S, z_dot=0.0)
        assert h.spin_until(lambda: len(node.attitude_history) == 1 and node.reference is not None
                            and node.feature_history.latest() is not None and len(node.velocity_history) == 1)
        h.set_time(t0, wait_for=[node])
        h.spin_for(0.05)
        n = len(outputs)
        h.publish_attitude(t0, yaw=0.2, yaw_rate=0.0)
        h.publish_velocity(t0, z_dot=0.0)
        time.sleep(0.1)  # in the node's reader queues, not yet taken (nothing spins)
        node.on_tick()  # the timer's callback runs before the subscriptions'
        assert h.spin_until(lambda: len(outputs) > n)
        out = outputs[-1]
        assert stamp_s(out.header.stamp) == pytest.approx(t0, abs=1e-9)
        assert out.position[3] == pytest.approx(0.2, abs=1e-12)
