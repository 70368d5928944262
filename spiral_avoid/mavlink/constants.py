"""MAVLink constants of the link: SET_ATTITUDE_TARGET mask bits, MAV_* enums, message ids, field limits."""

from __future__ import annotations

from typing import Final

from pymavlink.dialects.v20 import common as mavlink2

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
INT32_MIN: Final[int] = -(2**31)
INT32_MAX: Final[int] = 2**31 - 1
UINT32: Final[int] = 0xFFFFFFFF
"""All bits of a uint32 field: values are masked with it to fit (times wrap, ids keep their low bits)."""
