"""MAVLink 2 encoding and decoding for the offboard link (pymavlink ``common`` dialect).

Everything here is pure: an :class:`MavlinkEncoder` turns plain values into wire bytes, the
``decode_*`` functions turn parsed pymavlink messages into small frozen dataclasses, and a
:class:`DatagramDecoder` turns one UDP datagram into messages while counting (never raising on)
garbage, truncated frames and bad checksums.

MAVLink 2 signing (optional)
----------------------------
Given a :class:`~spiral_avoid.mavlink.signing.SigningConfig` (or a shared
:class:`~spiral_avoid.mavlink.signing.SigningState`), the encoder signs every frame and the decoder
accepts *only* correctly signed, fresh frames: unsigned, badly signed, replayed and too-old frames
are dropped and counted in :class:`DecodeStats`. There is no fallback to unsigned. The encoder and
decoder of one link share one state (and one timestamp file); see :mod:`spiral_avoid.mavlink.signing`
for why the decoder verifies signatures itself instead of through pymavlink.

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
:func:`setpoint_kind` classifies a mask as PX4 does.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Final, Literal

from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.core.geometry import euler_from_quaternion, quaternion_from_euler
from spiral_avoid.mavlink.signing import SignatureCheck, SigningConfig, SigningState

MavMessage = Any
"""A parsed pymavlink message (pymavlink ships no type information)."""

# --- SET_ATTITUDE_TARGET type mask ------------------------------------------------------------
IGNORE_BODY_ROLL_RATE: Final[int] = int(mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE)  # 1
IGNORE_BODY_PITCH_RATE: Final[int] = int(mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE)  # 2
IGNORE_BODY_YAW_RATE: Final[int] = int(mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)  # 4
THRUST_BODY_SET: Final[int] = 32  # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (newer common.xml than pymavlink's)
IGNORE_THROTTLE: Final[int] = int(mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE)  # 64
IGNORE_ATTITUDE: Final[int] = int(mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)  # 128
SETPOINT_TYPE_MASK: Final[int] = IGNORE_BODY_ROLL_RATE | IGNORE_BODY_PITCH_RATE
"""The mask this link sends: attitude + yaw rate + collective thrust (3), flown by stock PX4 and ArduPilot."""
LEGACY_TYPE_MASK: Final[int] = IGNORE_BODY_ROLL_RATE | IGNORE_BODY_PITCH_RATE | IGNORE_ATTITUDE
"""Yaw rate + thrust with attitude ignored (131): what this project sent before; PX4 flies nothing with it."""
QUATERNION_NORM_TOLERANCE: Final[float] = 1e-2
"""An attitude quaternion whose norm is further than this from 1 is refused (PX4 would use it as is)."""

DEFAULT_THRUST_FULL_SCALE_N: Final[float] = 13.0
"""Thrust [N] that maps to a normalised ``thrust`` of 1.0."""

# --- identities and enums used by the link -----------------------------------------------------
MAV_TYPE_QUADROTOR: Final[int] = int(mavlink2.MAV_TYPE_QUADROTOR)
MAV_TYPE_ONBOARD_CONTROLLER: Final[int] = int(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)
MAV_TYPE_GCS: Final[int] = int(mavlink2.MAV_TYPE_GCS)
MAV_AUTOPILOT_PX4: Final[int] = int(mavlink2.MAV_AUTOPILOT_PX4)
MAV_AUTOPILOT_INVALID: Final[int] = int(mavlink2.MAV_AUTOPILOT_INVALID)
MAV_COMP_ID_AUTOPILOT1: Final[int] = int(mavlink2.MAV_COMP_ID_AUTOPILOT1)
MAV_COMP_ID_ONBOARD_COMPUTER: Final[int] = int(mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER)

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: Final[int] = int(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
MAV_MODE_FLAG_SAFETY_ARMED: Final[int] = int(mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
_FLAG_STABILIZE: Final[int] = int(mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED)
_FLAG_MANUAL_INPUT: Final[int] = int(mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
_FLAG_AUTO: Final[int] = int(mavlink2.MAV_MODE_FLAG_AUTO_ENABLED)
_FLAG_GUIDED: Final[int] = int(mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)

MAV_STATE_STANDBY: Final[int] = int(mavlink2.MAV_STATE_STANDBY)
MAV_STATE_ACTIVE: Final[int] = int(mavlink2.MAV_STATE_ACTIVE)
MAV_STATE_CRITICAL: Final[int] = int(mavlink2.MAV_STATE_CRITICAL)

MAV_CMD_COMPONENT_ARM_DISARM: Final[int] = int(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM)  # 400
MAV_CMD_DO_SET_MODE: Final[int] = int(mavlink2.MAV_CMD_DO_SET_MODE)  # 176
ARM_FORCE_MAGIC: Final[float] = 21196.0
"""``param2`` of ARM_DISARM that forces arming/disarming past the checks (PX4 and ArduPilot)."""

MAV_RESULT_ACCEPTED: Final[int] = int(mavlink2.MAV_RESULT_ACCEPTED)
MAV_RESULT_TEMPORARILY_REJECTED: Final[int] = int(mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
MAV_RESULT_DENIED: Final[int] = int(mavlink2.MAV_RESULT_DENIED)
MAV_RESULT_UNSUPPORTED: Final[int] = int(mavlink2.MAV_RESULT_UNSUPPORTED)
MAV_RESULT_FAILED: Final[int] = int(mavlink2.MAV_RESULT_FAILED)

MAV_SEVERITY_CRITICAL: Final[int] = int(mavlink2.MAV_SEVERITY_CRITICAL)
MAV_SEVERITY_WARNING: Final[int] = int(mavlink2.MAV_SEVERITY_WARNING)
MAV_SEVERITY_NOTICE: Final[int] = int(mavlink2.MAV_SEVERITY_NOTICE)
MAV_SEVERITY_INFO: Final[int] = int(mavlink2.MAV_SEVERITY_INFO)

# --- COLLISION (id 247) -------------------------------------------------------------------------
MSG_ID_COLLISION: Final[int] = int(mavlink2.MAVLINK_MSG_ID_COLLISION)
MAV_COLLISION_SRC_ADSB: Final[int] = int(mavlink2.MAV_COLLISION_SRC_ADSB)
MAV_COLLISION_ACTION_NONE: Final[int] = int(mavlink2.MAV_COLLISION_ACTION_NONE)
MAV_COLLISION_ACTION_ASCEND_OR_DESCEND: Final[int] = int(mavlink2.MAV_COLLISION_ACTION_ASCEND_OR_DESCEND)
MAV_COLLISION_THREAT_LEVEL_NONE: Final[int] = int(mavlink2.MAV_COLLISION_THREAT_LEVEL_NONE)
MAV_COLLISION_THREAT_LEVEL_HIGH: Final[int] = int(mavlink2.MAV_COLLISION_THREAT_LEVEL_HIGH)

STATUSTEXT_CHUNK_LEN: Final[int] = 50
# --- ground-station services (parameter protocol, message requests, status streams) ------------
MAV_CMD_REQUEST_MESSAGE: Final[int] = int(mavlink2.MAV_CMD_REQUEST_MESSAGE)  # 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: Final[int] = int(mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)  # 520
MSG_ID_AUTOPILOT_VERSION: Final[int] = int(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)  # 148
MSG_ID_HOME_POSITION: Final[int] = int(mavlink2.MAVLINK_MSG_ID_HOME_POSITION)  # 242
MAV_PARAM_TYPE_INT32: Final[int] = int(mavlink2.MAV_PARAM_TYPE_INT32)
MAV_PARAM_TYPE_REAL32: Final[int] = int(mavlink2.MAV_PARAM_TYPE_REAL32)
PARAM_ID_LEN: Final[int] = 16
"""PARAM_VALUE / PARAM_SET ``param_id``: at most 16 characters, NUL-padded (not terminated when 16)."""
MAV_VTOL_STATE_MC: Final[int] = int(mavlink2.MAV_VTOL_STATE_MC)
MAV_LANDED_STATE_ON_GROUND: Final[int] = int(mavlink2.MAV_LANDED_STATE_ON_GROUND)
MAV_LANDED_STATE_IN_AIR: Final[int] = int(mavlink2.MAV_LANDED_STATE_IN_AIR)
MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT: Final[int] = int(mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE: Final[int] = int(mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET: Final[int] = int(mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
MAV_PROTOCOL_CAPABILITY_MAVLINK2: Final[int] = int(mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
_INT32_MIN: Final[int] = -(2**31)
_INT32_MAX: Final[int] = 2**31 - 1


def param_to_wire(value: float, param_type: int) -> float:
    """The float that carries ``value`` in PARAM_VALUE / PARAM_SET ``param_value``.

    PX4's byte-wise encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    ``src/modules/mavlink/mavlink_parameters.cpp``, ``send_param``: ``memcpy`` of the int32 into the
    float): an INT32 parameter's bytes are reinterpreted as a float32; a REAL32 goes as itself.
    """
    if param_type == MAV_PARAM_TYPE_INT32:
        as_int = max(_INT32_MIN, min(_INT32_MAX, int(value)))
        return float(struct.unpack("<f", struct.pack("<i", as_int))[0])
    return float(value)


def param_from_wire(wire: float, param_type: int) -> float:
    """Inverse of :func:`param_to_wire`: an INT32's value (as a float) or a REAL32 as received."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def param_id_text(raw: object) -> str:
    """A ``param_id`` field (bytes or str, maybe NUL-padded) as text; at most 16 characters."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0][:PARAM_ID_LEN]

_UINT32: Final[int] = 0xFFFFFFFF

# --- PX4 custom modes (src/modules/commander/px4_custom_mode.h) ----------------------------------
PX4_MAIN_MODE_POSCTL: Final[int] = 3
PX4_MAIN_MODE_AUTO: Final[int] = 4
PX4_MAIN_MODE_OFFBOARD: Final[int] = 6
PX4_SUB_MODE_AUTO_LOITER: Final[int] = 3


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Pack PX4's ``union px4_custom_mode``: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def split_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a HEARTBEAT / SET_MODE ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


@dataclass(frozen=True, slots=True)
class Px4Mode:
    """A PX4 flight mode as this link names it, with the base-mode flags PX4 reports for it."""

    name: str
    main_mode: int
    sub_mode: int
    base_mode_flags: int

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main_mode, self.sub_mode)


PX4_MODES: Final[dict[str, Px4Mode]] = {
    "POSCTL": Px4Mode(
        "POSCTL", PX4_MAIN_MODE_POSCTL, 0, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_STABILIZE | _FLAG_MANUAL_INPUT
    ),
    "OFFBOARD": Px4Mode(
        "OFFBOARD",
        PX4_MAIN_MODE_OFFBOARD,
        0,
        MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_AUTO | _FLAG_GUIDED | _FLAG_STABILIZE,
    ),
    # PX4's "Hold" is AUTO_LOITER (pymavlink's mavutil calls it "LOITER").
    "HOLD": Px4Mode(
        "HOLD",
        PX4_MAIN_MODE_AUTO,
        PX4_SUB_MODE_AUTO_LOITER,
        MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_AUTO | _FLAG_GUIDED | _FLAG_STABILIZE,
    ),
}


def px4_mode_name(main_mode: int, sub_mode: int) -> str | None:
    """Name of a known mode (``POSCTL``, ``OFFBOARD``, ``HOLD``) or ``None``.

    The OFFBOARD main mode has no sub modes, so its sub mode is ignored (as PX4 does).
    """
    if main_mode == PX4_MAIN_MODE_OFFBOARD:
        return "OFFBOARD"
    for mode in PX4_MODES.values():
        if mode.main_mode == main_mode and mode.sub_mode == sub_mode:
            return mode.name
    return None


# --- decoded records ---------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class DecodeError:
    """Why a message was not accepted. Returned, never raised."""

    msg_type: str
    reason: str


SetpointKind = Literal["attitude", "body_rate", "none"]


def setpoint_kind(type_mask: int) -> SetpointKind:
    """What stock PX4 makes of a SET_ATTITUDE_TARGET type mask (``mavlink_receiver.cpp``): an attitude
    setpoint when the attitude is in use, body rates when both roll and pitch rates are, else nothing."""
    if not type_mask & IGNORE_ATTITUDE:
        return "attitude"
    if not type_mask & (IGNORE_BODY_ROLL_RATE | IGNORE_BODY_PITCH_RATE):
        return "body_rate"
    return "none"


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """A decoded SET_ATTITUDE_TARGET: thrust (N and normalised), body yaw rate (rad/s, FRD) and the
    attitude of ``q`` as ZYX Euler angles (rad, FRD w.r.t. NED; zeros when ``q`` is ignored)."""

    thrust_n: float
    yaw_rate_radps: float
    thrust_normalized: float
    time_boot_ms: int
    target_system: int
    target_component: int
    type_mask: int
    src_system: int = 0
    src_component: int = 0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    @property
    def kind(self) -> SetpointKind:
        """PX4's reading of the mask (:func:`setpoint_kind`)."""
        return setpoint_kind(self.type_mask)


