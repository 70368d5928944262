"""``mavlink_bridge``: the active setpoint to the autopilot over MAVLink, the autopilot's telemetry to ROS.

Link: an :class:`~spiral_avoid.mavlink.client.OffboardClient` listens on ``listen_host:listen_port``
(PX4 SITL's offboard remote, 14540) and talks to the first autopilot that heartbeats there, and only
to it (see "Trusted traffic"). Its clock
is the node clock, i.e. sim time under ``use_sim_time``, the autopilot's own time base in the
SITL graph. A receive thread blocks on the socket and turns each datagram into ROS messages at
once; the control-rate timer (``control_period_s`` on the node clock) supervises the link and the
offboard handshake.

Setpoints out (``/setpoint/active`` -> ``SET_ATTITUDE_TARGET``, type mask 3: attitude + body yaw
rate + normalised thrust ``F / thrust_full_scale_n``, what stock PX4 offboard and ArduPilot GUIDED fly,
see :mod:`spiral_avoid.mavlink.encoder`)
    Roll and pitch are the velocity-holding loop's (:class:`~spiral_avoid.core.velocity_hold.VelocityHold`,
    the plant's law and gains ``velocity_kp_per_s``, ``velocity_ki_per_s2``, ``max_tilt_rad``), run
    here on the autopilot's LOCAL_POSITION_NED velocity and ATTITUDE yaw at every send, restarted
    bumplessly from the flown attitude while the autopilot is not in OFFBOARD; the quaternion's yaw
    is the current yaw advanced by one control period at the commanded rate (PX4 tracks ``q_d`` with
    ``body_yaw_rate`` as feed-forward). Without telemetry younger than ``telemetry_max_age_s`` (on
    the node clock and on the monotonic clock both: a sim clock run faster than real time, or frozen,
    does not age it) no setpoint is sent (``dropped_no_telemetry``).
    Each ``/setpoint/active`` (``sensor_msgs/JointState`` [thrust N, yaw_rate rad/s]) is sent the
    moment it arrives, unless its stamp is more than ``max_command_age_s`` (default 3 control
    periods) older than the node clock, or that much in the future: such a command is dropped and
    counted (``dropped_stale_setpoints``, ``dropped_future_setpoints``), never forwarded. If a
    control period and a half passes without a send, the timer re-sends the latest setpoint while
    it is still younger than ``max_command_age_s`` (it fills one lost message, it cannot keep a
    dead controller alive). When the supervisor stops, the stream stops and the autopilot's
    COM_OF_LOSS_T failsafe takes over.

Avoidance reports (``/supervisor/mode`` and ``/avoidance/decision`` in, behind input gates)
    While the supervisor avoids, a COLLISION (247) goes to the autopilot at once and every second,
    and a STATUSTEXT names the decision ("Avoiding: above/convergent | danger/convergent"); at the end one
    COLLISION with threat NONE and "Traffic avoided, regular flight"
    (:class:`~spiral_avoid.mavlink.avoidance_report.AvoidanceReporter`). The autopilot routes them
    to the ground station (PX4 with ``MAV_0_FORWARD``; the simulator does). Counters
    ``collision_reports``, ``status_reports``.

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
    after ``handshake_retry_s``. Every retry deadline (``handshake_retry_s``, the ACK timeout) runs
    on the monotonic clock, not the node clock: a sim clock that froze during a stall and then
    jumps cannot make a retry due at once.

Who flies: the pilot wins (PX4 semantics)
    PX4 keeps the mode the user (pilot, ground station, offboard API) last selected as its
    *user intended mode*; a failsafe only overrides what flies, and any user mode change takes over
    (commander ``failsafe/failsafe.cpp``: ``checkModeFallback`` / ``fromOffboardLossActParam``,
    and the mode fallback is added with ``allowUserTakeover(UserTakeoverAllowed::Always)``). The
    bridge follows the same ownership rule. It engages OFFBOARD once at start-up, and again only
    after *its own* failsafe: the vehicle left OFFBOARD while the autopilot reports a failsafe
    (HEARTBEAT ``system_status`` MAV_STATE_CRITICAL, PX4 ``mavlink/streams/HEARTBEAT.hpp``)
    and the bridge itself saw the cause, i.e. the link was LOST since it engaged, or its own
    setpoint stream had stopped for longer than ``max_command_age_s`` (within the last
    ``link_timeout_s``). Then, with ``reengage_offboard`` set, it runs the handshake again once fresh
    setpoints flow and ``handshake_retry_s`` (monotonic) has passed since the exit was seen. Any other
    exit from OFFBOARD (POSCTL or HOLD set by a pilot or ground station while the link and the
    stream were healthy), any mode change between other modes, and any disarm make it *yield*: it
    never requests OFFBOARD (nor arms) again by itself, logs why and reports ``authority = PILOT``
    with ``yield_reason`` on ``/diagnostics`` (counters ``pilot_mode_changes``,
    ``external_disarms``). It keeps forwarding setpoints (PX4 ignores them outside OFFBOARD), so
    the pilot can hand control back by selecting OFFBOARD on an armed vehicle: the bridge then
    reports ``authority = OFFBOARD`` again.

Supervisor death: the bridge lets the autopilot fail safe
    When ``/setpoint/active`` goes silent (the supervisor died or hung) the bridge stops streaming
    as soon as its latest setpoint is older than ``max_command_age_s`` (3 control periods): it never
    repeats a setpoint beyond that and never substitutes one of its own after the first forwarded
    one. The autopilot's offboard-loss failsafe (COM_OF_LOSS_T, then HOLD) takes over. The stop
    and the resumption are logged and reported (``setpoint_stream``, counter
    ``setpoint_input_stalls``); when the supervisor comes back, the stop counts as the bridge's own
    failsafe, so OFFBOARD is re-engaged as above.

Trusted traffic
    Only the autopilot learned from its first heartbeat (address, sysid ``target_system``, compid)
    is listened to; see :mod:`spiral_avoid.mavlink.client` for the rules and for re-learning after
    an autopilot restart (only once the link is LOST, never from another sysid/compid). Everything
    else is dropped and counted (``rejected_mavlink_<reason>`` on ``/diagnostics``: foreign_system,
    foreign_component, foreign_address, malformed; ``rejected_telemetry`` for the autopilot's own
    invalid values; ``mavlink_before_peer`` and ``mavlink_acks_for_others`` for harmless traffic), and
    logged at most once a second per reason with the number of suppressed lines.

MAVLink 2 signing (``signing_key_file``: 32 raw bytes or 64 hex digits; "" = unsigned)
    With a key every frame the bridge sends is signed (link id ``signing_link_id``, default 1) and only
    correctly signed frames with a fresh timestamp are decoded at all, so neither the learned
    autopilot nor any telemetry can come from a sender without the key, and the link never falls
    back to unsigned. ``signing_timestamp_file`` (required with a key) keeps the timestamps across
    restarts: a restarted bridge refuses frames it accepted before and never signs below what it
    signed. Refused frames are counted (``rejected_mavlink_signature``, and by kind
    ``mavlink_unsigned_rejected``, ``mavlink_bad_signature``, ``mavlink_replayed``, ``mavlink_too_old``
    next to ``mavlink_signed``) and logged at most once a second. A bad key or timestamp file stops the
    node before it binds its port (one line, exit status 2).

Telemetry in (stamps = ``time_boot_ms``, which the SITL sim sets to sim time)
    ATTITUDE -> ``/vehicle/attitude`` (``sensor_msgs/Imu``, frame ``base_link_frd``): ``orientation`` =
    body FRD w.r.t. NED from ZYX roll/pitch/yaw, ``angular_velocity`` = body rates (rad/s),
    ``linear_acceleration_covariance[0] = -1`` (no acceleration data). LOCAL_POSITION_NED ->
    ``/vehicle/velocity`` (``geometry_msgs/TwistStamped``, frame ``odom_ned``: ``linear`` = NED velocity
    m/s, ``angular`` = latest body rates) and ``/vehicle/pose`` (``geometry_msgs/PoseStamped``,
    frame ``odom_ned``: position m, orientation from the latest ATTITUDE).

``/diagnostics``: link state (WAITING / CONNECTED / LOST), seconds since the last heartbeat, mode,
armed, handshake state, authority (STARTING / OFFBOARD / FAILSAFE / PILOT) and why it yielded,
autopilot address and ids, reconnections, and the forwarded / dropped / rejected counters. On
heartbeat loss (``link_timeout_s``) it reports LOST, keeps listening, and reports the reconnection
(also in the log).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Mapping
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import String

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.geometry import quaternion_from_euler
from spiral_avoid.core.local_params import (
    LOCAL_SCHEMA,
    REGULAR_CONTROL,
    REGULAR_SUPERVISOR_KEYS,
    REGULAR_VPC_KEYS,
    SIGNING_LINK_IDS,
)
from spiral_avoid.core.params import COMMON, load_params
from spiral_avoid.core.supervisor import RegularController, SupervisorConfig
from spiral_avoid.core.velocity_hold import VELOCITY_HOLD_KEYS, VelocityHold, VelocityHoldConfig
from spiral_avoid.mavlink.avoidance_report import AvoidanceReporter, CollisionReport, TextReport
from spiral_avoid.mavlink.client import (
    ClientUpdate,
    HandshakeState,
    LinkState,
    OffboardClient,
    OffboardHandshake,
    RateLimitedLog,
    Reject,
    SendResult,
)
from spiral_avoid.mavlink.constants import DEFAULT_THRUST_FULL_SCALE_N, MAV_STATE_CRITICAL
from spiral_avoid.mavlink.records import Attitude, Heartbeat, LocalPosition
from spiral_avoid.mavlink.signing import SigningConfig, config_from_params
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError, run_node, stamp_to_s
from spiral_avoid.nodes.health import InputSpec, NodeHealth, logger
from spiral_avoid.nodes.input_gate import GatedCallbackGroup, gated_subscription
from spiral_avoid.nodes.node_params import declare_local_params
from spiral_avoid.nodes.stamps import now_s, time_msg

NODE_NAME = "mavlink_bridge"
LOCAL = LOCAL_SCHEMA[NODE_NAME]
GAP_FILL_PERIODS = 1.5
"""The timer re-sends the latest setpoint only after this many control periods without a send."""
RX_BATCH = 64
"""Datagrams the receive thread handles per hold of the node lock, so a flood cannot starve the setpoint path."""
REJECT_LOG_PERIOD_S = 1.0
"""At most one log line per rejection reason this often (monotonic), with the count of suppressed ones."""

NOTED_REJECTIONS = {Reject.ACK_FOR_OTHER: "mavlink_acks_for_others", Reject.BEFORE_PEER: "mavlink_before_peer"}
"""Client rejections that are normal traffic: counted under these names and logged at info, not as
``rejected_*`` (which turn the status to WARN). An ACK the autopilot addressed to a ground station, and
telemetry that arrives before the autopilot's first heartbeat when the bridge starts after it."""

