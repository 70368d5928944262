"""``mavlink_bridge``: the active setpoint to the autopilot over MAVLink, the autopilot's telemetry to ROS.

Link: an :class:`~spiral_avoid.mavlink.client.OffboardClient` listens on ``listen_host:listen_port``
(PX4 SITL's offboard remote, 14540) and talks to whichever autopilot heartbeats there. Its clock
is the node clock, i.e. sim time under ``use_sim_time``, the autopilot's own time base in the
SITL graph. A receive thread blocks on the socket and turns each datagram into ROS messages at
once; the control-rate timer (``control_period_s`` on the node clock) supervises the link and the
offboard handshake.

Setpoints out (``/setpoint/active`` -> ``SET_ATTITUDE_TARGET``, type mask 131: body yaw rate +
normalised thrust ``F / thrust_full_scale_n``)
    Each ``/setpoint/active`` (``sensor_msgs/JointState`` [thrust N, yaw_rate rad/s]) is sent the
    moment it arrives, unless its stamp is more than ``max_command_age_s`` (default 3 control
    periods) older than the node clock, or that much in the future: such a command is dropped and
    counted (``dropped_stale_setpoints``, ``dropped_future_setpoints``), never forwarded. If a
    control period and a half passes without a send, the timer re-sends the latest setpoint while
    it is still younger than ``max_command_age_s`` (it fills one lost message, it cannot keep a
    dead controller alive). When the supervisor stops, the stream stops and the autopilot's
    COM_OF_LOSS_T failsafe takes over.

Own stream before the first setpoint
    PX4 only accepts OFFBOARD after a setpoint stream has run > 2 Hz for 1 s, and the supervisor
    may come up later than the link. Until the first fresh ``/setpoint/active`` arrives the bridge
    therefore streams, at the control rate, the regular-control command it computes itself from
    the telemetry (:class:`~spiral_avoid.core.supervisor.RegularController` on the last
    LOCAL_POSITION_NED ``vz`` and ATTITUDE yaw: hold altitude and heading, the very law the
    supervisor flies before k_d, with the same parameters, see :func:`declare_regular_control`),
    so the handshake can complete. From the first fresh setpoint on it only forwards.

Handshake (each step logged)
    Once the link is up and there is something to stream: (arm if ``arm``), stream for 1.2 s,
    request OFFBOARD, wait for the COMMAND_ACK (re-sent up to 3 times), via
    :class:`~spiral_avoid.mavlink.client.OffboardHandshake`. A rejection or timeout is retried
    after ``handshake_retry_s``. If the vehicle leaves OFFBOARD later (failsafe HOLD) and
    ``reengage_offboard`` is set, the handshake runs again once fresh setpoints flow.

Telemetry in (stamps = ``time_boot_ms``, which the SITL sim sets to sim time)
    ATTITUDE -> ``/vehicle/attitude`` (``sensor_msgs/Imu``, frame ``base_link``): ``orientation`` =
    body FRD w.r.t. NED from ZYX roll/pitch/yaw, ``angular_velocity`` = body rates (rad/s),
    ``linear_acceleration_covariance[0] = -1`` (no acceleration data). LOCAL_POSITION_NED ->
    ``/vehicle/velocity`` (``geometry_msgs/TwistStamped``, frame ``ned``: ``linear`` = NED velocity
    m/s, ``angular`` = latest body rates) and ``/vehicle/pose`` (``geometry_msgs/PoseStamped``,
    frame ``ned``: position m, orientation from the latest ATTITUDE).

``/diagnostics``: link state (WAITING / CONNECTED / LOST), seconds since the last heartbeat, mode,
armed, handshake state, autopilot address, reconnections, and the forwarded / dropped counters.
On heartbeat loss (``link_timeout_s``) it reports LOST, keeps listening, and reports the
reconnection (also in the log).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any

from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.local_params import (
    LOCAL_SCHEMA,
    REGULAR_CONTROL,
    REGULAR_SUPERVISOR_KEYS,
    REGULAR_VPC_KEYS,
)
from spiral_avoid.core.params import COMMON, load_params
from spiral_avoid.core.supervisor import RegularController, SupervisorConfig
from spiral_avoid.mavlink.client import (
    ClientUpdate,
    HandshakeState,
    LinkState,
    OffboardClient,
    OffboardHandshake,
    SendResult,
)
from spiral_avoid.mavlink.codec import DEFAULT_THRUST_FULL_SCALE_N, Attitude, LocalPosition
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError, run_node, stamp_to_s
from spiral_avoid.nodes.conversions import (
    InputSpec,
    NodeHealth,
    declare_local_params,
    logger,
    now_s,
    quaternion_from_euler,
    time_msg,
)

NODE_NAME = "mavlink_bridge"
LOCAL = LOCAL_SCHEMA[NODE_NAME]
GAP_FILL_PERIODS = 1.5
"""The timer re-sends the latest setpoint only after this many control periods without a send."""


def declare_regular_control(node: Node, common: Mapping[str, Any]) -> SupervisorConfig:
    """Declare the regular-control constants on ``node`` and return the supervisor config they make.

    They are the ``resolution_supervisor`` keys (except lambda and epsilon) and the thrust and
    yaw-rate bounds of ``vpc_controller``, declared under the same names with the same descriptors
    and the package defaults, so the vehicle's own controller (simulator) and the bridge's pre-offboard
    stream run exactly the law the supervisor runs before k_d. ``common`` gives mass and gravity.
    """
    p = load_params()
    sup_d, vpc_d = p["resolution_supervisor"], p["vpc_controller"]
    sup_keys, vpc_keys = REGULAR_SUPERVISOR_KEYS, REGULAR_VPC_KEYS
    values = declare_local_params(
        node, REGULAR_CONTROL, {**{k: sup_d[k] for k in sup_keys}, **{k: vpc_d[k] for k in vpc_keys}}
    )
    if float(values["thrust_min_n"]) >= float(values["thrust_max_n"]):
        raise NodeConfigError(f"{node.get_name()}: 'thrust_min_n' must be < 'thrust_max_n'")
    sup = {**sup_d, **{k: common[k] for k in ("mass_kg", "gravity_mps2")}, **{k: values[k] for k in sup_keys}}
    vpc = {**vpc_d, **{k: values[k] for k in vpc_keys}}
    return SupervisorConfig.from_params(sup, vpc)


def bridge_param_defaults() -> dict[str, Any]:
    """Defaults of the bridge's parameters (specs in :mod:`spiral_avoid.core.local_params`; the common
    ``/**`` keys come from the params files)."""
    p = load_params()
    sup = p["resolution_supervisor"]
    period = float(sup["control_period_s"])
    return {
        **{key: sup[key] for key in COMMON},
        "listen_host": "127.0.0.1",
        "listen_port": 14540,
        "target_system": 1,
        "thrust_full_scale_n": DEFAULT_THRUST_FULL_SCALE_N,
        "max_command_age_s": 3.0 * period,
        "link_timeout_s": 3.0,
        "arm": True,
        "reengage_offboard": True,
        "handshake_retry_s": 2.0,
        "diagnostics_period_s": 1.0,
    }


def parse_setpoint(msg: JointState) -> tuple[float, float, float]:
    """SETPOINT -> ``(stamp s, thrust N, yaw rate rad/s)``; raises :class:`InvalidInputError` when malformed."""
    if list(msg.name[:2]) != list(topics.SETPOINT_NAMES) or len(msg.position) < 2:
        raise InvalidInputError(
            f"setpoint: expected names {list(topics.SETPOINT_NAMES)!r} with 2 positions, "
            f"got {list(msg.name)!r} / {len(msg.position)} positions"
        )
    thrust, yaw_rate = float(msg.position[0]), float(msg.position[1])
    if not (math.isfinite(thrust) and math.isfinite(yaw_rate)) or thrust < 0.0:
        raise InvalidInputError(f"setpoint: non-finite or negative values {thrust!r}, {yaw_rate!r}")
    return stamp_to_s(msg.header.stamp), thrust, yaw_rate


class MavlinkBridgeNode(Node):
    """The MAVLink bridge as a node; ``kwargs`` go to :class:`rclpy.node.Node` (context, overrides)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        p = declare_local_params(self, LOCAL, bridge_param_defaults())
        self.params = p
        self.period_s = float(p["control_period_s"])
        self.max_age_s = float(p["max_command_age_s"])
        self.arm = bool(p["arm"])
        self.reengage = bool(p["reengage_offboard"])
        self.retry_s = float(p["handshake_retry_s"])
        self.regular = RegularController(declare_regular_control(self, p))
        self._lock = threading.RLock()
        try:
            self.client = OffboardClient(
                int(p["listen_port"]),
                listen_host=str(p["listen_host"]),
                target_system=int(p["target_system"]),
                thrust_full_scale_n=float(p["thrust_full_scale_n"]),
                link_timeout_s=float(p["link_timeout_s"]),
                max_command_age_s=self.max_age_s,
                clock=lambda: now_s(self),
            )
        except OSError as exc:
            raise NodeConfigError(f"{NODE_NAME}: cannot bind {p['listen_host']}:{p['listen_port']}: {exc}") from exc
        self.latest: tuple[float, float, float] | None = None
        """The latest valid /setpoint/active: (stamp s, thrust N, yaw rate rad/s)."""
        self.forwarding = False
        """True from the first fresh /setpoint/active on (the bridge's own stream has ended)."""
        self.handshake: OffboardHandshake | None = None
        self.handshake_state = "IDLE"
        self.retry_at = -math.inf
        self.engaged = False
        self.last_sent_t = -math.inf
        self.link_losses = 0
        self.reconnects = 0
        self.last_attitude: Attitude | None = None
        self.last_position: LocalPosition | None = None
        self._last_mode: str | None = None

        self.health = NodeHealth(
            self,
            {
                "heartbeat": InputSpec(float(p["link_timeout_s"]), required=True),
                "attitude": InputSpec(0.5, required=True),
                "setpoint": InputSpec(self.max_age_s, required=False),
            },
            period_s=float(p["diagnostics_period_s"]),
        )
        self.attitude_pub = self.create_publisher(Imu, topics.ATTITUDE.name, topics.qos_for(topics.ATTITUDE))
        self.velocity_pub = self.create_publisher(TwistStamped, topics.VELOCITY.name, topics.qos_for(topics.VELOCITY))
        self.pose_pub = self.create_publisher(PoseStamped, topics.POSE.name, topics.qos_for(topics.POSE))
        self.create_subscription(JointState, topics.SETPOINT.name, self.on_setpoint, topics.qos_for(topics.SETPOINT))
        self.timer = self.create_timer(self.period_s, self.on_tick)
        self.loop_timing = self.health.time_loop(self.period_s)
        """Jitter of SET_ATTITUDE_TARGET as sent (the setpoint's instant, wall time of the send)."""
        self.status_timer = self.create_timer(0.25, self._refresh_status, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.health.info(listen_port=str(self.client.port))
        self._refresh_status()
        logger(self).info(
            f"listening for the autopilot on {p['listen_host']}:{self.client.port}; commands older "
            f"than {self.max_age_s * 1e3:.0f} ms are never forwarded"
        )
        self._stop = threading.Event()
        self._rx = threading.Thread(target=self._receive_loop, name="mavlink_bridge-rx", daemon=True)
        self._rx.start()

    # --- receiving -----------------------------------------------------------------------------------

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if not self.client.wait(0.1):
                    continue
                with self._lock:
                    update = self.client.poll(now_s(self))
                    self._handle_update(update)
            except Exception as exc:
                if self._stop.is_set() or not self.context.ok():
                    return
                self.health.drop("receive_error", f"MAVLink receive failed: {type(exc).__name__}: {exc}")
                time.sleep(0.01)

    def _handle_update(self, update: ClientUpdate) -> None:
        log = logger(self)
        now = now_s(self)
        for ev in update.link_events:
            if ev.state is LinkState.CONNECTED:
                if ev.previous is LinkState.LOST:
                    self.reconnects += 1
                    log.info(
                        f"autopilot link re-established at {self.client.autopilot_address} "
                        f"(reconnection {self.reconnects})"
                    )
                else:
                    log.info(f"autopilot heartbeat from {self.client.autopilot_address}: link CONNECTED")
            elif ev.state is LinkState.LOST:
                self.link_losses += 1
                age = ev.seconds_since_heartbeat or 0.0
                log.warning(f"autopilot link LOST: no heartbeat for {age:.1f} s; still listening")
                self._abort_handshake("link lost")
        for hb in update.heartbeats:
            self.health.seen("heartbeat", now)
            if self._last_mode == "OFFBOARD" and hb.mode != "OFFBOARD":
                self._left_offboard(now, hb.mode)
            self._last_mode = hb.mode
        for text in update.statustexts:
            log.info(f"autopilot: {text.text}")
            self.health.info(last_statustext=text.text)
            self.health.count("statustexts")
        for err in update.errors:
            self.health.reject("telemetry", f"{err.msg_type}: {err.reason}")
        for att in update.attitudes:
            self._publish_attitude(att)
        for pos in update.local_positions:
            self._publish_position(pos)

    def _publish_attitude(self, att: Attitude) -> None:
        self.last_attitude = att
        msg = Imu()
        msg.header.stamp = time_msg(att.time_boot_ms * 1e-3)
        msg.header.frame_id = "base_link"
        o = msg.orientation
        o.x, o.y, o.z, o.w = quaternion_from_euler(att.roll, att.pitch, att.yaw)
        w = msg.angular_velocity
        w.x, w.y, w.z = float(att.rollspeed), float(att.pitchspeed), float(att.yawspeed)
        msg.linear_acceleration_covariance[0] = -1.0
        self.attitude_pub.publish(msg)
        self.health.count("telemetry_attitude")
        self.health.seen("attitude", now_s(self))

    def _publish_position(self, pos: LocalPosition) -> None:
        self.last_position = pos
        stamp = time_msg(pos.time_boot_ms * 1e-3)
        tw = TwistStamped()
        tw.header.stamp = stamp
        tw.header.frame_id = "ned"
        tw.twist.linear.x, tw.twist.linear.y, tw.twist.linear.z = float(pos.vx), float(pos.vy), float(pos.vz)
        att = self.last_attitude
        if att is not None:
            tw.twist.angular.x, tw.twist.angular.y, tw.twist.angular.z = (
                float(att.rollspeed),
                float(att.pitchspeed),
                float(att.yawspeed),
            )
        self.velocity_pub.publish(tw)
        pose = PoseStamped()
        pose.header.stamp = stamp
        pose.header.frame_id = "ned"
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = float(pos.x), float(pos.y), float(pos.z)
        o = pose.pose.orientation
        if att is not None:
            o.x, o.y, o.z, o.w = quaternion_from_euler(att.roll, att.pitch, att.yaw)
        else:
            o.w = 1.0
        self.pose_pub.publish(pose)
        self.health.count("telemetry_position")

    # --- setpoints ---------------------------------------------------------------------------------

    def on_setpoint(self, msg: JointState) -> None:
        """Forward a fresh setpoint at once; drop (and count) a stale or malformed one."""
        try:
            sp = parse_setpoint(msg)
        except InvalidInputError as exc:
            self.health.reject("setpoint", str(exc))
            return
        with self._lock:
            now = now_s(self)
            if not self._fresh(sp[0], now, count=True):
                return
            if not self.forwarding:
                logger(self).info(
                    f"first /setpoint/active at t={sp[0]:.3f} s: forwarding it from now on "
                    "(own regular-control stream ends)"
                )
                self.forwarding = True
            self.latest = sp
            self.health.seen("setpoint", sp[0])
            self._send(now, sp[0], sp[1], sp[2])

    def _fresh(self, stamp: float, now: float, *, count: bool) -> bool:
        age = now - stamp
        if age > self.max_age_s:
            if count:
                self.health.drop(
                    "stale_setpoints",
                    f"setpoint stamped {stamp:.3f} s is {age * 1e3:.0f} ms old "
                    f"(limit {self.max_age_s * 1e3:.0f} ms): not forwarded",
                )
            return False
        if age < -self.max_age_s:
            if count:
                self.health.drop(
                    "future_setpoints",
                    f"setpoint stamped {stamp:.3f} s is {-age * 1e3:.0f} ms ahead "
                    f"of the node clock ({now:.3f} s): not forwarded",
                )
            return False
        return True

    def _send(self, now: float, stamp: float, thrust: float, yaw_rate: float) -> None:
        """Send one setpoint (stepping the handshake when it runs); ``stamp`` is already checked fresh."""
        if self.client.autopilot_address is None:
            self.health.count("dropped_no_link")
            return
        if self.handshake is not None:
            status = self.handshake.step(now, thrust, yaw_rate)  # sends the setpoint too
            result = SendResult.SENT
            self._on_handshake(now, status.state, status.result, status.reason, status.attempts)
        else:
            result = self.client.send_setpoint(thrust, yaw_rate, stamp, now)
        if result is SendResult.SENT:
            self.last_sent_t = now
            self.loop_timing.tick(stamp, time.monotonic())
            self.health.count("setpoints_forwarded" if self.forwarding else "setpoints_own_stream")
        else:
            self.health.count(f"send_{result.value.lower()}")

    # --- the control-rate tick -----------------------------------------------------------------------

    def on_tick(self) -> None:
        """Link supervision, handshake start/retry, own stream before the first setpoint, gap fill."""
        try:
            with self._lock:
                now = now_s(self)
                self._handle_update(self.client.poll(now))
                self._maybe_start_handshake(now)
                if not self.forwarding:
                    pos, att = self.last_position, self.last_attitude
                    if pos is not None and self.client.link_status(now).state is LinkState.CONNECTED:
                        thrust, yaw_rate = self.regular.command(
                            float(pos.vz), None if att is None else att.yaw, self.period_s
                        )
                        self._send(now, now, thrust, yaw_rate)
                elif (
                    now - self.last_sent_t >= GAP_FILL_PERIODS * self.period_s
                    and self.latest is not None
                    and self._fresh(self.latest[0], now, count=False)
                ):
                    self.health.count("setpoints_gap_filled")
                    self._send(now, *self.latest)
        except Exception as exc:  # the bridge must survive anything
            self.health.drop("internal_error", f"bridge tick failed: {type(exc).__name__}: {exc}")

    def _setpoints_flowing(self, now: float) -> bool:
        if not self.forwarding:
            return self.last_position is not None
        return self.latest is not None and self._fresh(self.latest[0], now, count=False)

    def _maybe_start_handshake(self, now: float) -> None:
        if self.handshake is not None or self.engaged or now < self.retry_at:
            return
        if self.client.link_status(now).state is not LinkState.CONNECTED or not self._setpoints_flowing(now):
            return
        if self.client.mode == "OFFBOARD" and (self.client.armed or not self.arm):
            self.engaged = True
            self.handshake_state = HandshakeState.ACCEPTED.value
            return
        self.handshake = OffboardHandshake(self.client, arm=self.arm and not self.client.armed)
        self.handshake_state = self.handshake.status.state.value
        logger(self).info(
            f"offboard handshake: {'arming, then ' if self.handshake.arm else ''}streaming setpoints "
            f"for {self.handshake.stream_s:g} s before requesting OFFBOARD (autopilot in "
            f"{self.client.mode}, {'armed' if self.client.armed else 'disarmed'})"
        )

    def _on_handshake(
        self, now: float, state: HandshakeState, result: int | None, reason: str | None, attempts: int
    ) -> None:
        if state.value != self.handshake_state:
            log = logger(self)
            if state is HandshakeState.STREAMING and self.handshake_state == HandshakeState.ARMING.value:
                log.info("offboard handshake: armed")
            elif state is HandshakeState.REQUESTED:
                log.info(f"offboard handshake: OFFBOARD requested (attempt {attempts})")
            elif state is HandshakeState.ACCEPTED:
                log.info("offboard handshake: OFFBOARD accepted")
            elif state in (HandshakeState.REJECTED, HandshakeState.TIMEOUT):
                log.warning(
                    f"offboard handshake {state.value} (MAV_RESULT {result}, attempts {attempts}"
                    + (f", autopilot: {reason}" if reason else "")
                    + f"); retrying in {self.retry_s:g} s"
                )
            self.handshake_state = state.value
            self.health.info(handshake=state.value)
        if state is HandshakeState.ACCEPTED:
            self.handshake = None
            self.engaged = True
        elif state.done:
            self.handshake = None
            self.retry_at = now + self.retry_s
            self.health.count("handshake_failures")

    def _abort_handshake(self, why: str) -> None:
        if self.handshake is not None:
            logger(self).warning(f"offboard handshake abandoned: {why}")
            self.handshake = None
        self.handshake_state = "IDLE"
        self.engaged = False

    def _left_offboard(self, now: float, mode: str | None) -> None:
        """The autopilot's heartbeat went from OFFBOARD to ``mode`` (failsafe, or someone switched)."""
        logger(self).warning(
            f"vehicle left OFFBOARD (now {mode})"
            + ("; will request OFFBOARD again once setpoints are fresh" if self.reengage else "")
        )
        self.engaged = False
        self.handshake = None
        self.handshake_state = "LEFT_OFFBOARD"
        self.health.count("offboard_exits")
        self.retry_at = now + self.retry_s if self.reengage else math.inf

    # --- diagnostics -------------------------------------------------------------------------------

    def _refresh_status(self) -> None:
        with self._lock:
            now = now_s(self)
            ls = self.client.link_status(now)
            addr = ls.autopilot_address
            st = self.client.stats
            age = ls.seconds_since_heartbeat
            self.health.info(
                link_state=ls.state.value,
                seconds_since_heartbeat="" if age is None else f"{age:.3f}",
                autopilot_address="" if addr is None else f"{addr[0]}:{addr[1]}",
                mode=self.client.mode or "",
                armed="" if self.client.armed is None else str(self.client.armed).lower(),
                handshake=self.handshake_state,
                offboard_engaged=str(self.engaged).lower(),
                forwarding=str(self.forwarding).lower(),
                link_losses=str(self.link_losses),
                reconnects=str(self.reconnects),
                mavlink_sent=str(st.sent),
                mavlink_dropped_stale=str(st.dropped_stale),
                mavlink_rx_messages=str(st.rx_messages),
                mavlink_decode_errors=str(st.decode.errors),
            )

    # --- lifetime ----------------------------------------------------------------------------------

    def destroy_node(self) -> None:
        """Stop the receive thread, close the socket, destroy the node."""
        self._stop.set()
        if self._rx.is_alive() and threading.current_thread() is not self._rx:
            self._rx.join(timeout=2.0)
        with self._lock:
            self.client.close()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid mavlink_bridge``."""
    return run_node(MavlinkBridgeNode, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
