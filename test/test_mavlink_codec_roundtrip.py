"""MAVLink records round-trip: ``decode_message(encode(record)) == record`` for every record type, floats
to float32, through real wire bytes (encoder -> datagram decoder -> decoders)."""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

import numpy as np
import pytest

from spiral_avoid.mavlink import records
from spiral_avoid.mavlink.constants import (
    LEGACY_TYPE_MASK,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_DO_SET_MODE,
    MAV_COLLISION_ACTION_ASCEND_OR_DESCEND,
    MAV_COLLISION_SRC_ADSB,
    MAV_COLLISION_THREAT_LEVEL_HIGH,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_RESULT_ACCEPTED,
    MAV_SEVERITY_WARNING,
    MAV_STATE_ACTIVE,
    MAV_TYPE_QUADROTOR,
    SETPOINT_TYPE_MASK,
)
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.decoders import decode_message
from spiral_avoid.mavlink.encoder import MavlinkEncoder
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
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    ParamValue,
    SetMode,
    StatusText,
)

SYS, COMP = 42, 191
"""The encoder's ids: what a decoded record's ``src_system`` / ``src_component`` report."""
FULL_SCALE_N = 13.0
F32_REL = 4 * float(np.finfo(np.float32).eps)
OFFBOARD = PX4_MODES["OFFBOARD"]

RECORDS: list[Decoded] = [
    AttitudeSetpoint(6.5, 0.35, 0.5, 123_456, 1, 1, SETPOINT_TYPE_MASK, SYS, COMP, 0.1, -0.05, 2.5),
    AttitudeSetpoint(13.0, -1.2, 1.0, 0, 7, 9, LEGACY_TYPE_MASK, SYS, COMP),  # attitude ignored: angles 0
    Heartbeat(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, OFFBOARD.base_mode_flags | MAV_MODE_FLAG_SAFETY_ARMED,
              OFFBOARD.custom_mode, MAV_STATE_ACTIVE, True, OFFBOARD.main_mode, OFFBOARD.sub_mode, "OFFBOARD",
              SYS, COMP),
    Attitude(4_000_000_000, 0.1, -0.2, math.pi - 0.01, 0.01, -0.02, 0.5),
    LocalPosition(55, 1.5, -2.25, -10.0, 3.0, 0.0, -0.5),
    CommandLong(MAV_CMD_DO_SET_MODE, 2, (1.0, 6.0, 0.0, 0.0, 0.0, 0.0, -7.5), 1, 1, SYS, COMP),
    SetMode(1, OFFBOARD.base_mode_flags, OFFBOARD.custom_mode, SYS, COMP),
    CommandAck(MAV_CMD_DO_SET_MODE, MAV_RESULT_ACCEPTED, 100, 3, 255, 190),
    StatusText(MAV_SEVERITY_WARNING, "offboard link lost", 0, 0),
    StatusText(MAV_SEVERITY_WARNING, "x" * 50, 17, 3),  # one full chunk of a longer text
    Collision(MAV_COLLISION_SRC_ADSB, 7, MAV_COLLISION_ACTION_ASCEND_OR_DESCEND, MAV_COLLISION_THREAT_LEVEL_HIGH,
              math.nan, math.nan, math.nan, SYS, COMP),  # bearing-only: times and distances unknown
    Collision(MAV_COLLISION_SRC_ADSB, 2**32 - 1, 0, 0, 1.5, -2.0, 30.0, SYS, COMP),
    ParamRequestList(1, 1, SYS, COMP),
    ParamRequestRead(1, 1, "MAV_SYS_ID", -1, SYS, COMP),
    ParamRequestRead(1, 1, "", 3, SYS, COMP),
    ParamSet(1, 1, "MPC_XY_VEL_MAX", 12.0, MAV_PARAM_TYPE_REAL32, SYS, COMP),
    ParamSet(1, 1, "MAV_SYS_ID", param_to_wire(7, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32, SYS, COMP),
    ParamValue("SIXTEEN_CHARS_ID", 7.0, MAV_PARAM_TYPE_INT32, 40, 39),
    ParamValue("MPC_XY_VEL_MAX", 12.5, MAV_PARAM_TYPE_REAL32, 40, 2),
]


def _close(a: Any, b: Any) -> bool:
    """Equal, floats to float32 (NaN equals NaN: an unknown stays unknown)."""
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = float(a), float(b)
        return (math.isnan(fa) and math.isnan(fb)) or math.isclose(fa, fb, rel_tol=F32_REL, abs_tol=1e-6)
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _mismatches(got: Any, want: Any) -> list[str]:
    if type(got) is not type(want):
        return [f"type {type(got).__name__} != {type(want).__name__}: {got!r}"]
    return [
        f"{f.name}: {getattr(got, f.name)!r} != {getattr(want, f.name)!r}"
        for f in dataclasses.fields(want)
        if not _close(getattr(got, f.name), getattr(want, f.name))
    ]


def _round_trip(record: Decoded) -> object:
    with MavlinkEncoder(SYS, COMP) as enc:
        frame = enc.encode(record, thrust_full_scale_n=FULL_SCALE_N)
    msgs = DatagramDecoder().decode(frame)
    assert len(msgs) == 1, msgs
    return decode_message(msgs[0], thrust_full_scale_n=FULL_SCALE_N)


@pytest.mark.parametrize("record", RECORDS, ids=lambda r: type(r).__name__)
def test_decode_of_encode_is_the_record(record: Decoded) -> None:
    assert _mismatches(_round_trip(record), record) == []


def test_the_table_covers_every_record_type() -> None:
    every = set(typing.get_args(records.Decoded))
    assert every and {type(r) for r in RECORDS} == every


def test_a_mismatch_is_seen() -> None:
    """The comparison is not vacuous: a changed field, a float beyond float32 or a NaN for a value fail it."""
    base = RECORDS[3]
    assert isinstance(base, Attitude)
    assert _mismatches(dataclasses.replace(base, time_boot_ms=1), base)
    assert _mismatches(dataclasses.replace(base, roll=base.roll + 1e-5), base)
    assert _mismatches(dataclasses.replace(base, yaw=math.nan), base)


def test_encoding_refuses_what_the_wire_cannot_carry() -> None:
    with MavlinkEncoder(SYS, COMP) as enc:
        with pytest.raises(ValueError, match="non-finite"):
            enc.encode(AttitudeSetpoint(math.nan, 0.0, 0.0, 0, 1, 1, SETPOINT_TYPE_MASK))
        with pytest.raises(ValueError, match="50 characters"):
            enc.encode(StatusText(MAV_SEVERITY_WARNING, "y" * 51, 0, 0))
        with pytest.raises(ValueError, match="longer than 16"):
            enc.encode(ParamValue("SEVENTEEN_CHARS_X", 1.0, MAV_PARAM_TYPE_REAL32, 1, 0))