STARTING, OFFBOARD, FAILSAFE, PILOT = "STARTING", "OFFBOARD", "FAILSAFE", "PILOT"
"""Who flies, as reported in ``authority``: before the first engagement, the bridge (OFFBOARD), the
autopilot's failsafe after the bridge's own link loss or stall (re-engaged with ``reengage_offboard``),
the pilot or ground station (the bridge has yielded)."""


def mode_name(hb: Heartbeat) -> str:
    """The heartbeat's mode for logs: the PX4 name, or main/sub mode numbers."""
    return hb.mode if hb.mode is not None else f"custom {hb.main_mode}/{hb.sub_mode}"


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
        **{key: p["quadrotor_sim"][key] for key in VELOCITY_HOLD_KEYS},
        "telemetry_max_age_s": 0.5,
        "signing_key_file": "",
        "signing_link_id": SIGNING_LINK_IDS[NODE_NAME],
        "signing_timestamp_file": "",
        "diagnostics_period_s": 1.0,
    }


def bridge_signing(p: Mapping[str, Any]) -> SigningConfig | None:
    """The link's signing config from the parameters (None = unsigned); NodeConfigError naming the parameter."""
    try:
        return config_from_params(
            str(p["signing_key_file"]), int(p["signing_link_id"]), str(p["signing_timestamp_file"]), node=NODE_NAME
        )
    except ParameterError as exc:
        raise NodeConfigError(str(exc)) from exc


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

    def __init__(self, **kwargs: Any) -> None:  # noqa: PLR0915 (over the size limits: to be split)
        super().__init__(NODE_NAME, **kwargs)
        p = declare_local_params(self, LOCAL, bridge_param_defaults())
        self.params = p
        self.period_s = float(p["control_period_s"])
        self.max_age_s = float(p["max_command_age_s"])
        self.arm = bool(p["arm"])
        self.reengage = bool(p["reengage_offboard"])
        self.retry_s = float(p["handshake_retry_s"])
        self.link_timeout_s = float(p["link_timeout_s"])
        self.stall_s = max(self.max_age_s, GAP_FILL_PERIODS * self.period_s)
        """A gap in our own setpoint stream longer than this (node or monotonic clock) is a stall."""
        self.regular = RegularController(declare_regular_control(self, p))
        self.velocity_hold = VelocityHold(VelocityHoldConfig.from_params(p))
        """Roll and pitch of every setpoint: the vehicle's velocity loop, flown here (stock autopilots
        take an attitude setpoint; see :mod:`spiral_avoid.core.velocity_hold`)."""
        self.telemetry_max_age_s = float(p["telemetry_max_age_s"])
        self.last_attitude_t = self.last_attitude_mono = -math.inf
        self.last_position_t = self.last_position_mono = -math.inf
        self.last_hold_t = -math.inf
        self._lock = threading.RLock()
        self.signing = bridge_signing(p)
        try:
            self.client = OffboardClient(
                int(p["listen_port"]),
                listen_host=str(p["listen_host"]),
                target_system=int(p["target_system"]),
                thrust_full_scale_n=float(p["thrust_full_scale_n"]),
                link_timeout_s=float(p["link_timeout_s"]),
                max_command_age_s=self.max_age_s,
                clock=lambda: now_s(self),
                signing=self.signing,
            )
        except OSError as exc:
            raise NodeConfigError(f"{NODE_NAME}: cannot bind {p['listen_host']}:{p['listen_port']}: {exc}") from exc
        except ParameterError as exc:  # the timestamp file cannot be written or is in use
            raise NodeConfigError(f"{NODE_NAME}: {exc}") from exc
        self.latest: tuple[float, float, float] | None = None
        """The latest valid /setpoint/active: (stamp s, thrust N, yaw rate rad/s)."""
        self.forwarding = False
        """True from the first fresh /setpoint/active on (the bridge's own stream has ended)."""
        self.handshake: OffboardHandshake | None = None
        self.handshake_state = "IDLE"
        self.retry_at = -math.inf
        """Monotonic time (s) before which no handshake starts."""
        self.engaged = False
        self.authority = STARTING
        self.yield_reason = ""
        self.link_lost_while_engaged = False
        self.last_sent_t = -math.inf
        self.last_sent_mono = -math.inf
        self.stall_end_mono = -math.inf
        """Monotonic time the last stall of our own stream ended (the first send after it)."""
        self.input_stalled = False
        self.link_losses = 0
        self.reconnects = 0
        self.last_attitude: Attitude | None = None
        self.last_position: LocalPosition | None = None
        self._last_hb: Heartbeat | None = None
        self._reject_log = RateLimitedLog(lambda text: logger(self).warning(text), REJECT_LOG_PERIOD_S)
        self._note_log = RateLimitedLog(lambda text: logger(self).info(text), REJECT_LOG_PERIOD_S)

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
        # Behind a gate (frame_id vpc/regular, 120 Hz): a rogue or runaway publisher cannot make the
        # bridge flood the autopilot with setpoints.
        self.setpoint_sub = gated_subscription(
            self, self.health, GatedCallbackGroup(), "setpoint", topics.SETPOINT, JointState, self.on_setpoint
        )
        self.reporter = AvoidanceReporter()
        """COLLISION and STATUSTEXT reports of the avoidance (routed by the autopilot to the ground station)."""
        report_group = GatedCallbackGroup()
        self.decision_sub = gated_subscription(
            self, self.health, report_group, "decision", topics.DECISION, DiagnosticStatus, self.on_decision
        )
        self.mode_sub = gated_subscription(self, self.health, report_group, "mode", topics.MODE, String, self.on_mode)
        self.timer = self.create_timer(self.period_s, self.on_tick)
        self.loop_timing = self.health.time_loop(self.period_s)
        """Jitter of SET_ATTITUDE_TARGET as sent (the setpoint's instant, wall time of the send)."""
        self.status_timer = self.create_timer(0.25, self._refresh_status, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.health.info(listen_port=str(self.client.port), mavlink_signing="on" if self.client.signed else "off")
        self._refresh_status()
        logger(self).info(
            f"listening for the autopilot on {p['listen_host']}:{self.client.port}; commands older "
            f"than {self.max_age_s * 1e3:.0f} ms are never forwarded"
            + (
                f"; MAVLink 2 signing on (link id {self.signing.link_id}, timestamps in "
                f"{self.signing.timestamp_file}): only frames signed with the key are used"
                if self.signing is not None
                else ""
            )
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
                with self._lock:  # released between batches: setpoints get through a flood
                    update = self.client.poll(now_s(self), max_datagrams=RX_BATCH)
                    self._handle_update(update)
            except Exception as exc:
                if self._stop.is_set() or not self.context.ok():
                    return
                self.health.drop("receive_error", f"MAVLink receive failed: {type(exc).__name__}: {exc}")
                time.sleep(0.01)

    def _handle_update(self, update: ClientUpdate) -> None:
        log = logger(self)
        now = now_s(self)
        if update.learned is not None:
            log.info(f"autopilot {update.learned}: the only peer trusted from now on")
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
                if self.engaged or self.authority == OFFBOARD:
                    self.link_lost_while_engaged = True
                age = ev.seconds_since_heartbeat or 0.0
                log.warning(f"autopilot link LOST: no heartbeat for {age:.1f} s; still listening")
                self._abort_handshake("link lost")
        for hb in update.heartbeats:
            self.health.seen("heartbeat", now)
            self._on_heartbeat(hb)
        for text in update.statustexts:
            log.info(f"autopilot: {text.text}")
            self.health.info(last_statustext=text.text)
            self.health.count("statustexts")
        for reason, n in update.rejections.items():
            self._count_rejection(reason, n, update.rejection_samples.get(reason, ""))
        for att in update.attitudes:
            self._publish_attitude(att)
        for pos in update.local_positions:
            self._publish_position(pos)

    def _count_rejection(self, reason: str, n: int, sample: str) -> None:
        """Count MAVLink traffic the client did not use; log it at most once a second per reason."""
        note = NOTED_REJECTIONS.get(reason)
        if note is not None:  # normal traffic (a GCS's ACK, telemetry just before the first heartbeat)
            self.health.count(note, n)
            self._note_log(reason, f"MAVLink traffic not used ({reason}), e.g. {sample}", n)
            return
        key = "rejected_telemetry" if reason == Reject.INVALID else f"rejected_mavlink_{reason}"
        self.health.count(key, n)
        self._reject_log(reason, f"MAVLink traffic ignored ({reason}), e.g. {sample}", n)

    def _publish_attitude(self, att: Attitude) -> None:
        self.last_attitude = att
        self.last_attitude_t, self.last_attitude_mono = now_s(self), time.monotonic()
        msg = Imu()
        msg.header.stamp = time_msg(att.time_boot_ms * 1e-3)
        msg.header.frame_id = topics.BODY_FRAME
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
        self.last_position_t, self.last_position_mono = now_s(self), time.monotonic()
        stamp = time_msg(pos.time_boot_ms * 1e-3)
        tw = TwistStamped()
        tw.header.stamp = stamp
        tw.header.frame_id = topics.WORLD_FRAME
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
        pose.header.frame_id = topics.WORLD_FRAME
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
            self._note_input(fresh=True)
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

    def _attitude_setpoint(self, now: float, yaw_rate: float) -> tuple[float, float, float] | None:
        """``(roll, pitch, yaw)`` rad for a setpoint sent now: the velocity hold on the latest
        LOCAL_POSITION_NED velocity and ATTITUDE yaw, and the yaw the heading reaches by the next
        setpoint at ``yaw_rate``. None when that telemetry is missing or older than
        ``telemetry_max_age_s``: an attitude setpoint would then be a guess, so none is sent and the
        autopilot's offboard-loss failsafe takes over if it lasts.

        Outside OFFBOARD the hold restarts from the attitude flown (bumpless): it takes over from the
        autopilot's own velocity loop without a jump when OFFBOARD engages."""
        att, pos = self.last_attitude, self.last_position
        age = now - min(self.last_attitude_t, self.last_position_t)
        wall_age = time.monotonic() - min(self.last_attitude_mono, self.last_position_mono)
        if att is None or pos is None or min(age, wall_age) > self.telemetry_max_age_s:
            return None  # old on the node clock and on the wall clock alike (a sim run fast or frozen is not)
        hold = self.velocity_hold
        vn, ve, yaw = float(pos.vx), float(pos.vy), float(att.yaw)
        if self.client.mode != "OFFBOARD" or not hold.engaged:
            hold.engage(vn, ve, yaw, float(att.roll), float(att.pitch))
            self.last_hold_t = now  # dt 0: this command is exactly the attitude flown
        dt = min(max(now - self.last_hold_t, 0.0), 3.0 * self.period_s)
        self.last_hold_t = now
        roll, pitch = hold.command(vn, ve, yaw, dt)
        return roll, pitch, wrap(yaw + yaw_rate * self.period_s)

    def _send(self, now: float, stamp: float, thrust: float, yaw_rate: float) -> None:
        """Send one setpoint (stepping the handshake when it runs); ``stamp`` is already checked fresh."""
        if self.client.autopilot_address is None:
            self.health.count("dropped_no_link")
            return
        attitude = self._attitude_setpoint(now, yaw_rate)
        if attitude is None:
            self.health.drop(
                "no_telemetry",
                f"no ATTITUDE/LOCAL_POSITION_NED younger than {self.telemetry_max_age_s:g} s: setpoint not sent "
                "(its roll and pitch would be a guess)",
            )
            return
        if self.handshake is not None:
            status = self.handshake.step(now, thrust, yaw_rate, attitude)  # sends the setpoint too
            result = SendResult.SENT
            self._on_handshake(now, status.state, status.result, status.reason, status.attempts)
        else:
            result = self.client.send_setpoint(thrust, yaw_rate, stamp, now, attitude=attitude)
        if result is SendResult.SENT:
            mono = time.monotonic()
            if math.isfinite(self.last_sent_mono) and self._send_gap(now, mono) > self.stall_s:
                self.stall_end_mono = mono
            self.last_sent_t, self.last_sent_mono = now, mono
            self.loop_timing.tick(stamp, mono)
            self.health.count("setpoints_forwarded" if self.forwarding else "setpoints_own_stream")
        else:
            self.health.count(f"send_{result.value.lower()}")

    # --- avoidance reports -----------------------------------------------------------------------------

    def on_decision(self, msg: DiagnosticStatus) -> None:
        values = {kv.key: kv.value for kv in msg.values}
        with self._lock:
            self.reporter.on_decision(values.get("colatitude_branch", "?")[:32], values.get("azimuth_branch", "?")[:32])

    def on_mode(self, msg: String) -> None:
        with self._lock:
            self.reporter.on_mode(str(msg.data), now_s(self))

    def _send_reports(self, now: float) -> None:
        reports = self.reporter.due(now)
        for i, report in enumerate(reports):
            if isinstance(report, CollisionReport):
                result = self.client.send_collision(
                    threat_id=report.threat_id, action=report.action, threat_level=report.threat_level
                )
                kind = "collision_reports"
            else:
                result = self.client.send_statustext(report.severity, report.text)
                kind = "status_reports"
            if result is SendResult.NO_LINK:  # kept, in order, for when the link is back
                self.health.count(f"{kind}_held", len(reports) - i)
                self.reporter.retry(reports[i:])
                return
            self.health.count(kind if result is SendResult.SENT else f"{kind}_unsent")
            if isinstance(report, TextReport):
                logger(self).info(f"reported to the autopilot: {report.text}")

    # --- the control-rate tick -----------------------------------------------------------------------

    def on_tick(self) -> None:
        """Link supervision, handshake start/retry, own stream before the first setpoint, gap fill."""
        try:
            with self._lock:
                now = now_s(self)
                self._handle_update(self.client.poll(now, max_datagrams=RX_BATCH))
                self._send_reports(now)
                self._maybe_start_handshake(now)
                if not self.forwarding:
                    pos, att = self.last_position, self.last_attitude
                    if pos is not None and self.client.link_status(now).state is LinkState.CONNECTED:
                        thrust, yaw_rate = self.regular.command(
                            float(pos.vz), None if att is None else att.yaw, self.period_s
                        )
                        self._send(now, now, thrust, yaw_rate)
                else:
                    latest = self.latest
                    fresh = latest is not None and self._fresh(latest[0], now, count=False)
                    self._note_input(fresh=fresh)
                    if latest is not None and fresh and now - self.last_sent_t >= GAP_FILL_PERIODS * self.period_s:
                        self.health.count("setpoints_gap_filled")
                        self._send(now, *latest)
        except Exception as exc:  # the bridge must survive anything
            self.health.drop("internal_error", f"bridge tick failed: {type(exc).__name__}: {exc}")

    def _note_input(self, *, fresh: bool) -> None:
        """Log (once per transition) that the forwarded input went stale, so the stream stopped, or came back."""
        if fresh == (not self.input_stalled):
            return
        self.input_stalled = not fresh
        log = logger(self)
        if self.input_stalled:
            self.health.count("setpoint_input_stalls")
            log.warning(
                f"no fresh /setpoint/active for {self.max_age_s * 1e3:.0f} ms: setpoint stream to the "
                "autopilot stopped; its offboard-loss failsafe takes over"
            )
        else:
            log.info("/setpoint/active fresh again: forwarding resumed")

    def _send_gap(self, now: float, mono: float) -> float:
        """Time (s) since our last setpoint went out, the longer of the node-clock and monotonic gaps."""
        return max(now - self.last_sent_t, mono - self.last_sent_mono)

    def _setpoints_flowing(self, now: float) -> bool:
        if not self.forwarding:
            return self.last_position is not None
        return self.latest is not None and self._fresh(self.latest[0], now, count=False)

    def _maybe_start_handshake(self, now: float) -> None:
        if self.handshake is not None or self.engaged:
            return
        connected = self.client.link_status(now).state is LinkState.CONNECTED
        if connected and self.client.mode == "OFFBOARD" and (self.client.armed or not self.arm):
            self._engage()
            return
        if self.authority == PILOT or (self.authority == FAILSAFE and not self.reengage):
            return
        if time.monotonic() < self.retry_at or not connected or not self._setpoints_flowing(now):
            return
        # Arming belongs to the first engagement only: after a failsafe the vehicle is still armed
        # (a disarm makes the bridge yield).
        arm = self.arm and self.authority == STARTING and not self.client.armed
        self.handshake = OffboardHandshake(self.client, arm=arm)
        self.handshake_state = self.handshake.status.state.value
        logger(self).info(
            f"offboard handshake{' after our failsafe' if self.authority == FAILSAFE else ''}: "
            f"{'arming, then ' if self.handshake.arm else ''}streaming setpoints for "
            f"{self.handshake.stream_s:g} s before requesting OFFBOARD (autopilot in "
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
            self._engage()
        elif state.done:
            self.handshake = None
            self.retry_at = time.monotonic() + self.retry_s
            self.health.count("handshake_failures")

    def _engage(self) -> None:
        """The vehicle is in OFFBOARD (armed): the bridge flies, whoever selected the mode."""
        if self.authority == PILOT:
            logger(self).info("OFFBOARD selected again on the vehicle: the bridge has control again")
        self.engaged = True
        self.authority = OFFBOARD
        self.yield_reason = ""
        self.link_lost_while_engaged = False
        self.handshake_state = HandshakeState.ACCEPTED.value

    def _abort_handshake(self, why: str) -> None:
        if self.handshake is not None:
            logger(self).warning(f"offboard handshake abandoned: {why}")
            self.handshake = None
        self.handshake_state = "IDLE" if self.authority != PILOT else "YIELDED"
        self.engaged = False

    def _on_heartbeat(self, hb: Heartbeat) -> None:
        """Follow mode and arming changes of the autopilot: who flies now (see "Who flies")."""
        prev, self._last_hb = self._last_hb, hb
        if prev is None:
            return
        if prev.armed and not hb.armed:
            self.health.count("external_disarms")
            self._yield(f"vehicle disarmed (in {mode_name(hb)}) by the pilot, a ground station or the autopilot")
            return
        if (hb.mode, hb.custom_mode) == (prev.mode, prev.custom_mode):
            return
        if prev.mode == "OFFBOARD":
            self._left_offboard(hb)
        elif hb.mode != "OFFBOARD":  # entering OFFBOARD is taken up by _maybe_start_handshake
            self.health.count("pilot_mode_changes")
            self._yield(f"mode {mode_name(hb)} (was {mode_name(prev)}) selected by the pilot or a ground station")

    def _left_offboard(self, hb: Heartbeat) -> None:
        """The autopilot's heartbeat went from OFFBOARD to another mode: our failsafe, or someone switched."""
        self.health.count("offboard_exits")
        self.engaged = False
        self.handshake = None
        self.handshake_state = "LEFT_OFFBOARD"
        if self.authority == PILOT:
            return
        cause = self._own_failsafe_cause(hb)
        if cause is None:
            self.health.count("pilot_mode_changes")
            self._yield(
                f"mode {mode_name(hb)} selected by the pilot or a ground station (not a failsafe the bridge "
                "caused: no link loss or setpoint stall of ours, or the autopilot reports no failsafe)"
            )
            return
        self.authority = FAILSAFE
        self.health.count("offboard_failsafes")
        self.retry_at = time.monotonic() + self.retry_s if self.reengage else math.inf
        logger(self).warning(
            f"vehicle left OFFBOARD (now {mode_name(hb)}): the autopilot's failsafe after {cause}"
            + (
                f"; OFFBOARD will be requested again once setpoints are fresh, not before {self.retry_s:g} s"
                if self.reengage
                else "; reengage_offboard is off: not requesting OFFBOARD again"
            )
        )

    def _own_failsafe_cause(self, hb: Heartbeat) -> str | None:
        """What of ours made the autopilot fail safe, or None when the exit was someone else's choice.

        It is ours only if the autopilot says it is in failsafe (PX4 heartbeats MAV_STATE_CRITICAL then)
        and the bridge saw the cause: a link loss since it engaged, or its own stream stopping.
        """
        if hb.system_status != MAV_STATE_CRITICAL:
            return None
        if self.link_lost_while_engaged:
            return "a link loss"
        mono = time.monotonic()
        gap = self._send_gap(now_s(self), mono)
        if gap > self.stall_s:
            return f"our setpoint stream stopped ({gap * 1e3:.0f} ms without a setpoint)"
        if mono - self.stall_end_mono <= self.link_timeout_s:
            return f"our setpoint stream stalled (it resumed {mono - self.stall_end_mono:.2f} s ago)"
        return None

    def _yield(self, reason: str) -> None:
        """The pilot (or a ground station, or a disarm) took over: never request OFFBOARD or arm again."""
        if self.authority != PILOT or reason != self.yield_reason:
            logger(self).warning(
                f"yielding control: {reason}; the bridge will not request OFFBOARD or arm again "
                "(selecting OFFBOARD on the armed vehicle hands control back)"
            )
        if self.handshake is not None:
            logger(self).warning("offboard handshake abandoned: the pilot took over")
        self.authority = PILOT
        self.yield_reason = reason
        self.engaged = False
        self.handshake = None
        self.handshake_state = "YIELDED"
        self.retry_at = math.inf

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
                autopilot_ids="" if ls.peer is None else f"{ls.peer.system_id}/{ls.peer.component_id}",
                authority=self.authority,
                yield_reason=self.yield_reason,
                setpoint_stream="own" if not self.forwarding else ("stopped" if self.input_stalled else "forwarding"),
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
                mavlink_peer_relearned=str(st.peer_relearned),
            )
            if self.client.signed:
                d = st.decode
                self.health.info(
                    mavlink_signed=str(d.signed),
                    mavlink_unsigned_rejected=str(d.unsigned_rejected),
                    mavlink_bad_signature=str(d.bad_signature),
                    mavlink_replayed=str(d.replayed),
                    mavlink_too_old=str(d.too_old),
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
