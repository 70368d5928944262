"""Node tests of ``mavlink_bridge`` against a test-side PX4-like SITL endpoint over real UDP: what goes
on the wire for a /setpoint/active (and what must not), telemetry -> ROS messages, the offboard
handshake, link loss and reconnection, forged traffic, and who flies after a pilot's mode change, a
disarm or the bridge's own failsafe (a ground station on the SITL's GCS link plays the pilot)."""

from __future__ import annotations

import math
import random
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped
from node_harness import Harness, counter, node_status, sim_time_overrides, stamp_s, start_and_interrupt, status_value
from sensor_msgs.msg import Imu, JointState
from test_mavlink_client_security import Forger, autopilot_heartbeat, forged_telemetry, fuzz_datagrams

from spiral_avoid.core.params import load_params
from spiral_avoid.core.velocity_hold import VelocityHold, VelocityHoldConfig
from spiral_avoid.mavlink.autopilot import OffboardAutopilot
from spiral_avoid.mavlink.constants import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_ONBOARD_COMPUTER,
)
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.records import CommandLong
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.mavlink_bridge import MavlinkBridgeNode
from spiral_avoid.nodes.messages import joint_state

T_S = 0.025
MAX_AGE = 3 * T_S
ROLL, PITCH, YAW = 0.2, -0.1, 2.0
RATES = (0.01, -0.02, 0.3)
POS, VEL = (1.0, -2.0, -10.0), (0.1, 0.05, -0.2)
FULL_SCALE = 13.0


class RecordingAutopilot(OffboardAutopilot):
    """The PX4-like rules, recording every SET_ATTITUDE_TARGET that reaches them: (time, thrust N, yaw rate),
    and every COMMAND_LONG: (monotonic time, command, source component)."""

    def __init__(self) -> None:
        super().__init__()
        self.received: list[tuple[float, float, float]] = []
        self.attitudes: list[tuple[float, float] | None] = []
        self.commands: list[tuple[float, int, int]] = []
        self._rec_lock = threading.Lock()

    def on_setpoint(
        self, t: float, thrust_n: float, yaw_rate: float, *, attitude: tuple[float, float] | None = None
    ) -> bool:
        with self._rec_lock:
            self.received.append((t, thrust_n, yaw_rate))
            self.attitudes.append(attitude)
        return super().on_setpoint(t, thrust_n, yaw_rate, attitude=attitude)

    def on_command_long(self, t: float, msg: CommandLong, *args: Any, **kwargs: Any) -> Any:
        with self._rec_lock:
            self.commands.append((time.monotonic(), msg.command, msg.src_component))
        return super().on_command_long(t, msg, *args, **kwargs)

    def snapshot(self) -> list[tuple[float, float, float]]:
        with self._rec_lock:
            return list(self.received)

    def bridge_commands(self, since: float = -math.inf) -> list[tuple[float, int, int]]:
        """ARM_DISARM / DO_SET_MODE the bridge (onboard computer component) sent since ``since`` (monotonic)."""
        with self._rec_lock:
            return [
                c
                for c in self.commands
                if c[0] >= since
                and c[2] == MAV_COMP_ID_ONBOARD_COMPUTER
                and c[1] in (MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_DO_SET_MODE)
            ]


class FixedVehicle:
    """Telemetry of a vehicle frozen in one attitude; records nothing."""

    def telemetry(self) -> tuple[float, ...]:
        return (ROLL, PITCH, YAW, *RATES, *POS, *VEL)

    def apply_setpoint(
        self, thrust_n: float | None, yaw_rate: float | None, attitude: tuple[float, float] | None = None
    ) -> None:
        pass


