"""MAVLink codec: setpoint round trips, PX4 mode encoding, and a receiver that never raises."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.constants import LEGACY_TYPE_MASK, SETPOINT_TYPE_MASK
from spiral_avoid.mavlink.datagram import DatagramDecoder, DecodeStats, decode_datagram
from spiral_avoid.mavlink.decoders import (
    decode_attitude,
    decode_command_ack,
    decode_command_long,
    decode_heartbeat,
    decode_local_position_ned,
    decode_message,
    decode_set_attitude_target,
    decode_set_mode,
    decode_statustext,
)
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.px4_modes import px4_custom_mode, split_px4_custom_mode
from spiral_avoid.mavlink.records import (
    Attitude,
    AttitudeSetpoint,
    CommandAck,
    CommandLong,
    DecodeError,
    Heartbeat,
    LocalPosition,
    SetMode,
    StatusText,
    setpoint_kind,
)
from spiral_avoid.mavlink.statustext import StatusTextAssembler

F32_EPS = float(np.finfo(np.float32).eps)


def one(data: bytes, stats: DecodeStats | None = None) -> object:
    msgs = decode_datagram(data, stats)
    assert len(msgs) == 1, msgs
    return msgs[0]


def raw_set_attitude_target(
    thrust: float, yaw_rate: float, type_mask: int = SETPOINT_TYPE_MASK, q: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)
) -> bytes:
    """A SET_ATTITUDE_TARGET packed by pymavlink itself, bypassing our encoder's checks."""
    mav = mavlink2.MAVLink(None, srcSystem=42, srcComponent=191)
    msg = mav.set_attitude_target_encode(0, 1, 1, type_mask, list(q), 0.0, 0.0, yaw_rate, thrust)
    return bytes(msg.pack(mav))


# --- SET_ATTITUDE_TARGET -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("thrust_n", "yaw_rate"),
    [(6.47, 0.0), (6.0, -math.radians(10.0)), (7.0, math.radians(10.0)), (6.5, 1e-4), (0.0, -3.0)],
)
def test_set_attitude_target_round_trip(thrust_n: float, yaw_rate: float) -> None:
    enc = MavlinkEncoder(1, 191)
    frame = enc.set_attitude_target(thrust_n, yaw_rate, 123456, 1, 1)
    assert frame[0] == 0xFD  # MAVLink 2
    assert int.from_bytes(frame[7:10], "little") == 82  # SET_ATTITUDE_TARGET
    sp = decode_set_attitude_target(one(frame))
    assert isinstance(sp, AttitudeSetpoint), sp
    # float32 on the wire: thrust is normalised by 13 N, so the error is relative to the full scale
    assert abs(sp.thrust_n - thrust_n) <= 13.0 * F32_EPS
    assert abs(sp.yaw_rate_radps - yaw_rate) <= max(abs(yaw_rate), 1e-30) * F32_EPS
    assert sp.thrust_normalized == pytest.approx(thrust_n / 13.0, rel=F32_EPS, abs=F32_EPS)
    assert (sp.time_boot_ms, sp.target_system, sp.target_component) == (123456, 1, 1)
    assert (sp.src_system, sp.src_component) == (1, 191)


def test_set_attitude_target_type_mask_bits_exact() -> None:
    """Attitude, yaw rate and throttle in use, roll and pitch rates ignored: what PX4 and ArduPilot fly."""
    sp = decode_set_attitude_target(one(MavlinkEncoder(1, 191).set_attitude_target(6.5, 0.1, 0)))
    assert isinstance(sp, AttitudeSetpoint)
    assert sp.type_mask == 0b0000_0011 == 3
    assert sp.type_mask == (
        mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
        | mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    )
    for used in ("BODY_YAW_RATE", "THROTTLE", "ATTITUDE"):
        assert not sp.type_mask & getattr(mavlink2, f"ATTITUDE_TARGET_TYPEMASK_{used}_IGNORE"), used
    assert sp.kind == "attitude"
    # ArduPilot Copter's condition (GCS_Mavlink.cpp): bits 6 and 7 clear, bit 2 clear for the yaw rate
    assert sp.type_mask & ((1 << 7) | (1 << 6) | (1 << 2)) == 0


