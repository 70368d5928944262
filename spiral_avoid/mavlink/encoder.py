"""The MAVLink 2 encoder of the link: values and decoded records -> wire frames from one (system, component).

Setpoint convention (``SET_ATTITUDE_TARGET``)
---------------------------------------------
The avoidance controller commands a collective thrust ``F`` [N] and a body yaw rate ``Omega``
[rad/s, body FRD z axis, positive = nose right]; roll and pitch come from the velocity-holding
loop (:class:`~spiral_avoid.core.velocity_hold.VelocityHold`). On the wire, an *attitude*
setpoint, the one stock autopilots fly:

* ``type_mask = BODY_ROLL_RATE_IGNORE | BODY_PITCH_RATE_IGNORE`` (= 3, :data:`SETPOINT_TYPE_MASK`):
  attitude, yaw rate and throttle in use;
* ``q`` = the ZYX Euler attitude ``(roll, pitch, yaw)`` (FRD body w.r.t. NED, ``w, x, y, z``), the
  yaw being where the heading should be by the next setpoint;
* ``body_yaw_rate = Omega``;
* ``thrust = clamp(F / thrust_full_scale_n, 0, 1)`` (default full scale 13.0 N, so the 0.66 kg
  vehicle's ~6.47 N hover is ~0.5).

Stock PX4 (``src/modules/mavlink/mavlink_receiver.cpp``,
``MavlinkReceiver::handle_message_set_attitude_target``) publishes an attitude setpoint whenever
``ATTITUDE_IGNORE`` is clear, with ``q_d`` from ``q``, ``yaw_sp_move_rate = body_yaw_rate`` unless
``BODY_YAW_RATE_IGNORE`` is set and the thrust from ``thrust`` unless ``THROTTLE_IGNORE``; with the
attitude ignored it publishes body rates only if *both* roll and pitch rates are in use, and
otherwise nothing (no setpoint, no offboard proof of life): the project's former mask 131
(:data:`LEGACY_TYPE_MASK`) is such a message. ArduPilot Copter (``ArduCopter/GCS_Mavlink.cpp``,
``MAVLINK_MSG_ID_SET_ATTITUDE_TARGET`` in GUIDED / GUIDED_NOGPS) requires attitude and throttle in
use (bits 7 and 6 clear) and takes ``body_yaw_rate`` when bit 2 is clear; its ``thrust`` is a climb
rate unless ``GUID_OPTIONS`` bit 3 ("SetAttitudeTarget interprets Thrust As Thrust") is set.
:func:`~spiral_avoid.mavlink.records.setpoint_kind` classifies a mask as PX4 does.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.core.geometry import quaternion_from_euler
from spiral_avoid.mavlink.constants import (
    ARM_FORCE_MAGIC,
    DEFAULT_THRUST_FULL_SCALE_N,
    INT32_MAX,
    INT32_MIN,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COLLISION_SRC_ADSB,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_TYPE_QUADROTOR,
    PARAM_ID_LEN,
    SETPOINT_TYPE_MASK,
    STATUSTEXT_CHUNK_LEN,
    UINT32,
)
from spiral_avoid.mavlink.link_signing import SigningArg, acquire_signing
from spiral_avoid.mavlink.param_wire import param_to_wire
from spiral_avoid.mavlink.px4_modes import PX4_MODES
from spiral_avoid.mavlink.records import (
    Attitude,
    AttitudeSetpoint,
    Collision,
    CommandAck,
    CommandLong,
    Decoded,
    Heartbeat,
    LocalPosition,
    MavMessage,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    SetMode,
    StatusText,
    all_finite,
    thrust_to_normalized,
)
from spiral_avoid.mavlink.signing import SigningState


def _clamp_int(value: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, int(value)))


class MavlinkEncoder:
    """Packs messages as MAVLink 2 frames from one (system, component), with a running sequence.

    With ``signing`` every frame is signed (pymavlink's ``mav.signing``: ``secret_key``,
    ``link_id``, ``sign_outgoing``), its timestamp taken from the shared :class:`SigningState` so it
    is strictly increasing across encoders of the link and across restarts. Call :meth:`close`
    (or use ``with``) so the timestamps are saved.
    """

    def __init__(self, system_id: int, component_id: int, *, signing: SigningArg = None) -> None:
        self._mav = mavlink2.MAVLink(None, srcSystem=int(system_id), srcComponent=int(component_id))
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self._signing = acquire_signing(signing)
        self._signed_link = self._signing is not None
        if self._signing is not None:
            sig = self._mav.signing
            sig.secret_key = self._signing.config.secret_key
            sig.link_id = self._signing.config.link_id
            sig.sign_outgoing = True

    @property
    def signing(self) -> SigningState | None:
        return self._signing

    @property
    def signed(self) -> bool:
        return self._signed_link

    def pack(self, msg: MavMessage) -> bytes:
        """Serialise a pymavlink message object (signed if configured) and advance the sequence number.

        A signed encoder that was closed raises RuntimeError rather than send an unsigned frame.
        """
        if self._signed_link:
            if self._signing is None:
                raise RuntimeError("signed MAVLink encoder is closed")
            # pymavlink signs with signing.timestamp and then adds 1; the state hands out the value.
            self._mav.signing.timestamp = self._signing.next_tx_timestamp()
        buf: bytes = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return buf

    def forward(self, msg: MavMessage, src_system: int, src_component: int) -> bytes:
        """``msg`` re-packed on this encoder's link with its original source ids (routing, as PX4's
        ``MAV_x_FORWARD`` and mavlink-router do); signed with this link's key when it is signed."""
        mav = self._mav
        own = (mav.srcSystem, mav.srcComponent)
        mav.srcSystem, mav.srcComponent = int(src_system), int(src_component)
        try:
            return self.pack(msg)
        finally:
            mav.srcSystem, mav.srcComponent = own

    def collision(
        self,
        *,
        threat_id: int,
        action: int,
        threat_level: int,
        src: int = MAV_COLLISION_SRC_ADSB,
        time_to_minimum_delta_s: float = math.nan,
        altitude_minimum_delta_m: float = math.nan,
        horizontal_minimum_delta_m: float = math.nan,
    ) -> bytes:
        """COLLISION (247); unknown times and distances go out as NaN."""
        return self.pack(
            mavlink2.MAVLink_collision_message(
                int(src), int(threat_id) & UINT32, int(action), int(threat_level), float(time_to_minimum_delta_s),
                float(altitude_minimum_delta_m), float(horizontal_minimum_delta_m),
            )
        )

    def close(self) -> None:
        """Release the signing state (the last user writes the timestamp file). Idempotent."""
        state, self._signing = self._signing, None
        if state is not None:
            self._mav.signing.sign_outgoing = False
            self._mav.signing.secret_key = None
            state.release()

    def __enter__(self) -> MavlinkEncoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_attitude_target(
        self,
        thrust_n: float,
        yaw_rate_radps: float,
        time_boot_ms: int,
        target_system: int = 1,
        target_component: int = 1,
        *,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        yaw_rad: float = 0.0,
        thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N,
        type_mask: int = SETPOINT_TYPE_MASK,
    ) -> bytes:
        """Attitude + yaw-rate + thrust setpoint (see the module docstring); angles rad (ZYX, FRD
        w.r.t. NED). Raises ValueError on non-finite input."""
        if not all_finite(thrust_n, yaw_rate_radps, roll_rad, pitch_rad, yaw_rad):
            raise ValueError(
                f"non-finite setpoint: thrust_n={thrust_n}, yaw_rate_radps={yaw_rate_radps}, "
                f"attitude={(roll_rad, pitch_rad, yaw_rad)}"
            )
        x, y, z, w = quaternion_from_euler(roll_rad, pitch_rad, yaw_rad)
        msg = mavlink2.MAVLink_set_attitude_target_message(
            int(time_boot_ms) & UINT32,
            int(target_system),
            int(target_component),
            int(type_mask) & 0xFF,
            (w, x, y, z),
            0.0,
            0.0,
            float(yaw_rate_radps),
            thrust_to_normalized(thrust_n, thrust_full_scale_n),
        )
        return self.pack(msg)

    def heartbeat(
        self, *, mav_type: int, autopilot: int, base_mode: int, custom_mode: int, system_status: int
    ) -> bytes:
        return self.pack(
            mavlink2.MAVLink_heartbeat_message(
                int(mav_type), int(autopilot), int(base_mode) & 0xFF, int(custom_mode) & UINT32, int(system_status), 3
            )
        )

    def autopilot_heartbeat(self, *, armed: bool, mode: str, system_status: int) -> bytes:
        """HEARTBEAT of a PX4 quadrotor in ``mode`` (a key of :data:`PX4_MODES`)."""
        px4 = PX4_MODES[mode]
        base_mode = px4.base_mode_flags | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self.heartbeat(
            mav_type=MAV_TYPE_QUADROTOR,
            autopilot=MAV_AUTOPILOT_PX4,
            base_mode=base_mode,
            custom_mode=px4.custom_mode,
            system_status=system_status,
        )

    def attitude(
        self,
        time_boot_ms: int,
        roll: float,
        pitch: float,
        yaw: float,
        rollspeed: float,
        pitchspeed: float,
        yawspeed: float,
    ) -> bytes:
        return self.pack(
            mavlink2.MAVLink_attitude_message(
                int(time_boot_ms) & UINT32, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed
            )
        )

    def local_position_ned(
        self, time_boot_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float
    ) -> bytes:
        return self.pack(mavlink2.MAVLink_local_position_ned_message(int(time_boot_ms) & UINT32, x, y, z, vx, vy, vz))

    def command_long(
        self,
        command: int,
        params: tuple[float, ...] = (),
        *,
        target_system: int = 1,
        target_component: int = 1,
        confirmation: int = 0,
    ) -> bytes:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        if len(p) != 7:
            raise ValueError(f"COMMAND_LONG takes at most 7 params, got {len(params)}")
        return self.pack(
            mavlink2.MAVLink_command_long_message(
                int(target_system), int(target_component), int(command), int(confirmation) & 0xFF, *p
            )
        )

    def arm_disarm(
        self,
        arm: bool,
        *,
        target_system: int = 1,
        target_component: int = 1,
        force: bool = False,
        confirmation: int = 0,
    ) -> bytes:
        """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (param1 1 = arm, 0 = disarm; param2 21196 = force)."""
        return self.command_long(
            MAV_CMD_COMPONENT_ARM_DISARM,
            (1.0 if arm else 0.0, ARM_FORCE_MAGIC if force else 0.0),
            target_system=target_system,
            target_component=target_component,
            confirmation=confirmation,
        )

    def set_mode_command(
        self, mode: str, *, target_system: int = 1, target_component: int = 1, confirmation: int = 0
    ) -> bytes:
        """COMMAND_LONG MAV_CMD_DO_SET_MODE as MAVSDK/QGC send it to PX4.

        param1 = base mode with CUSTOM_MODE_ENABLED, param2 = PX4 main mode, param3 = PX4 sub mode.
        """
        px4 = PX4_MODES[mode]
        return self.command_long(
            MAV_CMD_DO_SET_MODE,
            (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(px4.main_mode), float(px4.sub_mode)),
            target_system=target_system,
            target_component=target_component,
            confirmation=confirmation,
        )

    def set_mode(self, mode: str, *, target_system: int = 1) -> bytes:
        """The (deprecated) SET_MODE message with a PX4 custom mode."""
        px4 = PX4_MODES[mode]
        return self.pack(
            mavlink2.MAVLink_set_mode_message(int(target_system), MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4.custom_mode)
        )

    def command_ack(
        self,
        command: int,
        result: int,
        *,
        progress: int = 0,
        result_param2: int = 0,
        target_system: int = 0,
        target_component: int = 0,
    ) -> bytes:
        return self.pack(
            mavlink2.MAVLink_command_ack_message(
                int(command), int(result), int(progress), int(result_param2), int(target_system), int(target_component)
            )
        )

    # --- ground-station streams and answers --------------------------------------------------------
    def sys_status(self, sensors: int, health: int, *, load_permille: int = 0) -> bytes:
        """SYS_STATUS with ``sensors`` present and enabled, ``health`` the healthy ones (MAV_SYS_STATUS_SENSOR).

        No battery is simulated: voltage UINT16_MAX, current -1 and remaining -1 are "unknown"
        (common.xml), as PX4 sends them without a battery (``streams/SYS_STATUS.hpp``).
        """
        return self.pack(
            mavlink2.MAVLink_sys_status_message(
                int(sensors) & UINT32, int(sensors) & UINT32, int(health) & UINT32,
                max(0, min(1000, int(load_permille))), 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0,
            )
        )

    def extended_sys_state(self, vtol_state: int, landed_state: int) -> bytes:
        return self.pack(mavlink2.MAVLink_extended_sys_state_message(int(vtol_state), int(landed_state)))

    def global_position_int(
        self,
        time_boot_ms: int,
        lat_deg: float,
        lon_deg: float,
        alt_amsl_m: float,
        relative_alt_m: float,
        v_ned_mps: tuple[float, float, float],
        heading_rad: float,
    ) -> bytes:
        """GLOBAL_POSITION_INT: degE7, mm, cm/s (NED), heading cdeg in [0, 36000)."""
        hdg = round(math.degrees(heading_rad) % 360.0 * 100.0) % 36000
        vx, vy, vz = (_clamp_int(round(v * 100.0), -32768, 32767) for v in v_ned_mps)
        return self.pack(
            mavlink2.MAVLink_global_position_int_message(
                int(time_boot_ms) & UINT32, round(lat_deg * 1e7), round(lon_deg * 1e7),
                _clamp_int(round(alt_amsl_m * 1000.0), INT32_MIN, INT32_MAX),
                _clamp_int(round(relative_alt_m * 1000.0), INT32_MIN, INT32_MAX), vx, vy, vz, hdg,
            )
        )

    def home_position(
        self, lat_deg: float, lon_deg: float, alt_amsl_m: float, local_ned: tuple[float, float, float], time_usec: int
    ) -> bytes:
        """HOME_POSITION: global (degE7, mm AMSL) and local NED [m] position of home; no approach vector."""
        x, y, z = local_ned
        return self.pack(
            mavlink2.MAVLink_home_position_message(
                round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_amsl_m * 1000.0), x, y, z,
                (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, int(time_usec),
            )
        )

    def autopilot_version(
        self, capabilities: int, flight_sw_version: int, *, uid: int = 0, vendor_id: int = 0, product_id: int = 0
    ) -> bytes:
        return self.pack(
            mavlink2.MAVLink_autopilot_version_message(
                int(capabilities), int(flight_sw_version) & UINT32, 0, 0, 0,
                [0] * 8, [0] * 8, [0] * 8, int(vendor_id), int(product_id), int(uid),
            )
        )

    def param_value(self, name: str, value: float, param_type: int, param_count: int, param_index: int) -> bytes:
        """PARAM_VALUE of a decoded ``value`` (encoded byte-wise, :func:`param_to_wire`)."""
        raw = name.encode("ascii")
        if len(raw) > PARAM_ID_LEN:
            raise ValueError(f"parameter name {name!r} is longer than {PARAM_ID_LEN} characters")
        return self.pack(
            mavlink2.MAVLink_param_value_message(
                raw, param_to_wire(value, param_type), int(param_type), int(param_count), int(param_index)
            )
        )

    def param_request_list(self, *, target_system: int = 1, target_component: int = 1) -> bytes:
        return self.pack(mavlink2.MAVLink_param_request_list_message(int(target_system), int(target_component)))

    def param_request_read(
        self, name: str = "", index: int = -1, *, target_system: int = 1, target_component: int = 1
    ) -> bytes:
        return self.pack(
            mavlink2.MAVLink_param_request_read_message(
                int(target_system), int(target_component), name.encode("ascii")[:PARAM_ID_LEN], int(index)
            )
        )

    def param_set(
        self, name: str, value: float, param_type: int, *, target_system: int = 1, target_component: int = 1
    ) -> bytes:
        return self.pack(
            mavlink2.MAVLink_param_set_message(
                int(target_system), int(target_component), name.encode("ascii")[:PARAM_ID_LEN],
                param_to_wire(value, param_type), int(param_type),
            )
        )

    def statustext(self, severity: int, text: str, *, chunk_id: int = 0) -> list[bytes]:
        """STATUSTEXT frame(s). Text over 50 characters is split into chunks sharing ``chunk_id``.

        ``chunk_id`` must be non-zero for a multi-chunk text (MAVLink 2 convention); a text that
        fits one frame is sent with id 0.
        """
        raw = text.encode("ascii", errors="replace")
        if len(raw) <= STATUSTEXT_CHUNK_LEN:
            return [self.pack(mavlink2.MAVLink_statustext_message(int(severity), raw, 0, 0))]
        if not 0 < chunk_id <= 0xFFFF:
            raise ValueError("a multi-chunk STATUSTEXT needs a chunk_id in 1..65535")
        chunks = [raw[i : i + STATUSTEXT_CHUNK_LEN] for i in range(0, len(raw), STATUSTEXT_CHUNK_LEN)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK_LEN:
            chunks.append(b"")  # an empty (null) chunk terminates a text that is an exact multiple of 50
        if len(chunks) > 256:
            raise ValueError("STATUSTEXT too long")
        return [
            self.pack(mavlink2.MAVLink_statustext_message(int(severity), c, chunk_id, seq))
            for seq, c in enumerate(chunks)
        ]

    # --- decoded records back onto the wire ---------------------------------------------------------
    # One method per record type, so that decode_message(encode(record)) == record (floats to float32).
    # A record's src_system / src_component are the frame header's: this encoder's own ids go out.

    def encode(self, record: Decoded, *, thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N) -> bytes:
        """The one frame carrying ``record`` (any record the decoders return); ValueError as its method raises."""
        if isinstance(record, AttitudeSetpoint):
            return self.encode_attitude_setpoint(record, thrust_full_scale_n=thrust_full_scale_n)
        return _RECORD_METHODS[type(record)](self, record)

    def encode_attitude_setpoint(
        self, sp: AttitudeSetpoint, *, thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N
    ) -> bytes:
        """SET_ATTITUDE_TARGET of a decoded setpoint (its ``thrust_n`` normalised by ``thrust_full_scale_n``)."""
        return self.set_attitude_target(
            sp.thrust_n, sp.yaw_rate_radps, sp.time_boot_ms, sp.target_system, sp.target_component,
            roll_rad=sp.roll_rad, pitch_rad=sp.pitch_rad, yaw_rad=sp.yaw_rad,
            thrust_full_scale_n=thrust_full_scale_n, type_mask=sp.type_mask,
        )

    def encode_heartbeat(self, hb: Heartbeat) -> bytes:
        """HEARTBEAT; ``armed``, the PX4 main/sub mode and ``mode`` are derived from ``base_mode``/``custom_mode``."""
        return self.heartbeat(mav_type=hb.mav_type, autopilot=hb.autopilot, base_mode=hb.base_mode,
                              custom_mode=hb.custom_mode, system_status=hb.system_status)

    def encode_attitude(self, a: Attitude) -> bytes:
        """ATTITUDE: angles rad, rates rad/s."""
        return self.attitude(a.time_boot_ms, a.roll, a.pitch, a.yaw, a.rollspeed, a.pitchspeed, a.yawspeed)

    def encode_local_position(self, p: LocalPosition) -> bytes:
        """LOCAL_POSITION_NED: position m, velocity m/s."""
        return self.local_position_ned(p.time_boot_ms, p.x, p.y, p.z, p.vx, p.vy, p.vz)

    def encode_command_long(self, c: CommandLong) -> bytes:
        return self.command_long(c.command, c.params, target_system=c.target_system,
                                 target_component=c.target_component, confirmation=c.confirmation)

    def encode_set_mode(self, m: SetMode) -> bytes:
        return self.pack(mavlink2.MAVLink_set_mode_message(int(m.target_system), int(m.base_mode) & 0xFF,
                                                           int(m.custom_mode) & UINT32))

    def encode_command_ack(self, a: CommandAck) -> bytes:
        return self.command_ack(a.command, a.result, progress=a.progress, result_param2=a.result_param2,
                                target_system=a.target_system, target_component=a.target_component)

    def encode_statustext(self, t: StatusText) -> bytes:
        """One STATUSTEXT chunk (``id``, ``chunk_seq``); ValueError over 50 characters (see :meth:`statustext`)."""
        raw = t.text.encode("ascii", errors="replace")
        if len(raw) > STATUSTEXT_CHUNK_LEN:
            raise ValueError(f"one STATUSTEXT chunk holds {STATUSTEXT_CHUNK_LEN} characters, got {len(raw)}")
        return self.pack(mavlink2.MAVLink_statustext_message(int(t.severity), raw, int(t.id), int(t.chunk_seq)))

    def encode_collision(self, c: Collision) -> bytes:
        return self.collision(
            threat_id=c.id, action=c.action, threat_level=c.threat_level, src=c.src,
            time_to_minimum_delta_s=c.time_to_minimum_delta_s, altitude_minimum_delta_m=c.altitude_minimum_delta_m,
            horizontal_minimum_delta_m=c.horizontal_minimum_delta_m,
        )

    def encode_param_request_list(self, r: ParamRequestList) -> bytes:
        return self.param_request_list(target_system=r.target_system, target_component=r.target_component)

    def encode_param_request_read(self, r: ParamRequestRead) -> bytes:
        return self.param_request_read(r.param_id, r.param_index, target_system=r.target_system,
                                       target_component=r.target_component)

    def encode_param_set(self, r: ParamSet) -> bytes:
        """PARAM_SET with the record's raw wire float (already byte-wise encoded, see :func:`param_to_wire`)."""
        return self.pack(
            mavlink2.MAVLink_param_set_message(
                int(r.target_system), int(r.target_component), r.param_id.encode("ascii")[:PARAM_ID_LEN],
                float(r.param_value), int(r.param_type),
            )
        )

    def encode_param_value(self, v: ParamValue) -> bytes:
        """PARAM_VALUE of a decoded value (encoded byte-wise, :func:`param_to_wire`)."""
        return self.param_value(v.param_id, v.value, v.param_type, v.param_count, v.param_index)


_RECORD_METHODS: dict[type, Callable[[MavlinkEncoder, Any], bytes]] = {
    Heartbeat: MavlinkEncoder.encode_heartbeat,
    Attitude: MavlinkEncoder.encode_attitude,
    LocalPosition: MavlinkEncoder.encode_local_position,
    CommandLong: MavlinkEncoder.encode_command_long,
    SetMode: MavlinkEncoder.encode_set_mode,
    CommandAck: MavlinkEncoder.encode_command_ack,
    StatusText: MavlinkEncoder.encode_statustext,
    Collision: MavlinkEncoder.encode_collision,
    ParamRequestList: MavlinkEncoder.encode_param_request_list,
    ParamRequestRead: MavlinkEncoder.encode_param_request_read,
    ParamSet: MavlinkEncoder.encode_param_set,
    ParamValue: MavlinkEncoder.encode_param_value,
}
"""The encoding method of each record type (AttitudeSetpoint takes the thrust full scale too)."""