@dataclass(frozen=True, slots=True)
class Heartbeat:
    mav_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    armed: bool
    main_mode: int
    sub_mode: int
    mode: str | None
    """``POSCTL`` / ``OFFBOARD`` / ``HOLD`` for a PX4 autopilot in one of those modes, else None."""
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE: Euler angles [rad] of body FRD w.r.t. NED and body rates [rad/s]."""

    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


@dataclass(frozen=True, slots=True)
class LocalPosition:
    """LOCAL_POSITION_NED: position [m] and velocity [m/s] in the local NED frame."""

    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass(frozen=True, slots=True)
class CommandLong:
    command: int
    confirmation: int
    params: tuple[float, float, float, float, float, float, float]
    target_system: int
    target_component: int
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class SetMode:
    target_system: int
    base_mode: int
    custom_mode: int
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class CommandAck:
    command: int
    result: int
    progress: int = 0
    result_param2: int = 0
    target_system: int = 0
    target_component: int = 0


@dataclass(frozen=True, slots=True)
class StatusText:
    severity: int
    text: str
    id: int = 0
    chunk_seq: int = 0


@dataclass(frozen=True, slots=True)
class Collision:
    """A COLLISION report: MAV_COLLISION_* ``src``/``action``/``threat_level``, threat ``id``; the
    times (s) and distances (m) are NaN when unknown (a bearing-only sensor knows none of them)."""

    src: int
    id: int
    action: int
    threat_level: int
    time_to_minimum_delta_s: float
    altitude_minimum_delta_m: float
    horizontal_minimum_delta_m: float
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class ParamRequestList:
    target_system: int
    target_component: int
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class ParamRequestRead:
    """Read one parameter: by ``param_index`` when >= 0, else by ``param_id``."""

    target_system: int
    target_component: int
    param_id: str
    param_index: int
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class ParamSet:
    """Set a parameter; ``param_value`` is the raw wire float (see :func:`param_from_wire`)."""

    target_system: int
    target_component: int
    param_id: str
    param_value: float
    param_type: int
    src_system: int = 0
    src_component: int = 0


@dataclass(frozen=True, slots=True)
class ParamValue:
    """A PARAM_VALUE; ``value`` is decoded (byte-wise INT32 -> its integer, as a float)."""

    param_id: str
    value: float
    param_type: int
    param_count: int
    param_index: int


Decoded = (
    AttitudeSetpoint | Heartbeat | Attitude | LocalPosition | CommandLong | SetMode | CommandAck | StatusText
    | Collision | ParamRequestList | ParamRequestRead | ParamSet | ParamValue
)


def thrust_to_normalized(thrust_n: float, thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N) -> float:
    """Thrust [N] -> MAVLink normalised thrust, clamped to [0, 1]."""
    if not thrust_full_scale_n > 0.0:
        raise ValueError(f"thrust_full_scale_n must be > 0, got {thrust_full_scale_n}")
    return min(1.0, max(0.0, thrust_n / thrust_full_scale_n))


def _clamp_int(value: int, lo: int, hi: int) -> int:
    return max(lo, min(hi, int(value)))


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _src(msg: MavMessage) -> tuple[int, int]:
    try:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())
    except (AttributeError, TypeError):  # hand-built message without a header
        return 0, 0


def _type_is(msg: MavMessage, expected: str) -> DecodeError | None:
    try:
        msg_type = str(msg.get_type())
    except AttributeError:
        return DecodeError("?", f"not a MAVLink message: {type(msg).__name__}")
    if msg_type != expected:
        return DecodeError(msg_type, f"expected {expected}")
    return None


# --- decoders ------------------------------------------------------------------------------------
def decode_set_attitude_target(
    msg: MavMessage, *, thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N
) -> AttitudeSetpoint | DecodeError:
    """SET_ATTITUDE_TARGET -> :class:`AttitudeSetpoint`, or a :class:`DecodeError` for a malformed one.

    Every field the mask puts in use must be finite: the quaternion (of norm 1 within
    :data:`QUATERNION_NORM_TOLERANCE`) for an attitude setpoint, the yaw rate, the thrust (in
    [0, 1]). Which masks are *flown* is the receiver's policy (:func:`setpoint_kind`).
    """
    err = _type_is(msg, "SET_ATTITUDE_TARGET")
    if err is not None:
        return err
    name = "SET_ATTITUDE_TARGET"
    try:
        mask = int(msg.type_mask)
        thrust = float(msg.thrust)
        yaw_rate = float(msg.body_yaw_rate)
        q = tuple(float(v) for v in msg.q)
        time_boot_ms = int(msg.time_boot_ms)
        target = (int(msg.target_system), int(msg.target_component))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError(name, f"malformed fields: {exc}")
    euler = (0.0, 0.0, 0.0)
    if setpoint_kind(mask) == "attitude":
        if len(q) != 4 or not _finite(*q):
            return DecodeError(name, f"non-finite attitude quaternion {q}")
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            return DecodeError(name, f"attitude quaternion norm {norm:.4f} is not 1")
        w, x, y, z = q
        euler = euler_from_quaternion(x, y, z, w)
    if not mask & IGNORE_BODY_YAW_RATE and not _finite(yaw_rate):
        return DecodeError(name, f"non-finite body_yaw_rate {yaw_rate}")
    if not mask & IGNORE_THROTTLE:
        if not _finite(thrust):
            return DecodeError(name, f"non-finite thrust {thrust}")
        if not 0.0 <= thrust <= 1.0:
            return DecodeError(name, f"normalised thrust {thrust} outside [0, 1]")
    src_system, src_component = _src(msg)
    return AttitudeSetpoint(
        thrust_n=thrust * thrust_full_scale_n if _finite(thrust) else 0.0,
        yaw_rate_radps=yaw_rate if _finite(yaw_rate) else 0.0,
        thrust_normalized=thrust if _finite(thrust) else 0.0,
        time_boot_ms=time_boot_ms,
        target_system=target[0],
        target_component=target[1],
        type_mask=mask,
        src_system=src_system,
        src_component=src_component,
        roll_rad=euler[0],
        pitch_rad=euler[1],
        yaw_rad=euler[2],
    )


def decode_heartbeat(msg: MavMessage) -> Heartbeat | DecodeError:
    err = _type_is(msg, "HEARTBEAT")
    if err is not None:
        return err
    try:
        base_mode = int(msg.base_mode)
        custom_mode = int(msg.custom_mode)
        autopilot = int(msg.autopilot)
        hb = (int(msg.type), autopilot, base_mode, custom_mode, int(msg.system_status))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("HEARTBEAT", f"malformed fields: {exc}")
    main_mode, sub_mode = split_px4_custom_mode(custom_mode)
    mode = None
    if autopilot == MAV_AUTOPILOT_PX4 and base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        mode = px4_mode_name(main_mode, sub_mode)
    src_system, src_component = _src(msg)
    return Heartbeat(
        mav_type=hb[0],
        autopilot=hb[1],
        base_mode=hb[2],
        custom_mode=hb[3],
        system_status=hb[4],
        armed=bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
        main_mode=main_mode,
        sub_mode=sub_mode,
        mode=mode,
        src_system=src_system,
        src_component=src_component,
    )


def _decode_stamped_floats(
    msg: MavMessage, msg_type: str, names: tuple[str, ...], what: str
) -> tuple[int, tuple[float, ...]] | DecodeError:
    """``time_boot_ms`` and the finite float fields ``names`` of a ``msg_type`` message, or why not."""
    err = _type_is(msg, msg_type)
    if err is not None:
        return err
    try:
        values = tuple(float(getattr(msg, f)) for f in names)
        time_boot_ms = int(msg.time_boot_ms)
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError(msg_type, f"malformed fields: {exc}")
    if not _finite(*values):
        return DecodeError(msg_type, f"non-finite {what}")
    return time_boot_ms, values


def decode_attitude(msg: MavMessage) -> Attitude | DecodeError:
    got = _decode_stamped_floats(
        msg, "ATTITUDE", ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"), "attitude"
    )
    return got if isinstance(got, DecodeError) else Attitude(got[0], *got[1])


def decode_local_position_ned(msg: MavMessage) -> LocalPosition | DecodeError:
    got = _decode_stamped_floats(msg, "LOCAL_POSITION_NED", ("x", "y", "z", "vx", "vy", "vz"), "local position")
    return got if isinstance(got, DecodeError) else LocalPosition(got[0], *got[1])


def decode_command_long(msg: MavMessage) -> CommandLong | DecodeError:
    err = _type_is(msg, "COMMAND_LONG")
    if err is not None:
        return err
    try:
        p = tuple(float(getattr(msg, f"param{i}")) for i in range(1, 8))
        params = (p[0], p[1], p[2], p[3], p[4], p[5], p[6])
        fields = (int(msg.command), int(msg.confirmation), int(msg.target_system), int(msg.target_component))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("COMMAND_LONG", f"malformed fields: {exc}")
    src_system, src_component = _src(msg)
    return CommandLong(fields[0], fields[1], params, fields[2], fields[3], src_system, src_component)


def decode_set_mode(msg: MavMessage) -> SetMode | DecodeError:
    err = _type_is(msg, "SET_MODE")
    if err is not None:
        return err
    try:
        fields = (int(msg.target_system), int(msg.base_mode), int(msg.custom_mode))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("SET_MODE", f"malformed fields: {exc}")
    src_system, src_component = _src(msg)
    return SetMode(*fields, src_system=src_system, src_component=src_component)


def decode_command_ack(msg: MavMessage) -> CommandAck | DecodeError:
    err = _type_is(msg, "COMMAND_ACK")
    if err is not None:
        return err
    try:
        return CommandAck(
            command=int(msg.command),
            result=int(msg.result),
            progress=int(getattr(msg, "progress", 0)),
            result_param2=int(getattr(msg, "result_param2", 0)),
            target_system=int(getattr(msg, "target_system", 0)),
            target_component=int(getattr(msg, "target_component", 0)),
        )
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("COMMAND_ACK", f"malformed fields: {exc}")


def decode_statustext(msg: MavMessage) -> StatusText | DecodeError:
    err = _type_is(msg, "STATUSTEXT")
    if err is not None:
        return err
    try:
        text = msg.text
        if isinstance(text, bytes | bytearray):
            text = bytes(text).split(b"\x00", 1)[0].decode("ascii", errors="replace")
        return StatusText(int(msg.severity), str(text), int(getattr(msg, "id", 0)), int(getattr(msg, "chunk_seq", 0)))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("STATUSTEXT", f"malformed fields: {exc}")


def decode_collision(msg: MavMessage) -> Collision | DecodeError:
    err = _type_is(msg, "COLLISION")
    if err is not None:
        return err
    try:
        return Collision(
            int(msg.src), int(msg.id), int(msg.action), int(msg.threat_level), float(msg.time_to_minimum_delta),
            float(msg.altitude_minimum_delta), float(msg.horizontal_minimum_delta), *_src(msg),
        )
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("COLLISION", f"malformed fields: {exc}")


def decode_param_request_list(msg: MavMessage) -> ParamRequestList | DecodeError:
    err = _type_is(msg, "PARAM_REQUEST_LIST")
    if err is not None:
        return err
    try:
        target = (int(msg.target_system), int(msg.target_component))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("PARAM_REQUEST_LIST", f"malformed fields: {exc}")
    return ParamRequestList(*target, *_src(msg))


def decode_param_request_read(msg: MavMessage) -> ParamRequestRead | DecodeError:
    err = _type_is(msg, "PARAM_REQUEST_READ")
    if err is not None:
        return err
    try:
        fields = (int(msg.target_system), int(msg.target_component), param_id_text(msg.param_id), int(msg.param_index))
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("PARAM_REQUEST_READ", f"malformed fields: {exc}")
    return ParamRequestRead(*fields, *_src(msg))


def decode_param_set(msg: MavMessage) -> ParamSet | DecodeError:
    err = _type_is(msg, "PARAM_SET")
    if err is not None:
        return err
    try:
        target = (int(msg.target_system), int(msg.target_component))
        name, wire, ptype = param_id_text(msg.param_id), float(msg.param_value), int(msg.param_type)
    except (AttributeError, TypeError, ValueError) as exc:
        return DecodeError("PARAM_SET", f"malformed fields: {exc}")
    return ParamSet(*target, name, wire, ptype, *_src(msg))


def decode_param_value(msg: MavMessage) -> ParamValue | DecodeError:
    err = _type_is(msg, "PARAM_VALUE")
    if err is not None:
        return err
    try:
        ptype = int(msg.param_type)
        return ParamValue(
            param_id_text(msg.param_id),
            param_from_wire(float(msg.param_value), ptype),
            ptype,
            int(msg.param_count),
            int(msg.param_index),
        )
    except (AttributeError, TypeError, ValueError, struct.error) as exc:
        return DecodeError("PARAM_VALUE", f"malformed fields: {exc}")


def decode_message(
    msg: MavMessage, *, thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N
) -> Decoded | DecodeError | None:
    """Decode any message this link uses; ``None`` for other message types."""
    try:
        msg_type = str(msg.get_type())
    except AttributeError:
        return DecodeError("?", f"not a MAVLink message: {type(msg).__name__}")
    if msg_type == "SET_ATTITUDE_TARGET":
        return decode_set_attitude_target(msg, thrust_full_scale_n=thrust_full_scale_n)
    decoder = _DECODERS.get(msg_type)
    return decoder(msg) if decoder is not None else None


_DECODERS: Final[dict[str, Any]] = {
    "HEARTBEAT": decode_heartbeat,
    "ATTITUDE": decode_attitude,
    "LOCAL_POSITION_NED": decode_local_position_ned,
    "COMMAND_LONG": decode_command_long,
    "SET_MODE": decode_set_mode,
    "COMMAND_ACK": decode_command_ack,
    "STATUSTEXT": decode_statustext,
    "COLLISION": decode_collision,
    "PARAM_REQUEST_LIST": decode_param_request_list,
    "PARAM_REQUEST_READ": decode_param_request_read,
    "PARAM_SET": decode_param_set,
    "PARAM_VALUE": decode_param_value,
}


# --- encoder -----------------------------------------------------------------------------------
SigningArg = SigningConfig | SigningState | None
"""What the encoder and decoder accept as ``signing``: a config (its state is shared per timestamp
file within the process), an explicit state, or None for an unsigned link."""


def _acquire_signing(signing: SigningArg) -> SigningState | None:
    if signing is None:
        return None
    if isinstance(signing, SigningState):
        return signing.retain()
    if isinstance(signing, SigningConfig):
        return SigningState.acquire(signing)
    raise TypeError(f"signing must be a SigningConfig or SigningState, not {type(signing).__name__}")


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
        self._signing = _acquire_signing(signing)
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
                int(src), int(threat_id) & _UINT32, int(action), int(threat_level), float(time_to_minimum_delta_s),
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
        if not _finite(thrust_n, yaw_rate_radps, roll_rad, pitch_rad, yaw_rad):
            raise ValueError(
                f"non-finite setpoint: thrust_n={thrust_n}, yaw_rate_radps={yaw_rate_radps}, "
                f"attitude={(roll_rad, pitch_rad, yaw_rad)}"
            )
        x, y, z, w = quaternion_from_euler(roll_rad, pitch_rad, yaw_rad)
        msg = mavlink2.MAVLink_set_attitude_target_message(
            int(time_boot_ms) & _UINT32,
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
                int(mav_type), int(autopilot), int(base_mode) & 0xFF, int(custom_mode) & _UINT32, int(system_status), 3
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
                int(time_boot_ms) & _UINT32, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed
            )
        )

    def local_position_ned(
        self, time_boot_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float
    ) -> bytes:
        return self.pack(mavlink2.MAVLink_local_position_ned_message(int(time_boot_ms) & _UINT32, x, y, z, vx, vy, vz))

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
                int(sensors) & _UINT32, int(sensors) & _UINT32, int(health) & _UINT32,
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
                int(time_boot_ms) & _UINT32, round(lat_deg * 1e7), round(lon_deg * 1e7),
                _clamp_int(round(alt_amsl_m * 1000.0), _INT32_MIN, _INT32_MAX),
                _clamp_int(round(relative_alt_m * 1000.0), _INT32_MIN, _INT32_MAX), vx, vy, vz, hdg,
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
                int(capabilities), int(flight_sw_version) & _UINT32, 0, 0, 0,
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


class StatusTextAssembler:
    """Reassembles chunked STATUSTEXT (MAVLink 2 ``id`` / ``chunk_seq``) into whole texts."""

    def __init__(self, max_pending: int = 16) -> None:
        self._pending: dict[tuple[int, int], list[StatusText]] = {}
        self._max_pending = max_pending

    def push(self, part: StatusText, *, src: int = 0) -> StatusText | None:
        """Feed one STATUSTEXT; returns the whole text when it is complete."""
        if part.id == 0:
            return part
        key = (src, part.id)
        parts = self._pending.setdefault(key, [])
        parts.append(part)
        if len(part.text) >= STATUSTEXT_CHUNK_LEN:
            if len(self._pending) > self._max_pending:
                self._pending.pop(next(iter(self._pending)))
            return None
        del self._pending[key]
        parts.sort(key=lambda p: p.chunk_seq)
        return StatusText(part.severity, "".join(p.text for p in parts), part.id, 0)


# --- datagram decoding ---------------------------------------------------------------------------
@dataclass
class DecodeStats:
    """Counters of what a :class:`DatagramDecoder` saw."""

    datagrams: int = 0
    messages: int = 0
    garbage_runs: int = 0
    """Runs of bytes skipped while looking for a frame start."""
    garbage_bytes: int = 0
    bad_crc: int = 0
    truncated: int = 0
    """Datagrams that ended inside a frame."""
    malformed: int = 0
    """Frames with a bad length, flags or payload."""
    unknown_msgid: int = 0
    internal_errors: int = 0
    # signed links only: every frame is one of these
    signed: int = 0
    """Correctly signed, fresh frames accepted."""
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0
    """Timestamp not newer than the stream's last accepted one (a copy, or out of order)."""
    too_old: int = 0
    """Timestamp more than one minute behind the local timestamp (a stale capture, a new stream)."""

    @property
    def signing_rejected(self) -> int:
        return self.unsigned_rejected + self.bad_signature + self.replayed + self.too_old

    @property
    def errors(self) -> int:
        return (
            self.garbage_runs
            + self.bad_crc
            + self.truncated
            + self.malformed
            + self.internal_errors
            + self.signing_rejected
        )