@pytest.mark.parametrize(
    ("roll", "pitch", "yaw"),
    [(0.0, 0.0, 0.0), (0.1, -0.2, 1.0), (-0.349, 0.349, -3.0), (0.05, 0.0, math.pi - 1e-3)],
)
def test_set_attitude_target_carries_the_attitude(roll: float, pitch: float, yaw: float) -> None:
    frame = MavlinkEncoder(1, 191).set_attitude_target(6.5, 0.1, 0, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw)
    msg = one(frame)
    w, x, y, z = msg.q
    assert math.isclose(w * w + x * x + y * y + z * z, 1.0, rel_tol=1e-6)
    sp = decode_set_attitude_target(msg)
    assert isinstance(sp, AttitudeSetpoint)
    assert (sp.roll_rad, sp.pitch_rad) == (pytest.approx(roll, abs=1e-6), pytest.approx(pitch, abs=1e-6))
    assert math.remainder(sp.yaw_rad - yaw, 2.0 * math.pi) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize(
    ("type_mask", "kind"),
    [
        (SETPOINT_TYPE_MASK, "attitude"),
        (0, "attitude"),  # attitude and all rates: PX4 takes the attitude branch
        (SETPOINT_TYPE_MASK | 4 | 64, "attitude"),  # yaw rate and throttle ignored: still an attitude setpoint
        (128, "body_rate"),  # attitude ignored, all three rates in use
        (128 | 4, "body_rate"),  # roll and pitch rates in use suffice
        (LEGACY_TYPE_MASK, "none"),  # 131: PX4 publishes nothing
        (128 | 1, "none"),  # only the pitch rate: nothing
        (128 | 2 | 4, "none"),
        (0xFF, "none"),
    ],
)
def test_setpoint_kind_follows_px4(type_mask: int, kind: str) -> None:
    """``mavlink_receiver.cpp``: attitude if not ATTITUDE_IGNORE, else body rates if roll and pitch rates."""
    assert setpoint_kind(type_mask) == kind


@pytest.mark.parametrize(
    ("q", "fragment"),
    [((0.0, 0.0, 0.0, 0.0), "norm"), ((2.0, 0.0, 0.0, 0.0), "norm"), ((math.nan, 0.0, 0.0, 1.0), "non-finite")],
)
def test_bad_attitude_quaternions_are_rejected(q: tuple[float, ...], fragment: str) -> None:
    result = decode_set_attitude_target(one(raw_set_attitude_target(0.5, 0.1, q=q)))
    assert isinstance(result, DecodeError) and fragment in result.reason
    # with the attitude ignored, the quaternion is not looked at
    assert isinstance(decode_set_attitude_target(one(raw_set_attitude_target(0.5, 0.1, 131, q=q))), AttitudeSetpoint)


def test_hover_thrust_is_about_half_and_thrust_is_clamped() -> None:
    enc = MavlinkEncoder(1, 191)
    hover = decode_set_attitude_target(one(enc.set_attitude_target(6.47, 0.0, 0)))
    assert isinstance(hover, AttitudeSetpoint)
    assert hover.thrust_normalized == pytest.approx(0.4977, abs=1e-4)
    high = decode_set_attitude_target(one(enc.set_attitude_target(20.0, 0.0, 0)))
    low = decode_set_attitude_target(one(enc.set_attitude_target(-1.0, 0.0, 0)))
    assert isinstance(high, AttitudeSetpoint) and isinstance(low, AttitudeSetpoint)
    assert (high.thrust_normalized, high.thrust_n) == (1.0, 13.0)
    assert (low.thrust_normalized, low.thrust_n) == (0.0, 0.0)
    custom = decode_set_attitude_target(
        one(enc.set_attitude_target(6.5, 0.0, 0, thrust_full_scale_n=6.5)), thrust_full_scale_n=6.5
    )
    assert isinstance(custom, AttitudeSetpoint) and custom.thrust_normalized == 1.0 and custom.thrust_n == 6.5


@pytest.mark.parametrize(("thrust", "yaw_rate"), [(math.nan, 0.0), (0.5, math.nan), (0.5, math.inf), (-math.inf, 0.0)])
def test_non_finite_setpoints_are_rejected_not_raised(thrust: float, yaw_rate: float) -> None:
    with pytest.raises(ValueError, match="non-finite"):
        MavlinkEncoder(1, 191).set_attitude_target(thrust * 13.0, yaw_rate, 0)
    result = decode_set_attitude_target(one(raw_set_attitude_target(thrust, yaw_rate)))
    assert isinstance(result, DecodeError)
    assert result.msg_type == "SET_ATTITUDE_TARGET"
    assert "non-finite" in result.reason


def test_out_of_range_thrust_and_wrong_types_are_rejected() -> None:
    over = decode_set_attitude_target(one(raw_set_attitude_target(1.5, 0.0)))
    assert isinstance(over, DecodeError) and "outside" in over.reason
    hb = one(MavlinkEncoder(1, 1).autopilot_heartbeat(armed=False, mode="POSCTL", system_status=3))
    wrong = decode_set_attitude_target(hb)
    assert isinstance(wrong, DecodeError) and wrong.msg_type == "HEARTBEAT"
    not_a_message = decode_set_attitude_target(object())
    assert isinstance(not_a_message, DecodeError)
    assert isinstance(decode_message(b"bytes"), DecodeError)