class Rig:
    def __init__(self, h: Harness, *, gcs: bool = False, **params: Any) -> None:
        self.h = h
        self.bridge = MavlinkBridgeNode(
            context=h.context,
            parameter_overrides=sim_time_overrides(listen_port=0, diagnostics_period_s=0.05, **params),
        )
        h.add(self.bridge)
        self.autopilot = RecordingAutopilot()
        self.gcs: socket.socket | None = None
        if gcs:  # a ground station (QGroundControl's ids 255/190) on the SITL's GCS link
            self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.gcs.bind(("127.0.0.1", 0))
            self.gcs_encoder = MavlinkEncoder(255, 190)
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
            gcs_remote=None if self.gcs is None else self.gcs.getsockname(),
            gcs_local_port=0,
            clock=lambda: self.h.sim_time,
            autopilot=self.autopilot,
        ).start(period_s=0.002)

    def restart_server(self) -> None:
        """A new SITL process (new port, same autopilot state), as after an autopilot restart."""
        self.server = self._server()

    def advance(self, seconds: float, until: Any = None, each_step: Callable[[], object] | None = None) -> bool:
        """Step sim time by T_s up to ``seconds``, spinning; stops early when ``until()`` holds.

        ``each_step`` runs right after each new instant (e.g. the supervisor publishing its setpoint)."""
        n = round(seconds / T_S)
        for _ in range(n):
            self.h.set_time(round(self.h.sim_time / T_S + 1) * T_S, wait_for=[self.bridge])
            if each_step is not None:
                each_step()
            self.h.spin_until(lambda: False, 0.004)
            if until is not None and until():
                return True
        return until() if until is not None else True

    def status(self, key: str) -> str:
        return status_value(node_status(self.diags, "mavlink_bridge"), key)

    def publish_setpoint(self, stamp: float, thrust: float, yaw_rate: float) -> None:
        msg = joint_state(stamp, topics.SETPOINT_NAMES, (thrust, yaw_rate), frame_id="vpc")
        self.h.publisher(topics.SETPOINT, JointState).publish(msg)

    def supervisor(self) -> None:
        """One fresh /setpoint/active at the current instant, as a live supervisor publishes it."""
        self.publish_setpoint(self.h.sim_time, 6.4, 0.02)

    def gcs_send(self, data: bytes) -> None:
        assert self.gcs is not None and self.server.gcs_port is not None
        self.gcs.sendto(data, ("127.0.0.1", self.server.gcs_port))

    def engage(self, each_step: Callable[[], object] | None = None) -> None:
        ap = self.autopilot
        def engaged() -> bool:
            return ap.mode == "OFFBOARD" and ap.armed and self.bridge.engaged

        assert self.advance(10.0, until=engaged, each_step=each_step)
        assert self.h.spin_until(lambda: self.status("authority") == "OFFBOARD", 3.0)

    def observe(self, wall_s: float, sim_s: float, each_step: Callable[[], object] | None = None) -> None:
        """Keep stepping until both ``wall_s`` of monotonic time and ``sim_s`` of sim time have passed."""
        wall_end, sim_end = time.monotonic() + wall_s, self.h.sim_time + sim_s
        assert self.advance(
            4 * (sim_s + wall_s * 40), until=lambda: time.monotonic() >= wall_end and self.h.sim_time >= sim_end,
            each_step=each_step,
        )

    def close(self) -> None:
        self.server.close()
        if self.gcs is not None:
            self.gcs.close()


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


