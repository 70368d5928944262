"""Frames at the nodes' inputs (real DDS): ROS-convention inputs are converted, other frames refused.

An attitude in ``base_link`` (REP-103: FLU body w.r.t. ENU) plus a velocity in ``map`` (ENU) must make
``resolution_supervisor`` fly the same regular setpoints as the native ``base_link_frd`` / ``odom_ned``
inputs; a FLU attitude plus an optical-frame bearing must give ``feature_ingest``'s native features.
Without the conversion both would differ (heading hold turns the other way, the ENU up-speed has the
opposite sign of z_dot, the optical axes are permuted). A frame that is neither is refused, counted on
``/diagnostics`` and logged with the frame and the accepted ones.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
from node_harness import Harness, counter, node_status, sim_time_overrides, stamp_s
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core import frames
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.geometry import euler_from_quaternion, quaternion_from_euler
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.feature_ingest import FeatureIngestNode
from spiral_avoid.nodes.messages import parse_attitude, parse_velocity_ned
from spiral_avoid.nodes.native_frames import to_native
from spiral_avoid.nodes.resolution_supervisor import ResolutionSupervisorNode
from spiral_avoid.nodes.stamps import time_msg

DT = 0.025
D = math.radians


@pytest.fixture
def harness() -> Iterator[Harness]:
    with Harness() as h:
        yield h


# --- messages in either convention ----------------------------------------------------------------


def imu(t: float, roll: float, pitch: float, yaw: float, yaw_rate: float, *, ros: bool) -> Imu:
    """An attitude of FRD w.r.t. NED (rad, rad/s), written natively or as REP-103 would (FLU w.r.t. ENU)."""
    msg = Imu()
    msg.header.stamp = time_msg(t)
    q = quaternion_from_euler(roll, pitch, yaw)
    rate = (0.0, 0.0, yaw_rate)
    if ros:
        q, rate = frames.frd_ned_to_flu_enu(q), frames.frd_to_flu(rate)
    msg.header.frame_id = "base_link" if ros else topics.BODY_FRAME
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = q
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = rate
    return msg


def twist(t: float, v_ned: frames.Vec3, *, ros: bool, frame: str = "map") -> TwistStamped:
    """A NED velocity (m/s), natively or in ENU (``map``)."""
    msg = TwistStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame if ros else topics.WORLD_FRAME
    v = frames.ned_to_enu(v_ned) if ros else v_ned
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = v
    return msg


def bearing(t: float, p_cam_frd: frames.Vec3, *, ros: bool) -> Vector3Stamped:
    """A camera FRD bearing, natively or in an optical frame."""
    msg = Vector3Stamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = "cam0_optical_frame" if ros else topics.CAMERA_FRAME
    msg.vector.x, msg.vector.y, msg.vector.z = frames.frd_to_optical(p_cam_frd) if ros else p_cam_frd
    return msg


# --- to_native on messages (no DDS) ---------------------------------------------------------------


def test_to_native_converts_a_rep103_imu_into_the_frd_ned_attitude() -> None:
    msg = Imu()
    msg.header.frame_id = "base_link"
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = quaternion_from_euler(
        D(10.0), 0.0, D(30.0))  # REP-103: yaw 30 deg (from east towards north), roll 10 deg
    msg.angular_velocity.z = 0.2  # yawing left (REP-103 z up)
    msg.linear_acceleration.z = 9.81  # at rest, the accelerometer reads up
    assert to_native(topics.ATTITUDE, msg) == "ros"
    assert msg.header.frame_id == "base_link_frd"
    a = parse_attitude(msg)
    assert (math.degrees(a.roll), math.degrees(a.pitch), math.degrees(a.yaw)) == pytest.approx((10.0, 0.0, 60.0))
    assert a.yaw_rate == pytest.approx(-0.2)  # FRD z down: yawing left is negative
    assert msg.linear_acceleration.z == pytest.approx(-9.81)
    assert to_native(topics.ATTITUDE, msg) == "native"  # idempotent once native


def test_to_native_converts_enu_velocity_and_pose_and_optical_bearings() -> None:
    vel = twist(0.0, (3.0, 2.0, 1.0), ros=True, frame="odom")
    assert (vel.twist.linear.x, vel.twist.linear.y, vel.twist.linear.z) == (2.0, 3.0, -1.0)  # ENU as written
    assert to_native(topics.VELOCITY, vel) == "ros"
    assert parse_velocity_ned(vel)[1] == (3.0, 2.0, 1.0) and vel.header.frame_id == "odom_ned"
    pose = PoseStamped()
    pose.header.frame_id = "map"
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = 10.0, 20.0, 5.0  # 5 m up
    pose.pose.orientation.w = 1.0  # FLU nose east
    assert to_native(topics.POSE, pose) == "ros"
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (20.0, 10.0, -5.0)
    o = pose.pose.orientation
    assert math.degrees(euler_from_quaternion(o.x, o.y, o.z, o.w)[2]) == pytest.approx(90.0)  # heading east
    b = bearing(0.0, (0.9, 0.3, -0.1), ros=True)
    assert (b.vector.x, b.vector.y, b.vector.z) == (0.3, -0.1, 0.9)  # optical: x right, y down, z forward
    assert to_native(topics.CAMERA_BEARING, b) == "ros"
    assert (b.vector.x, b.vector.y, b.vector.z) == (0.9, 0.3, -0.1) and b.header.frame_id == "camera_frd"
    size = JointState()
    size.header.frame_id = "camera_optical"
    assert to_native(topics.CAMERA_ANGULAR_SIZE, size) == "ros" and size.header.frame_id == "camera_frd"


@pytest.mark.parametrize(("topic", "msg_type", "frame"), [
    (topics.ATTITUDE, Imu, "imu_link"),
    (topics.ATTITUDE, Imu, "ned"),  # this package's old world name
    (topics.VELOCITY, TwistStamped, "base_link"),  # a body-frame twist is not a world velocity
    (topics.VELOCITY, TwistStamped, "ned"),
    (topics.CAMERA_BEARING, Vector3Stamped, "camera"),  # the old, ambiguous camera name
    (topics.CAMERA_BEARING, Vector3Stamped, ""),
])
def test_to_native_refuses_other_frames_naming_frame_and_accepted_ones(topic: topics.Topic, msg_type: type,
                                                                      frame: str) -> None:
    msg = msg_type()
    msg.header.frame_id = frame
    with pytest.raises(InvalidInputError) as err:
        to_native(topic, msg)
    text = str(err.value)
    assert repr(frame) in text and repr(topic.frame_ids[0]) in text and "accepted" in text
    assert msg.header.frame_id == frame  # untouched


def test_legacy_frames_are_only_renamed_when_asked() -> None:
    msg = imu(0.0, D(5.0), 0.0, D(40.0), 0.1, ros=False)
    msg.header.frame_id = "base_link"  # how this package wrote FRD before: must not be read as FLU
    q_before = (msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w)
    assert to_native(topics.ATTITUDE, msg, legacy=True) == "legacy"
    assert (msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w) == q_before
    assert msg.header.frame_id == "base_link_frd"


# --- the nodes --------------------------------------------------------------------------------------


def fly_supervisor(h: Harness, *, ros: bool) -> list[tuple[float, float, float, str]]:
    """Regular control for 30 steps from a heading drifting off 60 deg and a varying sink rate."""
    node = h.add(ResolutionSupervisorNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, ResolutionSupervisorNode)
    setpoints = h.collect(topics.SETPOINT, JointState)
    att, vel = h.publisher(topics.ATTITUDE, Imu), h.publisher(topics.VELOCITY, TwistStamped)
    h.wait_for_subscribers(topics.ATTITUDE)
    h.wait_for_subscribers(topics.VELOCITY)
    for k in range(40, 70):
        t = k * DT
        yaw = D(60.0) + 0.004 * (k - 40) ** 1.5
        att.publish(imu(t, D(3.0), D(-2.0), yaw, 0.01 * (k - 40), ros=ros))
        vel.publish(twist(t, (0.1, 0.02, 0.3 * math.sin(0.2 * k)), ros=ros))
        assert h.spin_until(lambda t=t: node.health.last_stamp("attitude") == pytest.approx(t)
                            and node.health.last_stamp("velocity") == pytest.approx(t))
        h.set_time(t, wait_for=[node])
        assert h.spin_until(lambda t=t: any(abs(stamp_s(m.header.stamp) - t) < 1e-9 for m in setpoints))
    assert node.health.counters.get("rejected_attitude_frame", 0) == 0
    assert node.health.counters.get(f"converted_{'attitude'}", 0) == (30 if ros else 0)
    return [(stamp_s(m.header.stamp), m.position[0], m.position[1], m.header.frame_id) for m in setpoints
            if stamp_s(m.header.stamp) >= 40 * DT - 1e-9]


def test_supervisor_flies_the_same_setpoints_from_flu_enu_inputs() -> None:
    with Harness() as h:
        native = fly_supervisor(h, ros=False)
    with Harness() as h:
        ros = fly_supervisor(h, ros=True)
    assert len(native) >= 30 and [s[0] for s in ros] == [s[0] for s in native]
    for a, b in zip(native, ros, strict=True):
        assert b[1] == pytest.approx(a[1], abs=1e-9) and b[2] == pytest.approx(a[2], abs=1e-9) and a[3] == b[3]
    # the inputs exercise both channels: a heading error and a sink rate that move the commands
    assert max(abs(s[2]) for s in native) > 1e-3 and max(s[1] for s in native) - min(s[1] for s in native) > 1e-3


def ingest(h: Harness, *, ros: bool) -> list[tuple[float, float, float]]:
    """Ten camera frames of an intruder ahead, right and above, de-rotated with a banked, pitched attitude."""
    node = h.add(FeatureIngestNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, FeatureIngestNode)
    feats = h.collect(topics.FEATURES, JointState)
    att, cam = h.publisher(topics.ATTITUDE, Imu), h.publisher(topics.CAMERA_BEARING, Vector3Stamped)
    h.wait_for_subscribers(topics.ATTITUDE)
    h.wait_for_subscribers(topics.CAMERA_BEARING)
    for i in range(10):
        t = 5.0 + 0.1 * i
        h.set_time(t, wait_for=[node])
        att.publish(imu(t, D(12.0), D(-7.0), D(45.0), 0.0, ros=ros))
        assert h.spin_until(lambda t=t: node.health.last_stamp("attitude") == pytest.approx(t))
        p = (0.8, 0.3 + 0.01 * i, -0.4)
        n = math.sqrt(sum(c * c for c in p))
        cam.publish(bearing(t, (p[0] / n, p[1] / n, p[2] / n), ros=ros))
        assert h.spin_until(lambda i=i: len(feats) == i + 1)
    return [(stamp_s(m.header.stamp), m.position[0], m.position[1]) for m in feats]


def test_feature_ingest_gives_the_native_features_from_flu_attitude_and_optical_bearings() -> None:
    with Harness() as h:
        native = ingest(h, ros=False)
    with Harness() as h:
        ros = ingest(h, ros=True)
    assert len(native) == len(ros) == 10
    for a, b in zip(native, ros, strict=True):
        assert b == pytest.approx(a, abs=1e-9)
    # the attitude matters here: level, the same bearing gives other features
    assert native[0][1] != pytest.approx(math.acos(-0.4 / math.sqrt(0.8**2 + 0.3**2 + 0.4**2)), abs=1e-3)


def test_wrong_frame_is_refused_and_diagnostics_and_log_say_why(harness: Harness,
                                                                capfd: pytest.CaptureFixture[str]) -> None:
    h = harness
    node = h.add(ResolutionSupervisorNode(context=h.context, parameter_overrides=sim_time_overrides()))
    assert isinstance(node, ResolutionSupervisorNode)
    diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
    att = h.publisher(topics.ATTITUDE, Imu)
    vel = h.publisher(topics.VELOCITY, TwistStamped)
    h.wait_for_subscribers(topics.ATTITUDE)
    h.set_time(2.0, wait_for=[node])
    wrong = imu(2.0, 0.0, 0.0, 0.5, 0.0, ros=False)
    wrong.header.frame_id = "imu_link"
    att.publish(wrong)
    v = twist(2.0, (0.0, 0.0, 0.5), ros=False)
    v.header.frame_id = "ned"  # the pre-REP-105 name: refused live (only replay maps old bags)
    vel.publish(v)
    assert h.spin_until(lambda: node.health.counters.get("rejected_attitude_frame") == 1
                        and node.health.counters.get("rejected_velocity_frame") == 1)
    assert node.health.last_stamp("attitude") is None and node.health.last_stamp("velocity") is None  # never used

    def reported(key: str) -> Callable[[], bool]:
        return lambda: counter(diags, node.get_name(), key) == 1

    assert h.spin_until(reported("rejected_attitude_frame"), timeout_s=5.0)
    assert h.spin_until(reported("rejected_velocity_frame"), timeout_s=5.0)
    st = node_status(diags, node.get_name())
    assert st is not None
    warned = [s for a in diags for s in a.status if s.level == DiagnosticStatus.WARN
              and "rejected_attitude_frame=1" in s.message]
    assert warned, [s.message for a in diags for s in a.status]
    err = capfd.readouterr().err
    assert "frame_id 'imu_link' is not accepted; accepted: 'base_link_frd' (native), 'base_link' (converted)" in err
    assert "frame_id 'ned' is not accepted; accepted: 'odom_ned' (native), 'odom' or 'map' (converted)" in err
