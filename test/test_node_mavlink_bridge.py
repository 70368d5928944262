"""Node tests of ``mavlink_bridge`` against a test-side PX4-like SITL endpoint over real UDP: what goes
on the wire for a /setpoint/active (and what must not), telemetry -> ROS messages, the offboard
handshake, link loss and reconnection."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from node_harness import Harness, counter, node_status, sim_time_overrides, stamp_s, start_and_interrupt, status_value
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.mavlink.autopilot import OffboardAutopilot
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.conversions import joint_state
from spiral_avoid.nodes.mavlink_bridge import MavlinkBridgeNode

T_S = 0.025
MAX_AGE = 3 * T_S
ROLL, PITCH, YAW = 0.2, -0.1, 2.0
RATES = (0.01, -0.02, 0.3)
POS, VEL = (1.0, -2.0, -10.0), (0.1, 0.05, -0.2)
FULL_SCALE = 13.0


class RecordingAutopilot(OffboardAutopilot):
    """The PX4-like rules, recording every SET_ATTITUDE_TARGET that reaches them: (time, thrust N, yaw rate)."""

    def __init__(self) -> None:
        super().__init__()
        self.received: list[tuple[float, float, float]] = []
        self._rec_lock = threading.Lock()

    def on_setpoint(self, t: float, thrust_n: float, yaw_rate: float) -> bool:
        with self._rec_lock:
            self.received.append((t, thrust_n, yaw_rate))
        return super().on_setpoint(t, thrust_n, yaw_rate)

    def snapshot(self) -> list[tuple[float, float, float]]:
        with self._rec_lock:
            return list(self.received)


class FixedVehicle:
    """Telemetry of a vehicle frozen in one attitude; records nothing."""

    def telemetry(self) -> tuple[float, ...]:
        return (ROLL, PITCH, YAW, *RATES, *POS, *VEL)

    def apply_setpoint(self, thrust_n: float | None, yaw_rate: float | None) -> None:
        pass


class Rig:
    def __init__(self, h: Harness, **params: Any) -> None:
        self.h = h
        self.bridge = MavlinkBridgeNode(
            context=h.context,
            parameter_overrides=sim_time_overrides(listen_port=0, diagnostics_period_s=0.05, **params),
        )
        h.add(self.bridge)
        self.autopilot = RecordingAutopilot()
        self.server = self._server()
        self.attitudes: list[Imu] = h.collect(topics.ATTITUDE, Imu)
        self.velocities: list[TwistStamped] = h.collect(topics.VELOCITY, TwistStamped)
        self.poses: list[PoseStamped] = h.collect(topics.POSE, PoseStamped)
        self.diags: list[DiagnosticArray] = h.collect(topics.DIAGNOSTICS, DiagnosticArray)

    def _server(self) -> SitlMavlinkServer:
        return SitlMavlinkServer(
            FixedVehicle(),
            offboard_local_port=0,
            offboard_remote=("127.0.0.1", self.bridge.client.port),
            gcs_remote=None,
            clock=lambda: self.h.sim_time,
            autopilot=self.autopilot,
        ).start(period_s=0.002)

    def restart_server(self) -> None:
        """A new SITL process (new port, same autopilot state), as after an autopilot restart."""
        self.server = self._server()

    def advance(self, seconds: float, until: Any = None) -> bool:
        """Step sim time by T_s up to ``seconds``, spinning; stops early when ``until()`` holds."""
        n = round(seconds / T_S)
        for _ in range(n):
            self.h.set_time(round(self.h.sim_time / T_S + 1) * T_S, wait_for=[self.bridge])
            self.h.spin_until(lambda: False, 0.004)
            if until is not None and until():
                return True
        return until() if until is not None else True

    def status(self, key: str) -> str:
        return status_value(node_status(self.diags, "mavlink_bridge"), key)

    def publish_setpoint(self, stamp: float, thrust: float, yaw_rate: float) -> None:
        msg = joint_state(stamp, topics.SETPOINT_NAMES, (thrust, yaw_rate))
        self.h.publisher(topics.SETPOINT, JointState).publish(msg)

    def close(self) -> None:
        self.server.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    with Harness() as h:
        r = Rig(h)
        try:
            yield r
        finally:
            r.close()


def mode_of(ap: OffboardAutopilot) -> str:
    """The mode as a plain str (so that mypy does not narrow it across state changes)."""
    return ap.mode


def sent(r: Rig, thrust: float, yaw_rate: float) -> list[tuple[float, float, float]]:
    """Setpoints the autopilot received with these values (thrust goes over the wire as float32 F / 13 N)."""
    return [s for s in r.autopilot.snapshot() if abs(s[1] - thrust) < 1e-5 and abs(s[2] - yaw_rate) < 1e-6]


def test_setpoint_on_the_wire_decodes_to_the_command_and_stale_ones_are_never_sent(rig: Rig) -> None:
    r = rig
    # Before any /setpoint/active the bridge streams its own regular control (hover thrust, heading hold).
    assert r.advance(2.0, until=lambda: len(r.autopilot.snapshot()) >= 10)
    own = r.autopilot.snapshot()
    assert all(6.0 <= f <= 7.0 and math.isfinite(w) for _, f, w in own)
    # A fresh setpoint goes out at once and decodes to exactly the commanded thrust and yaw rate.
    t = r.h.sim_time
    r.publish_setpoint(t, 6.3, 0.1)
    assert r.h.spin_until(lambda: bool(sent(r, 6.3, 0.1)), 2.0), r.autopilot.snapshot()[-3:]
    assert r.h.spin_until(lambda: r.bridge.forwarding, 1.0)
    # From now on the own stream is over: with no new setpoint, the last one is re-sent only while it is
    # younger than max_command_age_s (3 periods); after that nothing goes out.
    n_before = len(r.autopilot.snapshot())
    r.advance(0.5)
    assert len(sent(r, 6.3, 0.1)) <= 3
    assert len(r.autopilot.snapshot()) - n_before <= 2
    # Stale (older than 3 control periods) and future-stamped setpoints are dropped and counted.
    now = r.h.sim_time
    r.publish_setpoint(now - 0.2, 6.9, -0.15)
    r.publish_setpoint(now + 0.5, 6.1, 0.05)
    r.advance(0.5)
    assert not sent(r, 6.9, -0.15) and not sent(r, 6.1, 0.05)
    assert r.h.spin_until(
        lambda: (
            counter(r.diags, "mavlink_bridge", "dropped_stale_setpoints") >= 1
            and counter(r.diags, "mavlink_bridge", "dropped_future_setpoints") >= 1
        ),
        3.0,
    )
    # A stamp just inside the limit still goes out.
    now = r.h.sim_time
    r.publish_setpoint(now - 0.5 * MAX_AGE, 6.6, -0.05)
    assert r.h.spin_until(lambda: bool(sent(r, 6.6, -0.05)), 2.0)


def rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return np.asarray(rz @ ry @ rx)


def quat_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_attitude_and_local_position_become_ros_messages_stamped_with_time_boot_ms(rig: Rig) -> None:
    r = rig
    assert r.advance(1.0, until=lambda: len(r.attitudes) >= 5 and len(r.velocities) >= 5 and len(r.poses) >= 5)
    r.h.spin_until(lambda: False, 0.05)
    att = r.attitudes[-1]
    q = att.orientation
    assert math.isclose(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w, 1.0, rel_tol=1e-9)
    # Body FRD -> NED, ZYX: R = Rz(yaw) Ry(pitch) Rx(roll) (the MAVLink floats are float32).
    assert np.allclose(quat_matrix(q.x, q.y, q.z, q.w), rotation_zyx(ROLL, PITCH, YAW), atol=1e-6)
    assert att.header.frame_id == "base_link"
    av = att.angular_velocity
    assert (av.x, av.y, av.z) == pytest.approx(RATES, abs=1e-6)
    assert att.linear_acceleration_covariance[0] == -1.0
    # Stamps are the autopilot's time_boot_ms: here the test's sim time, on the millisecond of a step.
    stamps = [stamp_s(a.header.stamp) for a in r.attitudes]
    assert all(s <= r.h.sim_time + 1e-9 for s in stamps)
    assert all(abs(s * 1000.0 - round(s * 1000.0)) < 1e-6 for s in stamps)
    assert stamps[-1] >= r.h.sim_time - 2 * T_S
    vel = r.velocities[-1]
    assert vel.header.frame_id == "ned"
    assert (vel.twist.linear.x, vel.twist.linear.y, vel.twist.linear.z) == pytest.approx(VEL, abs=1e-6)
    pose = r.poses[-1]
    assert pose.header.frame_id == "ned"
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == pytest.approx(POS, abs=1e-5)
    assert (pose.pose.orientation.x, pose.pose.orientation.w) == pytest.approx((q.x, q.w), abs=1e-9)


def test_handshake_engages_offboard_and_the_link_recovers_after_loss(rig: Rig) -> None:
    r = rig
    ap = r.autopilot
    # The bridge arms, streams, requests OFFBOARD: PX4 accepts after > 1 s of stream (sim time).
    assert r.advance(5.0, until=lambda: ap.mode == "OFFBOARD" and ap.armed and r.bridge.engaged), (ap.mode, ap.armed)
    assert r.h.spin_until(lambda: r.status("mode") == "OFFBOARD" and r.status("offboard_engaged") == "true", 3.0)
    assert r.status("link_state") == "CONNECTED"
    # The autopilot goes silent (process gone) while sim time runs: LOST after link_timeout_s (3 s).
    r.server.close()
    assert r.advance(5.0, until=lambda: r.status("link_state") == "LOST"), r.status("link_state")
    assert float(r.status("seconds_since_heartbeat")) > 3.0
    # It comes back on another port: the bridge reconnects, reports it, and re-engages OFFBOARD
    # (the autopilot failsafed to HOLD when the setpoints stopped reaching it).
    r.restart_server()
    assert r.advance(3.0, until=lambda: r.status("link_state") == "CONNECTED" and r.status("reconnects") == "1")
    assert mode_of(ap) == "HOLD" and ap.failsafe
    assert r.advance(8.0, until=lambda: ap.mode == "OFFBOARD" and r.bridge.engaged), ap.mode
    assert r.h.spin_until(lambda: r.status("offboard_engaged") == "true", 3.0)


def test_exits_cleanly_on_sigint() -> None:
    code, out = start_and_interrupt(
        "spiral_avoid.nodes.mavlink_bridge", "mavlink_bridge", args=("--ros-args", "-p", "listen_port:=0")
    )
    assert code == 0, out