def test_every_setpoint_carries_the_velocity_hold_attitude(rig: Rig) -> None:
    """Stock PX4 flies an attitude setpoint: roll and pitch are the velocity loop's, run by the bridge on
    the telemetry. Outside OFFBOARD the loop restarts from the attitude flown, so the setpoints carry
    exactly that attitude (the hand-over is bumpless); in OFFBOARD it acts on the speed error of this
    frozen vehicle, as the core loop fed the same telemetry does."""
    r = rig
    assert r.advance(2.0, until=lambda: len(r.autopilot.snapshot()) >= 10)  # the link is up
    r.publish_setpoint(r.h.sim_time, 6.3, 0.1)
    assert r.h.spin_until(lambda: bool(sent(r, 6.3, 0.1)), 2.0)
    with r.autopilot._rec_lock:
        before = list(r.autopilot.attitudes)
    assert before and all(a is not None for a in before)
    for roll, pitch in before[-5:]:
        assert (roll, pitch) == (pytest.approx(ROLL, abs=1e-6), pytest.approx(PITCH, abs=1e-6))
    r.engage(each_step=r.supervisor)
    r.advance(1.0, each_step=r.supervisor)
    with r.autopilot._rec_lock:
        after = [a for a in r.autopilot.attitudes[len(before):] if a is not None]
    cfg = VelocityHoldConfig.from_params(load_params()["quadrotor_sim"])
    hold = VelocityHold(cfg)
    hold.engage(VEL[0], VEL[1], YAW, ROLL, PITCH)
    direction = hold.command(VEL[0], VEL[1], YAW, 1.0)  # where a second of the loop takes it
    roll, pitch = after[-1]
    assert abs(roll - ROLL) + abs(pitch - PITCH) > 1e-3  # the loop acts: the speed is off v
    assert (roll - ROLL) * (direction[0] - ROLL) > 0 and (pitch - PITCH) * (direction[1] - PITCH) > 0
    assert max(abs(roll), abs(pitch)) <= cfg.max_tilt_rad + 1e-6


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
    assert att.header.frame_id == "base_link_frd"
    av = att.angular_velocity
    assert (av.x, av.y, av.z) == pytest.approx(RATES, abs=1e-6)
    assert att.linear_acceleration_covariance[0] == -1.0
    # Stamps are the autopilot's time_boot_ms: here the test's sim time, on the millisecond of a step.
    stamps = [stamp_s(a.header.stamp) for a in r.attitudes]
    assert all(s <= r.h.sim_time + 1e-9 for s in stamps)
    assert all(abs(s * 1000.0 - round(s * 1000.0)) < 1e-6 for s in stamps)
    assert stamps[-1] >= r.h.sim_time - 2 * T_S
    vel = r.velocities[-1]
    assert vel.header.frame_id == "odom_ned"
    assert (vel.twist.linear.x, vel.twist.linear.y, vel.twist.linear.z) == pytest.approx(VEL, abs=1e-6)
    pose = r.poses[-1]
    assert pose.header.frame_id == "odom_ned"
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
    # (the autopilot failsafed to HOLD when the setpoints stopped reaching it: the bridge's own failsafe),
    # after handshake_retry_s (2 s) of monotonic time, however fast sim time runs.
    r.restart_server()
    assert r.advance(3.0, until=lambda: r.status("link_state") == "CONNECTED" and r.status("reconnects") == "1")
    assert mode_of(ap) == "HOLD" and ap.failsafe
    assert r.advance(40.0, until=lambda: ap.mode == "OFFBOARD" and r.bridge.engaged), ap.mode
    assert r.h.spin_until(lambda: r.status("offboard_engaged") == "true", 3.0)


def test_exits_cleanly_on_sigint() -> None:
    code, out = start_and_interrupt(
        "spiral_avoid.nodes.mavlink_bridge", "mavlink_bridge", args=("--ros-args", "-p", "listen_port:=0")
    )
    assert code == 0, out


# --- trust: forged traffic at the bridge's port ----------------------------------------------------


