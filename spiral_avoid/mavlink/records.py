"""The decoded MAVLink records of the link (frozen dataclasses), and what stock PX4 makes of a setpoint mask."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from spiral_avoid.mavlink.constants import (
    DEFAULT_THRUST_FULL_SCALE_N,
    IGNORE_ATTITUDE,
    IGNORE_BODY_PITCH_RATE,
    IGNORE_BODY_ROLL_RATE,
)

MavMessage = Any
"""A parsed pymavlink message (pymavlink ships no type information)."""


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


def all_finite(*values: float) -> bool:
    """True when every value is finite."""
    return all(math.isfinite(v) for v in values)