# --- HEARTBEAT and PX4 modes ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("mode", "main", "sub", "custom", "mavutil_name"),
    [
        ("POSCTL", 3, 0, 3 << 16, "POSCTL"),
        ("OFFBOARD", 6, 0, 393216, "OFFBOARD"),
        ("HOLD", 4, 3, (4 << 16) | (3 << 24), "LOITER"),
    ],
)
@pytest.mark.parametrize("armed", [False, True])
def test_heartbeat_px4_custom_mode(mode: str, main: int, sub: int, custom: int, mavutil_name: str, armed: bool) -> None:
    frame = MavlinkEncoder(1, 1).autopilot_heartbeat(armed=armed, mode=mode, system_status=4)
    hb = decode_heartbeat(one(frame))
    assert isinstance(hb, Heartbeat)
    assert hb.mav_type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.custom_mode == custom
    assert (hb.main_mode, hb.sub_mode, hb.mode) == (main, sub, mode)
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert bool(hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED) is armed
    assert hb.armed is armed
    assert mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) == mavutil_name
    assert split_px4_custom_mode(px4_custom_mode(main, sub)) == (main, sub)


def test_non_px4_heartbeat_has_no_mode_name() -> None:
    frame = MavlinkEncoder(255, 0).heartbeat(
        mav_type=mavlink2.MAV_TYPE_GCS,
        autopilot=mavlink2.MAV_AUTOPILOT_INVALID,
        base_mode=0,
        custom_mode=0,
        system_status=4,
    )
    hb = decode_heartbeat(one(frame))
    assert isinstance(hb, Heartbeat) and hb.mode is None and not hb.armed


# --- telemetry, commands, acks, statustext --------------------------------------------------------
def test_attitude_and_local_position_round_trip() -> None:
    enc = MavlinkEncoder(1, 1)
    att = decode_attitude(one(enc.attitude(1000, 0.1, -0.2, 3.0, 0.01, -0.02, 0.17)))
    pos = decode_local_position_ned(one(enc.local_position_ned(1001, 1.0, -2.0, -10.0, 0.1, 0.0, -0.5)))
    assert isinstance(att, Attitude) and isinstance(pos, LocalPosition)
    assert att.time_boot_ms == 1000 and pos.time_boot_ms == 1001
    assert np.allclose(
        [att.roll, att.pitch, att.yaw, att.rollspeed, att.pitchspeed, att.yawspeed],
        [0.1, -0.2, 3.0, 0.01, -0.02, 0.17],
        rtol=F32_EPS,
        atol=0,
    )
    assert np.allclose([pos.x, pos.y, pos.z, pos.vx, pos.vy, pos.vz], [1, -2, -10, 0.1, 0, -0.5], rtol=F32_EPS, atol=0)
    bad = decode_attitude(one(enc.attitude(1, math.nan, 0, 0, 0, 0, 0)))
    assert isinstance(bad, DecodeError) and "non-finite" in bad.reason


def test_commands_round_trip() -> None:
    enc = MavlinkEncoder(1, 191)
    arm = decode_command_long(one(enc.arm_disarm(True, target_system=1, target_component=1, force=True)))
    assert isinstance(arm, CommandLong)
    assert arm.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM == 400
    assert arm.params[:2] == (1.0, 21196.0) and (arm.src_system, arm.src_component) == (1, 191)
    setm = decode_command_long(one(enc.set_mode_command("HOLD", confirmation=2)))
    assert isinstance(setm, CommandLong)
    assert setm.command == mavlink2.MAV_CMD_DO_SET_MODE == 176
    assert setm.params[:3] == (1.0, 4.0, 3.0) and setm.confirmation == 2
    legacy = decode_set_mode(one(enc.set_mode("OFFBOARD", target_system=1)))
    assert isinstance(legacy, SetMode)
    assert legacy.custom_mode == 6 << 16 and legacy.base_mode & 1
    ack = decode_command_ack(one(enc.command_ack(176, 1, target_system=1, target_component=191)))
    assert ack == CommandAck(176, mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0, 1, 191)


def test_statustext_short_and_chunked() -> None:
    enc = MavlinkEncoder(1, 1)
    (frame,) = enc.statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Offboard signal lost")
    short = decode_statustext(one(frame))
    assert short == StatusText(2, "Offboard signal lost", 0, 0)
    text = "".join(chr(ord("a") + i % 26) for i in range(120))
    frames = enc.statustext(4, text, chunk_id=9)
    assert len(frames) == 3
    assembler = StatusTextAssembler()
    out = []
    for frame in frames:
        part = decode_statustext(one(frame))
        assert isinstance(part, StatusText) and part.id == 9
        whole = assembler.push(part)
        if whole is not None:
            out.append(whole)
    assert [w.text for w in out] == [text]
    exact = enc.statustext(4, "x" * 100, chunk_id=3)  # a multiple of 50 gets an empty terminating chunk
    assert len(exact) == 3