def test_forged_heartbeats_telemetry_and_fuzz_at_the_bridge_port_are_ignored_and_reported(rig: Rig) -> None:
    r = rig
    ap = r.autopilot
    assert r.advance(1.0, until=lambda: len(r.attitudes) >= 5 and r.bridge.client.peer is not None)
    real = r.bridge.client.autopilot_address
    assert real == ("127.0.0.1", r.server.offboard_port)
    forger = Forger(("127.0.0.1", r.bridge.client.port))
    fuzz = fuzz_datagrams(random.Random(7), 1500)
    try:
        n_before = len(r.autopilot.snapshot())

        def attack() -> None:  # per 25 ms instant: forged heartbeat + telemetry, foreign ids, 10 fuzz datagrams
            forger.send(autopilot_heartbeat(1, 1, "HOLD"))
            for frame in (*forged_telemetry(1, 1), *forged_telemetry(2, 1), *forged_telemetry(1, 7)):
                forger.send(frame)
            for _ in range(10):
                forger.send(next(fuzz))

        r.advance(150 * T_S, each_step=attack)
        r.h.spin_until(lambda: False, 0.1)
        assert r.bridge.client.autopilot_address == real
        # the setpoint stream went on, to the real autopilot only
        assert len(r.autopilot.snapshot()) - n_before >= 140
        assert forger.received() == []
        # nothing forged reached /vehicle/*
        expected = rotation_zyx(ROLL, PITCH, YAW)
        for att in r.attitudes:
            q = att.orientation
            assert np.allclose(quat_matrix(q.x, q.y, q.z, q.w), expected, atol=1e-6)
        assert all(p.pose.position.z == pytest.approx(POS[2], abs=1e-5) for p in r.poses)
        assert all(v.twist.linear.x == pytest.approx(VEL[0], abs=1e-6) for v in r.velocities)
        # the forged HOLD heartbeats never reached the bridge's view of the vehicle
        assert r.bridge.client.mode == ap.mode and r.bridge.authority in ("STARTING", "OFFBOARD")

        def counts() -> dict[str, int]:
            keys = ("foreign_address", "foreign_system", "foreign_component", "malformed")
            return {k: counter(r.diags, "mavlink_bridge", f"rejected_mavlink_{k}") for k in keys}

        assert r.h.spin_until(lambda: min(counts().values()) >= 100, 3.0), counts()
        st = r.bridge.client.stats
        assert counts()["foreign_address"] == st.foreign_address and counts()["foreign_system"] == st.foreign_messages
        assert counter(r.diags, "mavlink_bridge", "dropped_receive_error") == 0
        assert counter(r.diags, "mavlink_bridge", "dropped_internal_error") == 0
        assert r.status("autopilot_ids") == "1/1"
        assert counter(r.diags, "mavlink_bridge", "offboard_exits") == 0
        assert counter(r.diags, "mavlink_bridge", "pilot_mode_changes") == 0
    finally:
        forger.close()


# --- who flies: the pilot wins, the bridge re-engages only after its own failsafe -----------------------


@pytest.fixture
def gcs_rig() -> Iterator[Rig]:
    with Harness() as h:
        r = Rig(h, gcs=True, handshake_retry_s=0.5)
        try:
            yield r
        finally:
            r.close()


def test_a_ground_station_mode_change_is_never_overridden_and_selecting_offboard_hands_back(gcs_rig: Rig) -> None:
    r = gcs_rig
    ap = r.autopilot
    r.engage()
    sent_before = r.bridge.client.stats.commands_sent
    t_switch = time.monotonic()
    r.gcs_send(r.gcs_encoder.set_mode_command("POSCTL"))  # the pilot takes over while everything is healthy
    assert r.advance(2.0, until=lambda: r.bridge.authority == "PILOT"), r.bridge.authority
    assert mode_of(ap) == "POSCTL"
    # For 3 s of wall time and 5 s of sim time (old behaviour: OFFBOARD again after retry + 1.2 s of stream)
    # the bridge sends no SET_MODE / COMMAND_LONG at all, and the vehicle stays in the pilot's mode.
    r.observe(3.0, 5.0)
    assert ap.bridge_commands(since=t_switch) == [] and r.bridge.client.stats.commands_sent == sent_before
    assert mode_of(ap) == "POSCTL" and not r.bridge.engaged
    assert r.h.spin_until(lambda: r.status("authority") == "PILOT", 2.0)
    assert "POSCTL" in r.status("yield_reason")
    assert counter(r.diags, "mavlink_bridge", "pilot_mode_changes") >= 1
    assert counter(r.diags, "mavlink_bridge", "offboard_failsafes") == 0
    # The pilot hands control back by selecting OFFBOARD (the bridge kept streaming, so PX4 accepts).
    r.gcs_send(r.gcs_encoder.set_mode_command("OFFBOARD"))
    assert r.advance(2.0, until=lambda: ap.mode == "OFFBOARD" and r.bridge.engaged and r.bridge.authority == "OFFBOARD")
    assert ap.bridge_commands(since=t_switch) == []


