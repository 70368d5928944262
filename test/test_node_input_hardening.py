"""Input hardening of the avoidance nodes: the contract's ``frame_id`` on every input, and per-input rate
limits that keep a flood from starving the 40 Hz loop (:class:`spiral_avoid.nodes.input_gate.InputGate`)."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped, Vector3Stamped
from node_harness import ROOT, Harness, counter, node_status, sim_time_overrides, stamp_s
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.geometry import quaternion_from_euler
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.avoidance_decision import AvoidanceDecisionNode
from spiral_avoid.nodes.feature_ingest import FeatureIngestNode
from spiral_avoid.nodes.input_gate import TokenBucket
from spiral_avoid.nodes.stamps import time_msg
from spiral_avoid.nodes.vpc_controller import VPCControllerNode

SIGMA_REF, GAMMA_REF = math.pi / 2 - math.radians(35.0), 2.0


def imu(t: float, *, frame: str = topics.BODY_FRAME, yaw: float = 0.0) -> Imu:
    msg = Imu()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = quaternion_from_euler(0.0, 0.0, yaw)
    return msg


def bearing(t: float, *, frame: str = topics.CAMERA_FRAME) -> Vector3Stamped:
    msg = Vector3Stamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame
    msg.vector.x, msg.vector.z = 1.0, 0.1
    return msg


def velocity(t: float, *, frame: str = topics.WORLD_FRAME) -> TwistStamped:
    msg = TwistStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame
    msg.twist.linear.x = 0.1
    return msg


# --- the contract and the bucket ---------------------------------------------------------------------


def test_every_input_of_the_avoidance_nodes_has_a_frame_and_a_rate_limit() -> None:
    inputs = (topics.CAMERA_BEARING, topics.CAMERA_ANGULAR_SIZE, topics.ATTITUDE, topics.VELOCITY,
              topics.FEATURES, topics.REFERENCE, topics.VPC_OUTPUT, topics.SETPOINT)
    for topic in inputs:
        assert topic.frame_ids, topic.name
        # at least twice the nominal rate (on-change topics: a few per second), and a burst that covers it
        nominal = 1.0 / topic.period_s if topic.period_s > 0.0 else 1.0
        assert topic.rate_limit_hz >= 2.0 * nominal, topic.name
        assert topic.rate_burst >= 5, topic.name
    assert topics.ATTITUDE.frame_ids == ("base_link_frd",) and topics.CAMERA_BEARING.frame_ids == ("camera_frd",)
    assert topics.VELOCITY.frame_ids == ("odom_ned",) and topics.VELOCITY.ros_frames == ("odom", "map")
    assert topics.frame_kind(topics.ATTITUDE, "base_link") == "ros"  # REP-103 FLU: converted, not refused
    assert topics.frame_kind(topics.CAMERA_BEARING, "cam0_optical_frame") == "ros"
    assert topics.frame_kind(topics.CAMERA_BEARING, "_optical") is None
    assert topics.frame_kind(topics.VELOCITY, "ned") is None  # the pre-REP-105 name: refused live
    assert topics.frame_ok(topics.VPC_OUTPUT, "fallback") and not topics.frame_ok(topics.VPC_OUTPUT, "vpc")
    assert topics.frame_ok(topics.CLOCK, "anything")  # no header, nothing to check


def test_token_bucket_limits_by_the_faster_of_node_and_wall_clock() -> None:
    b = TokenBucket(100.0, 5)
    assert [b.take(0.0, 0.0) for _ in range(6)] == [True] * 5 + [False]  # the burst, then empty
    assert b.wait_s() == pytest.approx(0.025)  # a paused input waits for half the burst
    assert b.take(0.0, 0.01)  # frozen sim clock: the wall clock refills
    assert not b.take(0.0, 0.01)
    assert [b.take(0.05, 0.011) for _ in range(6)] == [True] * 5 + [False]  # sim 50x faster than real time
    assert not b.take(-100.0, 0.0111)  # node clock jumped back: no refill from it
    assert b.take(-100.0, 0.03)  # ... the wall clock still refills
    with pytest.raises(ValueError):
        TokenBucket(0.0, 5)


# --- frame_id ------------------------------------------------------------------------------------------


@pytest.fixture
def harness() -> Iterator[Harness]:
    with Harness() as h:
        yield h


def test_feature_ingest_rejects_bearings_and_attitude_in_the_wrong_frame(harness: Harness) -> None:
    h = harness
    node = h.add(FeatureIngestNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, FeatureIngestNode)
    feats = h.collect(topics.FEATURES, JointState)
    att_pub, bearing_pub = h.publisher(topics.ATTITUDE, Imu), h.publisher(topics.CAMERA_BEARING, Vector3Stamped)
    h.set_time(10.0, wait_for=[node])
    att_pub.publish(imu(10.0, frame="odom_ned"))  # an attitude in the world frame: not the contract's
    assert h.spin_until(lambda: node.health.counters.get("rejected_attitude_frame") == 1)
    assert node.attitudes.latest() is None  # never stored
    att_pub.publish(imu(10.0))
    assert h.spin_until(lambda: node.attitudes.latest() is not None)
    bearing_pub.publish(bearing(10.0, frame="base_link_frd"))  # a body-frame vector on the camera topic
    assert h.spin_until(lambda: node.health.counters.get("rejected_bearing_frame") == 1)
    h.spin_for(0.1)
    assert feats == [] and node.filter.restarts == 0 and "features_published" not in node.health.counters
    bearing_pub.publish(bearing(10.0))
    assert h.spin_until(lambda: len(feats) == 1)
    assert stamp_s(feats[0].header.stamp) == pytest.approx(10.0)


def test_avoidance_decision_rejects_features_in_the_wrong_frame(harness: Harness) -> None:
    h = harness
    node = h.add(AvoidanceDecisionNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, AvoidanceDecisionNode)
    refs = h.collect(topics.REFERENCE, JointState)
    h.set_time(30.0, wait_for=[node])
    h.publish_attitude(30.0, yaw=0.3)
    assert h.spin_until(lambda: node.health.counters.get("attitudes_received") == 1)
    feats = h.publisher(topics.FEATURES, JointState)
    msg = JointState()
    msg.header.stamp, msg.header.frame_id = time_msg(30.0), "camera"  # camera-frame features: not de-rotated
    msg.name, msg.position, msg.velocity = ["sigma", "gamma"], [math.pi / 2 + 0.1, 0.05], [0.0, -0.05]
    msg.effort = [1.0, 12.0, 0.0, -0.05, 0.03]
    feats.publish(msg)
    assert h.spin_until(lambda: node.health.counters.get("rejected_features_frame") == 1)
    h.spin_for(0.1)
    assert node.decision is None and refs == []
    msg.header.frame_id = ""
    feats.publish(msg)
    assert h.spin_until(lambda: len(refs) == 1)


def test_vpc_controller_uses_no_state_in_the_wrong_frame(harness: Harness) -> None:
    h = harness
    node = h.add(VPCControllerNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, VPCControllerNode)
    outputs = h.collect(topics.VPC_OUTPUT, JointState)
    ref = h.publisher(topics.REFERENCE, JointState)
    msg = JointState()
    msg.header.stamp, msg.header.frame_id = time_msg(5.0), "camera"
    msg.name, msg.position = list(topics.REFERENCE_NAMES), [SIGMA_REF, GAMMA_REF, 0.2]
    ref.publish(msg)  # a reference in a frame it cannot have: ignored
    assert h.spin_until(lambda: node.health.counters.get("rejected_reference_frame") == 1)
    assert node.reference is None
    h.publish_reference(5.0, SIGMA_REF, GAMMA_REF, 0.2)
    assert h.spin_until(lambda: node.reference is not None)
    att_pub, vel_pub = h.publisher(topics.ATTITUDE, Imu), h.publisher(topics.VELOCITY, TwistStamped)

    def run(t0: float, steps: int, att_frame: str, vel_frame: str) -> float:
        t = t0
        for k in range(steps):
            t = t0 + 0.025 * k
            att_pub.publish(imu(t, frame=att_frame, yaw=0.2))
            vel_pub.publish(velocity(t, frame=vel_frame))
            if k % 4 == 0:
                h.publish_features(t, math.pi / 2 + 0.05, 1.5, 0.0, 0.01)
            h.set_time(t, wait_for=[node])
            h.spin_until(lambda: (node.timer.time_until_next_call() or 0) > 0, timeout_s=2.0)
        return t

    t = run(5.0, 20, "map", "odom_ned")  # attitude in the wrong frame
    h.spin_for(0.05)
    assert outputs == []
    assert node.health.counters.get("rejected_attitude_frame", 0) >= 15
    assert node.health.counters.get("dropped_stale_attitude", 0) >= 10
    last_ned = t  # the last velocity in the contract's frame
    t = run(t + 0.025, 20, "base_link_frd", "base_link_frd")  # then velocity in the body frame: not NED
    h.spin_for(0.05)
    assert node.health.counters.get("rejected_velocity_frame", 0) >= 15
    assert all(stamp_s(m.header.stamp) <= last_ned + node.state_max_age_s + 1e-6 for m in outputs)
    assert node.health.counters.get("dropped_stale_velocity", 0) >= 10
    n = len(outputs)
    run(t + 0.025, 20, "base_link_frd", "odom_ned")
    assert h.spin_until(lambda: len(outputs) >= n + 10)


# --- rate limits ---------------------------------------------------------------------------------------


def test_a_burst_is_cut_to_the_bucket_and_the_input_paused(harness: Harness) -> None:
    """Frozen sim clock, 300 attitudes published at once: the node takes at most the burst plus what the
    wall clock refills meanwhile, counts the drops, and its control timer keeps its period."""
    h = harness
    node = h.add(VPCControllerNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, VPCControllerNode)
    h.set_time(20.0, wait_for=[node])
    pub = h.publisher(topics.ATTITUDE, Imu)
    t0 = time.monotonic()
    for i in range(300):  # each one taken before the next (DDS's keep-last 5 would hide most of a burst)
        pub.publish(imu(20.0 + 1e-4 * i))
        h.executor.spin_once(timeout_sec=0.001)
    h.spin_for(0.3)
    elapsed = time.monotonic() - t0
    taken = node.health.counters.get("attitudes_received", 0)
    limit = topics.ATTITUDE.rate_limit_hz
    assert 0 < taken <= topics.ATTITUDE.rate_burst + limit * elapsed + 1, (taken, elapsed)
    assert node.health.counters.get("dropped_attitude_flood", 0) >= 1
    # the pause ends: a message a little later is taken again
    h.spin_for(0.05)
    before = node.health.counters.get("attitudes_received", 0)
    pub.publish(imu(20.5))
    assert h.spin_until(lambda: node.health.counters.get("attitudes_received", 0) == before + 1)


FLOOD_HZ = 1000.0
WINDOW_S = 3.0
MAX_CPU_UNDER_FLOOD = 0.35
"""Fraction of a core the flooded ``vpc_controller`` may use (see the test)."""


def cpu_s(pid: int) -> float:
    """User + system CPU time (s) of process ``pid`` so far (Linux ``/proc``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


FLOODER = """
import sys, time
import rclpy
from rclpy.node import Node
from sensor_msgs.msg import Imu
from spiral_avoid.nodes import topics
rate, duration = float(sys.argv[1]), float(sys.argv[2])
rclpy.init()
node = Node("attitude_flooder")
pub = node.create_publisher(Imu, topics.ATTITUDE.name, topics.qos_for(topics.ATTITUDE))
deadline = time.monotonic() + 10.0
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.01)
msg = Imu()
msg.header.frame_id, msg.orientation.w = "base_link_frd", 1.0
print("started", flush=True)
sent, start = 0, time.monotonic()
while (now := time.monotonic()) < start + duration:
    due = start + sent / rate
    if now < due:
        time.sleep(min(due - now, 0.001))
        continue
    msg.header.stamp = node.get_clock().now().to_msg()
    pub.publish(msg)
    sent += 1
print(sent / (time.monotonic() - start), flush=True)
node.destroy_node()
rclpy.shutdown()
"""
"""A real publisher in a process of its own: ``/vehicle/attitude`` at ``argv[1]`` Hz for ``argv[2]`` s, valid
messages stamped now (a runaway or second bridge); prints "started", then the rate it achieved."""


@contextlib.contextmanager
def node_process(module: str) -> Iterator[subprocess.Popen[str]]:
    """A node executable as ``ros2 run`` starts it (wall clock: no sim time), in this test's ROS domain;
    stopped with SIGINT (killed after 15 s) on the way out."""
    proc = subprocess.Popen(
        [sys.executable, "-m", f"spiral_avoid.nodes.{module}", "--ros-args", "-p", "diagnostics_period_s:=0.2"],
        cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=15.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


@pytest.fixture
def vpc_process() -> Iterator[subprocess.Popen[str]]:
    """``vpc_controller`` as ``ros2 run`` starts it."""
    with node_process("vpc_controller") as proc:
        yield proc


def test_a_1khz_attitude_flood_leaves_the_40hz_output_at_rate(vpc_process: subprocess.Popen[str]) -> None:
    name = "vpc_controller"
    with Harness() as h:
        outputs: list[float] = []  # stamps (s, wall ROS time) of the outputs
        deep = topics.stream_qos(topics.VPC_OUTPUT, depth=200)  # this probe must not lose what it counts
        h.probe.create_subscription(
            JointState, topics.VPC_OUTPUT.name, lambda m: outputs.append(stamp_s(m.header.stamp)), deep
        )
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        clock = h.probe.get_clock()
        ref = h.publisher(topics.REFERENCE, JointState)
        att, vel = h.publisher(topics.ATTITUDE, Imu), h.publisher(topics.VELOCITY, TwistStamped)

        def state() -> None:  # the legitimate 50 Hz telemetry, stamped now
            now = clock.now().nanoseconds * 1e-9
            att.publish(imu(now, yaw=0.2))
            vel.publish(velocity(now))

        def features() -> None:
            now = clock.now().nanoseconds * 1e-9
            h.publish_features(now, math.pi / 2 + 0.05, 1.5, 0.0, 0.01)

        h.probe.create_timer(0.02, state)
        h.probe.create_timer(0.1, features)
        assert h.spin_until(lambda: ref.get_subscription_count() > 0, 60.0), "vpc_controller did not come up"
        h.publish_reference(clock.now().nanoseconds * 1e-9, SIGMA_REF, GAMMA_REF, 0.2)
        assert h.spin_until(lambda: len(outputs) >= 20, 30.0), vpc_process.poll()

        duration = 0.5 + WINDOW_S + 0.5
        flood = subprocess.Popen([sys.executable, "-c", FLOODER, str(FLOOD_HZ), str(duration)], cwd=ROOT,
                                 env=dict(os.environ), stdout=subprocess.PIPE, text=True)
        try:
            assert flood.stdout is not None and flood.stdout.readline().strip() == "started"
            h.spin_for(0.5)  # the flood under way
            taken0, w0, cpu0 = counter(diags, name, "attitudes_received"), time.monotonic(), cpu_s(vpc_process.pid)
            t0 = clock.now().nanoseconds * 1e-9
            h.spin_for(WINDOW_S)
            t1 = t0 + WINDOW_S
            h.spin_for(0.5)  # the window's last outputs and a diagnostics report after it
            taken1, w1, cpu1 = counter(diags, name, "attitudes_received"), time.monotonic(), cpu_s(vpc_process.pid)
            flood_rate = float(flood.communicate(timeout=10.0)[0].strip() or 0.0)
        finally:
            if flood.poll() is None:
                flood.kill()
                flood.communicate()
        in_window = [s for s in outputs if t0 <= s < t1]
        rate = len(in_window) / WINDOW_S
        assert flood_rate >= 0.8 * FLOOD_HZ, f"the flood reached {flood_rate:.0f} Hz only"
        assert rate >= 39.0, f"{rate:.1f} outputs/s under a {FLOOD_HZ:.0f} Hz attitude flood"
        # what the node took is bounded by the rate limit (plus one burst), not by the flood; the counters come
        # from /diagnostics reports (every 0.2 s), so each end of the window may be off by one report period
        slack_s = 2 * 0.2
        assert taken1 - taken0 <= topics.ATTITUDE.rate_limit_hz * (w1 - w0 + slack_s) + topics.ATTITUDE.rate_burst
        # ... and so is its work: a flood that woke its executor per message cost 45-70 % of a core (0.15-0.25
        # with the gate, as without the flood, on the 2-core development VM); process CPU time, not wall time
        load = (cpu1 - cpu0) / (w1 - w0)
        assert load < MAX_CPU_UNDER_FLOOD, f"vpc_controller used {load:.0%} of a core under the flood"
        status: Any = node_status(diags, name)
        assert counter(diags, name, "dropped_attitude_flood") > 0, status


def test_a_1khz_attitude_flood_leaves_the_supervisors_setpoints_at_rate() -> None:
    """The supervisor's inputs are gated too: flooded with attitude, it still publishes the 40 Hz setpoint
    the bridge forwards (the issue's measurement: 6/s before), and counts what it dropped."""
    name = "resolution_supervisor"
    with node_process(name) as proc, Harness() as h:
        setpoints: list[float] = []
        deep = topics.stream_qos(topics.SETPOINT, depth=200)
        h.probe.create_subscription(
            JointState, topics.SETPOINT.name, lambda m: setpoints.append(stamp_s(m.header.stamp)), deep
        )
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        clock = h.probe.get_clock()
        att, vel = h.publisher(topics.ATTITUDE, Imu), h.publisher(topics.VELOCITY, TwistStamped)

        def state() -> None:
            now = clock.now().nanoseconds * 1e-9
            att.publish(imu(now))
            vel.publish(velocity(now))

        h.probe.create_timer(0.02, state)
        assert h.spin_until(lambda: len(setpoints) >= 20, 60.0), proc.poll()
        flood = subprocess.Popen([sys.executable, "-c", FLOODER, str(FLOOD_HZ), str(WINDOW_S + 1.0)], cwd=ROOT,
                                 env=dict(os.environ), stdout=subprocess.PIPE, text=True)
        try:
            assert flood.stdout is not None and flood.stdout.readline().strip() == "started"
            h.spin_for(0.5)
            t0 = clock.now().nanoseconds * 1e-9
            h.spin_for(WINDOW_S)
            h.spin_for(0.5)
            flood_rate = float(flood.communicate(timeout=10.0)[0].strip() or 0.0)
        finally:
            if flood.poll() is None:
                flood.kill()
                flood.communicate()
        rate = len([s for s in setpoints if t0 <= s < t0 + WINDOW_S]) / WINDOW_S
        assert flood_rate >= 0.8 * FLOOD_HZ, f"the flood reached {flood_rate:.0f} Hz only"
        assert rate >= 39.0, f"{rate:.1f} setpoints/s under a {FLOOD_HZ:.0f} Hz attitude flood"
        assert counter(diags, name, "dropped_attitude_flood") > 0, node_status(diags, name)