def test_decode_message_ignores_types_the_link_does_not_use() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    sys_status = mav.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    assert decode_message(one(bytes(sys_status.pack(mav)))) is None


def test_sequence_number_increments_and_wraps() -> None:
    enc = MavlinkEncoder(1, 1)
    seqs = [enc.attitude(0, 0, 0, 0, 0, 0, 0)[4] for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255] == 255 and seqs[256] == 0


# --- the robust datagram decoder ------------------------------------------------------------------
def _frame() -> bytes:
    return MavlinkEncoder(1, 191).set_attitude_target(6.47, 0.05, 1)


def test_garbage_before_a_frame_is_counted_and_skipped() -> None:
    stats = DecodeStats()
    msgs = decode_datagram(b"hello" + _frame(), stats)
    assert [m.get_type() for m in msgs] == ["SET_ATTITUDE_TARGET"]
    assert (stats.garbage_runs, stats.garbage_bytes, stats.messages) == (1, 5, 1)


def test_truncated_frame_is_counted_and_does_not_poison_the_next_datagram() -> None:
    decoder = DatagramDecoder()
    frame = _frame()
    assert decoder.decode(frame[:-3]) == []
    assert decoder.stats.truncated == 1
    assert decoder.decode(frame[:2]) == []  # a lone header start
    assert decoder.stats.truncated == 2
    msgs = decoder.decode(frame)
    assert [m.get_type() for m in msgs] == ["SET_ATTITUDE_TARGET"]
    assert decoder.stats.messages == 1 and decoder.stats.errors == 2


def test_bad_crc_is_counted_and_the_following_frame_still_decodes() -> None:
    stats = DecodeStats()
    bad = bytearray(_frame())
    bad[12] ^= 0x5A  # corrupt a payload byte
    assert decode_datagram(bytes(bad), stats) == []
    assert stats.bad_crc == 1
    msgs = decode_datagram(bytes(bad) + _frame(), stats)
    assert len(msgs) == 1 and stats.bad_crc == 2 and stats.messages == 1


def test_random_and_mutated_datagrams_never_raise() -> None:
    rng = random.Random(1234)
    decoder = DatagramDecoder()
    good = [
        _frame(),
        MavlinkEncoder(1, 1).autopilot_heartbeat(armed=True, mode="OFFBOARD", system_status=4),
        MavlinkEncoder(1, 1).attitude(5, 0.1, 0.2, 0.3, 0, 0, 0),
    ]
    decoded = 0
    for i in range(3000):
        kind = i % 3
        if kind == 0:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
        elif kind == 1:
            mutated = bytearray(rng.choice(good))
            for _ in range(rng.randrange(1, 4)):
                mutated[rng.randrange(len(mutated))] = rng.randrange(256)
            data = bytes(mutated)
        else:
            frame = rng.choice(good)
            data = frame[: rng.randrange(len(frame))]
        decoded += len(decoder.decode(data))
    s = decoder.stats
    assert s.datagrams == 3000
    assert s.internal_errors == 0
    assert s.bad_crc > 0 and s.truncated > 0 and s.garbage_runs > 0
    # every message that survived is one the link can decode without an exception
    assert decoded == s.messages
    assert decoder.decode(_frame())[0].get_type() == "SET_ATTITUDE_TARGET"


def test_signing_is_optional_and_a_signed_decoder_never_falls_back() -> None:
    """Without ``signing`` the codec is unchanged; with it, only signed frames come out (details in
    test_mavlink_signing.py)."""
    from spiral_avoid.mavlink.signing import SigningConfig

    cfg = SigningConfig(bytes(range(1, 33)), link_id=4)
    signed_enc, plain_enc = MavlinkEncoder(1, 191, signing=cfg), MavlinkEncoder(1, 191)
    signed, plain = signed_enc.set_attitude_target(6.5, 0.1, 0), plain_enc.set_attitude_target(6.5, 0.1, 0)
    assert signed_enc.signed and not plain_enc.signed
    assert signed[2] & mavlink2.MAVLINK_IFLAG_SIGNED and len(signed) == len(plain) + 13
    assert plain[2] == 0
    assert len(DatagramDecoder().decode(signed)) == 1  # an unsigned link does not verify
    dec = DatagramDecoder(signing=cfg)
    assert dec.decode(plain) == [] and dec.stats.unsigned_rejected == 1 and dec.stats.errors == 1
    assert len(dec.decode(signed)) == 1 and dec.stats.signed == 1
    with pytest.raises(TypeError):
        MavlinkEncoder(1, 1, signing=b"key")  # type: ignore[arg-type]
    signed_enc.close()
    dec.close()