_REJECT_COUNTERS: Final[dict[SignatureCheck, str]] = {
    SignatureCheck.UNSIGNED: "unsigned_rejected",
    SignatureCheck.BAD_SIGNATURE: "bad_signature",
    SignatureCheck.REPLAYED: "replayed",
    SignatureCheck.TOO_OLD: "too_old",
}


class DatagramDecoder:
    """Parses UDP datagrams into pymavlink messages without ever raising.

    Each datagram is parsed on its own (UDP keeps message boundaries): bytes of a frame cut off at
    the end of a datagram are counted as truncated and dropped, so they cannot swallow the start
    of the next datagram.

    With ``signing`` only correctly signed frames with a fresh timestamp come out; the rest are
    counted by kind (``unsigned_rejected``, ``bad_signature``, ``replayed``, ``too_old``). The
    pymavlink parser is given no key (so it does not run its own check, see
    :mod:`spiral_avoid.mavlink.signing`) and every parsed frame is verified here, never by
    ``allow_unsigned_callback``. Without ``signing`` frames are not verified (signed ones pass).
    """

    def __init__(self, stats: DecodeStats | None = None, *, signing: SigningArg = None) -> None:
        self.stats = stats if stats is not None else DecodeStats()
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._signing = _acquire_signing(signing)
        self._released = False

    @property
    def signing(self) -> SigningState | None:
        return self._signing

    def close(self) -> None:
        """Release the signing state (the last user writes the timestamp file). Idempotent.

        A signed decoder that is closed rejects everything (counted as internal errors): it never
        becomes an unsigned one.
        """
        if self._signing is not None and not self._released:
            self._released = True
            self._signing.release()

    def __enter__(self) -> DatagramDecoder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _accept_signed(self, msg: MavMessage, state: SigningState) -> bool:
        if self._released:
            raise RuntimeError("signed MAVLink decoder is closed")
        header = msg._header
        verdict = state.check(msg._msgbuf, header.srcSystem, header.srcComponent)
        if verdict is SignatureCheck.ACCEPTED:
            self.stats.signed += 1
            msg._signed = True
            msg._link_id = msg._msgbuf[-13]
            return True
        counter = _REJECT_COUNTERS[verdict]
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        return False

    def _reset(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def decode(self, data: bytes | bytearray | memoryview) -> list[MavMessage]:
        """All well-formed messages in ``data``, in order."""
        stats = self.stats
        stats.datagrams += 1
        out: list[MavMessage] = []
        try:
            msg = self._mav.parse_char(bytes(data))
            while msg is not None:
                msg_type = msg.get_type()
                if msg_type == "BAD_DATA":
                    reason = str(getattr(msg, "reason", ""))
                    if reason == "Bad prefix":
                        stats.garbage_runs += 1
                        stats.garbage_bytes += len(msg.data)
                    elif "CRC" in reason:
                        stats.bad_crc += 1
                    else:
                        stats.malformed += 1
                elif msg_type.startswith("UNKNOWN_"):
                    stats.unknown_msgid += 1
                elif self._signing is None or self._accept_signed(msg, self._signing):
                    stats.messages += 1
                    out.append(msg)
                msg = self._mav.parse_char(b"")
            if self._mav.buf_len() > 0:
                stats.truncated += 1
        except Exception:  # a receiver must survive any byte sequence
            stats.internal_errors += 1
        finally:
            self._reset()
        return out


def decode_datagram(data: bytes | bytearray | memoryview, stats: DecodeStats | None = None) -> list[MavMessage]:
    """Decode one datagram; garbage, truncated and bad-CRC bytes are counted in ``stats``."""
    return DatagramDecoder(stats).decode(data)