def test_a_disarm_stops_all_reengagement_even_after_a_later_failsafe(gcs_rig: Rig) -> None:
    r = gcs_rig
    ap = r.autopilot
    r.engage(each_step=r.supervisor)
    t_disarm = time.monotonic()
    r.gcs_send(r.gcs_encoder.arm_disarm(False, force=True))
    assert r.advance(2.0, until=lambda: not ap.armed and r.bridge.authority == "PILOT", each_step=r.supervisor)
    # The supervisor then dies: the stream stops, the autopilot fails safe to HOLD; it comes back later.
    # (Old behaviour: the bridge took the failsafe as its own, re-armed the vehicle and requested OFFBOARD.)
    assert r.advance(3.0, until=lambda: ap.mode == "HOLD")
    r.observe(3.0, 5.0, each_step=r.supervisor)
    assert ap.bridge_commands(since=t_disarm) == []
    assert not ap.armed and mode_of(ap) == "HOLD"
    assert r.h.spin_until(lambda: r.status("authority") == "PILOT", 2.0)
    assert "disarmed" in r.status("yield_reason")
    assert counter(r.diags, "mavlink_bridge", "external_disarms") >= 1


def test_supervisor_death_stops_the_stream_and_the_own_failsafe_is_reengaged_on_the_monotonic_clock(rig: Rig) -> None:
    r = rig
    ap = r.autopilot
    retry_s = float(r.bridge.retry_s)
    assert retry_s == 2.0
    r.engage(each_step=r.supervisor)
    assert r.advance(0.5, each_step=r.supervisor)
    assert r.bridge.forwarding
    # The supervisor dies. Within max_command_age_s the bridge stops streaming: nothing more reaches the
    # autopilot (no repetition of the last setpoint), so the autopilot's offboard-loss failsafe takes over.
    t_dead = r.h.sim_time
    r.advance(MAX_AGE + 2 * T_S)
    n_stopped = len(r.autopilot.snapshot())
    assert r.advance(3.0, until=lambda: r.bridge.authority == "FAILSAFE")
    t_exit = time.monotonic()
    assert len(r.autopilot.snapshot()) == n_stopped
    assert mode_of(ap) == "HOLD" and ap.failsafe_t is not None and ap.failsafe_t - t_dead >= 1.0
    assert r.h.spin_until(
        lambda: r.status("setpoint_stream") == "stopped" and r.status("authority") == "FAILSAFE"
        and counter(r.diags, "mavlink_bridge", "offboard_failsafes") == 1, 2.0
    )
    assert counter(r.diags, "mavlink_bridge", "setpoint_input_stalls") >= 1
    # The sim clock jumps 10 s (it was frozen, now it catches up) and the supervisor comes back. The retry
    # deadline is monotonic: OFFBOARD is requested no earlier than handshake_retry_s after the exit.
    r.h.set_time(r.h.sim_time + 10.0, wait_for=[r.bridge])
    request_t: list[float] = []

    def supervisor_and_watch() -> None:
        r.supervisor()
        if not request_t and ap.bridge_commands(since=t_exit):
            request_t.append(time.monotonic())

    assert r.advance(60.0, until=lambda: ap.mode == "OFFBOARD" and r.bridge.engaged, each_step=supervisor_and_watch)
    cmds = ap.bridge_commands(since=t_exit)
    assert cmds and all(c[1] == MAV_CMD_DO_SET_MODE for c in cmds)  # no arming: the vehicle stayed armed
    assert cmds[0][0] - t_exit >= retry_s, cmds[0][0] - t_exit
    assert r.h.spin_until(
        lambda: r.status("authority") == "OFFBOARD" and r.status("setpoint_stream") == "forwarding", 2.0
    )
