"""Decoders: parsed pymavlink messages -> the link's records, or a :class:`DecodeError` (never raised)."""

from __future__ import annotations

import math
import struct
from typing import Any, Final

from spiral_avoid.core.geometry import euler_from_quaternion
from spiral_avoid.mavlink.constants import (
    DEFAULT_THRUST_FULL_SCALE_N,
    IGNORE_BODY_YAW_RATE,
    IGNORE_THROTTLE,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    QUATERNION_NORM_TOLERANCE,
)
from spiral_avoid.mavlink.param_wire import param_from_wire, param_id_text
from spiral_avoid.mavlink.px4_modes import px4_mode_name, split_px4_custom_mode
from spiral_avoid.mavlink.records import (
    Attitude,
    AttitudeSetpoint,
    Collision,
    CommandAck,
    CommandLong,
    Decoded,
    DecodeError,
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
    setpoint_kind,
)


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
        if len(q) != 4 or not all_finite(*q):
            return DecodeError(name, f"non-finite attitude quaternion {q}")
        norm = math.sqrt(sum(v * v for v in q))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            return DecodeError(name, f"attitude quaternion norm {norm:.4f} is not 1")
        w, x, y, z = q
        euler = euler_from_quaternion(x, y, z, w)
    if not mask & IGNORE_BODY_YAW_RATE and not all_finite(yaw_rate):
        return DecodeError(name, f"non-finite body_yaw_rate {yaw_rate}")
    if not mask & IGNORE_THROTTLE:
        if not all_finite(thrust):
            return DecodeError(name, f"non-finite thrust {thrust}")
        if not 0.0 <= thrust <= 1.0:
            return DecodeError(name, f"normalised thrust {thrust} outside [0, 1]")
    src_system, src_component = _src(msg)
    return AttitudeSetpoint(
        thrust_n=thrust * thrust_full_scale_n if all_finite(thrust) else 0.0,
        yaw_rate_radps=yaw_rate if all_finite(yaw_rate) else 0.0,
        thrust_normalized=thrust if all_finite(thrust) else 0.0,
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
    if not all_finite(*values):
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
