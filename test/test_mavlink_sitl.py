"""PX4 offboard rules with injected time, and the SITL MAVLink server over real UDP on loopback."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.autopilot import (
    DISARM_REFUSED_TEXT,
    MC_YAWRATE_MAX_RADPS,
    OFFBOARD_LOST_TEXT,
    OFFBOARD_REJECTED_TEXT,
    AckFields,
    AutopilotEvent,
    OffboardAutopilot,
)
from spiral_avoid.mavlink.constants import SETPOINT_TYPE_MASK
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.decoders import decode_command_ack
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.px4_modes import PX4_MODES
from spiral_avoid.mavlink.records import CommandAck, CommandLong
from spiral_avoid.mavlink.sitl import ReportLimiter, SitlMavlinkServer, format_senders, parse_senders
from spiral_avoid.mavlink.testing import FUZZ_KINDS, MavlinkFuzzer, StubVehicle, run_until

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED


def set_mode_cmd(mode: str, target_system: int = 1) -> CommandLong:
    px4 = PX4_MODES[mode]
    return CommandLong(
        mavlink2.MAV_CMD_DO_SET_MODE, 0, (1.0, float(px4.main_mode), float(px4.sub_mode), 0, 0, 0, 0), target_system, 1
    )


def arm_cmd(param1: float = 1.0, param2: float = 0.0) -> CommandLong:
    return CommandLong(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, (param1, param2, 0, 0, 0, 0, 0), 1, 1, 1, 191)


def stream(ap: OffboardAutopilot, t0: float, t1: float, rate_hz: float, thrust: float = 6.47) -> float:
    """Setpoints at ``rate_hz`` on [t0, t1]; returns the time of the last one."""
    times = [t0 + i / rate_hz for i in range(math.floor((t1 - t0) * rate_hz + 1e-9) + 1)]
    for t in times:
        ap.on_setpoint(t, thrust, 0.01)
        ap.tick(t)
    return times[-1]


def texts(events: list[AutopilotEvent]) -> list[str]:
    return [e.text for e in events]


def result(ack: AckFields | None) -> int:
    assert ack is not None, "no COMMAND_ACK"
    return ack.result


def mode_of(ap: OffboardAutopilot) -> str:
    """The mode, typed as str so that mypy does not narrow it across state changes."""
    return ap.mode


# --- autopilot rules (pure, injected time) --------------------------------------------------------
def test_offboard_refused_without_stream() -> None:
    ap = OffboardAutopilot()
    ack = ap.on_command_long(5.0, set_mode_cmd("OFFBOARD"))
    assert ack is not None and ack.command == 176 and ack.result == TEMP_REJECTED
    assert ap.mode == "POSCTL"
    assert texts(ap.tick(5.0)) == [OFFBOARD_REJECTED_TEXT]
    assert len(OFFBOARD_REJECTED_TEXT) <= 50 and len(OFFBOARD_LOST_TEXT) <= 50


@pytest.mark.parametrize("rate_hz", [1.0, 2.0])
def test_offboard_refused_with_a_stream_at_or_below_2hz(rate_hz: float) -> None:
    ap = OffboardAutopilot()
    last = stream(ap, 0.0, 5.0, rate_hz)
    for t in (last, last + 0.1, last + 0.45):
        ack = ap.on_command_long(t, set_mode_cmd("OFFBOARD"))
        assert ack is not None and ack.result == TEMP_REJECTED, (rate_hz, t)
    assert ap.mode == "POSCTL" and not ap.stream_ok(last)


def test_offboard_refused_when_the_stream_is_too_short() -> None:
    ap = OffboardAutopilot()
    last = stream(ap, 10.0, 10.9, 20.0)
    ack = ap.on_command_long(last, set_mode_cmd("OFFBOARD"))
    assert ack is not None and ack.result == TEMP_REJECTED


@pytest.mark.parametrize(("rate_hz", "duration_s"), [(2.5, 1.2), (20.0, 1.0), (40.0, 3.0)])
def test_offboard_accepted_after_stream_above_2hz_for_1s(rate_hz: float, duration_s: float) -> None:
    ap = OffboardAutopilot()
    last = stream(ap, 100.0, 100.0 + duration_s, rate_hz)
    assert ap.stream_ok(last)
    ack = ap.on_command_long(last, set_mode_cmd("OFFBOARD"))
    assert ack is not None and ack.result == ACCEPTED
    assert ap.mode == "OFFBOARD"
    assert ap.tick(last) == []


def test_a_gap_restarts_the_stream_count() -> None:
    ap = OffboardAutopilot()
    stream(ap, 0.0, 2.0, 20.0)
    last = stream(ap, 2.6, 3.0, 20.0)  # 0.6 s gap: the stream is only 0.4 s old again
    assert not ap.stream_ok(last)
    last = stream(ap, 3.05, 3.65, 20.0)
    assert ap.stream_ok(last)


def _offboard_armed(ap: OffboardAutopilot) -> float:
    last = stream(ap, 0.0, 1.5, 40.0)
    assert result(ap.on_command_long(last, arm_cmd())) == ACCEPTED
    assert result(ap.on_command_long(last, set_mode_cmd("OFFBOARD"))) == ACCEPTED
    ap.tick(last)
    return last


def test_failsafe_to_hold_within_com_of_loss_t_after_stream_stops() -> None:
    ap = OffboardAutopilot(com_of_loss_t_s=1.0)
    last = _offboard_armed(ap)
    assert ap.active_setpoint(last) == (6.47, 0.01)
    t, events = last, []
    while ap.mode == "OFFBOARD" and t < last + 5.0:
        t += 0.01
        events = ap.tick(t)
        if t <= last + 1.0 - 1e-9:
            assert ap.mode == "OFFBOARD", t  # the last setpoint keeps flying until COM_OF_LOSS_T
            assert ap.active_setpoint(t) == (6.47, 0.01)
    assert ap.mode == "HOLD" and ap.failsafe
    assert ap.failsafe_t is not None and last + 1.0 < ap.failsafe_t <= last + 1.0 + 0.2
    assert texts(events) == [OFFBOARD_LOST_TEXT]
    assert events[0].severity == mavlink2.MAV_SEVERITY_CRITICAL
    assert ap.active_setpoint(t) is None  # the vehicle's own hold controller flies
    assert ap.armed
    _, _, status = ap.heartbeat_fields()
    assert status == mavlink2.MAV_STATE_CRITICAL


def test_failsafe_does_not_return_to_offboard_by_itself() -> None:
    ap = OffboardAutopilot()
    last = _offboard_armed(ap)
    ap.tick(last + 1.1)
    assert ap.mode == "HOLD"
    last = stream(ap, last + 2.0, last + 4.0, 40.0)
    assert ap.mode == "HOLD" and ap.active_setpoint(last) is None
    assert result(ap.on_command_long(last, set_mode_cmd("OFFBOARD"))) == ACCEPTED
    assert mode_of(ap) == "OFFBOARD" and not ap.failsafe


def test_nan_setpoints_are_ignored_and_do_not_refresh_the_stream() -> None:
    ap = OffboardAutopilot()
    for t in np.arange(0.0, 2.0, 0.05):
        assert not ap.on_setpoint(float(t), math.nan, 0.0)
        assert not ap.on_setpoint(float(t), 6.5, math.inf)
    assert result(ap.on_command_long(2.0, set_mode_cmd("OFFBOARD"))) == TEMP_REJECTED
    assert ap.setpoints_rejected == 80 and ap.setpoints_accepted == 0

    ap = OffboardAutopilot()
    last = _offboard_armed(ap)
    t = last
    while t < last + 1.15:
        t += 0.025
        ap.on_setpoint(t, math.nan, math.nan)
        ap.tick(t)
    assert ap.mode == "HOLD"
    assert ap.failsafe_t is not None and last + 1.0 < ap.failsafe_t <= last + 1.05
    assert ap.last_setpoint == (6.47, 0.01)


def test_arming_rules() -> None:
    ap = OffboardAutopilot()
    ap.set_estimate_valid(False)
    ack = ap.on_command_long(0.0, arm_cmd())
    assert ack is not None and ack.result == TEMP_REJECTED and not ap.armed
    assert "Arming denied" in ap.tick(0.0)[0].text
    assert result(ap.on_command_long(0.0, arm_cmd(1.0, 21196.0))) == ACCEPTED
    assert ap.armed  # forced
    assert result(ap.on_command_long(0.0, arm_cmd(0.0))) == ACCEPTED and not ap.armed
    ap.set_estimate_valid(True)
    assert result(ap.on_command_long(0.0, arm_cmd(3.0))) == mavlink2.MAV_RESULT_DENIED
    ack = ap.on_command_long(0.0, arm_cmd())
    assert ack is not None and ack.result == ACCEPTED and ap.armed
    assert (ack.target_system, ack.target_component) == (1, 191)  # addressed back to the sender
    assert result(ap.on_command_long(0.1, arm_cmd())) == ACCEPTED  # idempotent


def test_arming_in_offboard_needs_the_stream() -> None:
    ap = OffboardAutopilot()
    last = stream(ap, 0.0, 1.5, 40.0)
    assert result(ap.on_command_long(last, set_mode_cmd("OFFBOARD"))) == ACCEPTED
    assert ap.active_setpoint(last) is None  # selected while disarmed: nothing flies yet
    assert result(ap.on_command_long(last, arm_cmd())) == ACCEPTED
    assert ap.active_setpoint(last) == (6.47, 0.01)

    ap = OffboardAutopilot(initial_mode="OFFBOARD")
    assert result(ap.on_command_long(0.0, arm_cmd())) == TEMP_REJECTED


def test_commands_for_other_systems_are_not_answered_and_unknown_ones_are_unsupported() -> None:
    ap = OffboardAutopilot(system_id=1)
    assert ap.on_command_long(0.0, set_mode_cmd("HOLD", target_system=2)) is None
    assert ap.mode == "POSCTL"
    assert result(ap.on_command_long(0.0, set_mode_cmd("HOLD", target_system=0))) == ACCEPTED
    assert mode_of(ap) == "HOLD"
    takeoff = CommandLong(mavlink2.MAV_CMD_NAV_TAKEOFF, 0, (0.0,) * 7, 1, 1)
    assert result(ap.on_command_long(0.0, takeoff)) == mavlink2.MAV_RESULT_UNSUPPORTED
    acro = CommandLong(176, 0, (1.0, 5.0, 0.0, 0, 0, 0, 0), 1, 1)
    assert result(ap.on_command_long(0.0, acro)) == mavlink2.MAV_RESULT_UNSUPPORTED
    nan_mode = CommandLong(176, 0, (1.0, math.nan, 0.0, 0, 0, 0, 0), 1, 1)
    assert result(ap.on_command_long(0.0, nan_mode)) == mavlink2.MAV_RESULT_DENIED


def test_set_mode_message_is_acked_as_do_set_mode() -> None:
    ap = OffboardAutopilot()
    ack = ap.on_set_mode(0.0, 1, PX4_MODES["OFFBOARD"].custom_mode, target_system=1, source=(7, 8))
    assert ack is not None and (ack.command, ack.result, ack.target_system) == (176, TEMP_REJECTED, 7)
    assert result(ap.on_set_mode(0.0, 1, PX4_MODES["HOLD"].custom_mode)) == ACCEPTED
    assert mode_of(ap) == "HOLD"
    base_mode, custom_mode, status = ap.heartbeat_fields()
    assert custom_mode == (4 << 16) | (3 << 24) and not base_mode & 128 and status == mavlink2.MAV_STATE_STANDBY


def test_in_flight_disarm_needs_the_force_magic_number() -> None:
    """PX4 Commander::disarm: not landed and not forced -> "Disarming denied: not landed", TEMPORARILY_REJECTED."""
    ap = OffboardAutopilot(landed=False)
    assert result(ap.on_command_long(0.0, arm_cmd())) == ACCEPTED and ap.armed  # the sim spawns airborne
    ap.tick(0.0)
    for param2 in (0.0, 21195.0, 21197.0, math.nan, math.inf, 1e30):
        assert result(ap.on_command_long(0.1, arm_cmd(0.0, param2))) == TEMP_REJECTED, param2
        assert ap.armed
    assert texts(ap.tick(0.1)) == [DISARM_REFUSED_TEXT] * 6
    assert ap.counters["disarm_refused"] == 6
    assert result(ap.on_command_long(0.2, arm_cmd(0.0, 21196.4))) == ACCEPTED  # lroundf(param2) == 21196
    assert not ap.armed
    assert result(ap.on_command_long(0.3, arm_cmd(0.0))) == ACCEPTED  # already disarmed: nothing to refuse
    # landed: an ordinary disarm is fine
    ap = OffboardAutopilot(landed=False)
    ap.on_command_long(0.0, arm_cmd())
    ap.set_landed(True)
    assert result(ap.on_command_long(0.1, arm_cmd(0.0))) == ACCEPTED and not ap.armed
    assert "disarm_refused" not in ap.counters


def test_yaw_rate_is_limited_for_every_setpoint() -> None:
    ap = OffboardAutopilot(yaw_rate_max_radps=1.5)
    assert math.degrees(MC_YAWRATE_MAX_RADPS) == pytest.approx(200.0)
    for i, (yaw, flown) in enumerate(
        [(0.1, 0.1), (-1.5, -1.5), (1e6, 1.5), (-3.4e38, -1.5), (float(np.float32(3.4e38)), 1.5), (2.0, 1.5)]
    ):
        assert ap.on_setpoint(0.01 * i, 6.5, yaw)
        assert ap.last_setpoint == (6.5, flown), yaw
    assert ap.counters["yaw_rate_clamped"] == 4
    events = ap.tick(0.1)
    assert {e.key for e in events} == {"yaw_rate_clamped"} and "limited to 86 deg/s" in events[0].text
    assert not ap.on_setpoint(1.0, 6.5, math.nan) and ap.counters["bad_setpoint"] == 1
    with pytest.raises(ValueError):
        OffboardAutopilot(yaw_rate_max_radps=math.inf)


def test_sender_lists_parse_and_refuse_nonsense() -> None:
    assert parse_senders("1:191, 255:*") == ((1, 191), (255, None))
    assert format_senders(parse_senders("1:191,255:*,7:0")) == "1:191,255:*,7:0"
    for bad in ("", " , ", "1", "0:1", "256:1", "1:256", "a:b", "1:-1", "1:*:2", "*:1"):
        with pytest.raises(ValueError):
            parse_senders(bad)


def test_report_limiter_lets_one_report_per_interval_and_counts_the_rest() -> None:
    lim = ReportLimiter(1.0)
    assert lim.allow("a", 0.0) == 0
    assert [lim.allow("a", t) for t in (0.1, 0.5, 0.99)] == [None, None, None]
    assert lim.allow("b", 0.5) == 0  # per key
    assert lim.allow("a", 1.0) == 3  # the next report says how many were held back
    assert lim.allow("a", 1.5) is None and lim.suppressed == 4
    assert lim.allow("a", 0.2) == 1  # a clock that went back does not silence a key forever


def test_the_fuzzer_makes_every_kind_and_only_foreign_valid_frames_unless_spoofing() -> None:
    dec = DatagramDecoder()
    allowed = ((1, 191), (255, None))
    fuzz = MavlinkFuzzer(3, allowed=allowed)
    kinds, sources = set(), []
    for _ in range(1500):
        d = fuzz.datagram()
        kinds.add(d.kind)
        sources += [(m.get_srcSystem(), m.get_srcComponent()) for m in dec.decode(d.data)]
    assert kinds == set(FUZZ_KINDS) - {"spoofed_allowed"}
    assert len(sources) > 500 and not any((s == 1 and c == 191) or s == 255 for s, c in sources)
    assert dec.stats.bad_crc > 50 and dec.stats.truncated > 50 and dec.stats.garbage_runs > 50
    spoof = MavlinkFuzzer(3, allowed=allowed, spoof_allowed=True)
    spoofed = [(m.get_srcSystem(), m.get_srcComponent()) for _ in range(200)
               for m in dec.decode(spoof.datagram("spoofed_allowed").data)]
    assert len(spoofed) == 200 and all((s == 1 and c == 191) or s == 255 for s, c in spoofed)
    with pytest.raises(ValueError):
        fuzz.datagram("spoofed_allowed")
    assert MavlinkFuzzer(9).datagram().data == MavlinkFuzzer(9).datagram().data  # seeded


# --- the server over UDP ------------------------------------------------------------------------
@pytest.fixture
def udp_peer() -> Iterator[socket.socket]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    yield sock
    sock.close()


def drain(sock: socket.socket, decoder: DatagramDecoder) -> list[Any]:
    out: list[Any] = []
    while True:
        try:
            data, _ = sock.recvfrom(65535)
        except BlockingIOError:
            return out
        out.extend(decoder.decode(data))


def test_gcs_sees_quadrotor_heartbeat_and_live_attitude() -> None:
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    gcs_port = gcs.port.getsockname()[1]
    vehicle = StubVehicle()
    server = SitlMavlinkServer(
        vehicle,
        offboard_local_port=0,
        offboard_remote=("127.0.0.1", 9),  # nobody listens there: the GCS link must stand alone
        gcs_local_port=0,
        gcs_remote=("127.0.0.1", gcs_port),
    ).start()
    try:
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=3.0)
        assert hb is not None, "no HEARTBEAT on the GCS link"
        assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert gcs.flightmode == "POSCTL"
        attitudes: list[Any] = []
        while len(attitudes) < 25:
            msg = gcs.recv_match(type="ATTITUDE", blocking=True, timeout=2.0)
            assert msg is not None, "ATTITUDE stream stopped"
            attitudes.append(msg)
        stamps = [m.time_boot_ms for m in attitudes]
        yaws = [m.yaw for m in attitudes]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert len(set(yaws)) > 20  # live: the vehicle is turning
        # 50 Hz: the median interval (a stall of the polling thread on a loaded machine re-phases the
        # stream and stretches one interval; it must not fail the rate)
        assert 19.0 <= float(np.median(np.diff(stamps))) <= 21.0, stamps
        assert abs(attitudes[-1].yawspeed - vehicle.yaw_rate) < 1e-6
        # the GCS can command over its own link and gets the ACK back on it
        gcs.mav.command_long_send(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
        assert ack is not None and ack.command == 400 and ack.result == ACCEPTED
        assert run_until(lambda: server.autopilot.armed, 1.0)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0)
        assert hb is not None and hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        assert server.last_error is None
    finally:
        server.close()
        gcs.close()


def test_ephemeral_ports_do_not_collide_and_a_taken_port_fails_loudly() -> None:
    a = SitlMavlinkServer(StubVehicle(), offboard_local_port=0, gcs_local_port=0, gcs_remote=("127.0.0.1", 9))
    b = SitlMavlinkServer(StubVehicle(), offboard_local_port=0, gcs_remote=None)
    try:
        ports = {a.offboard_port, a.gcs_port, b.offboard_port}
        assert len(ports) == 3 and 0 not in ports and b.gcs_port is None
        with pytest.raises(OSError):
            SitlMavlinkServer(StubVehicle(), offboard_local_port=a.offboard_port, gcs_remote=None)
    finally:
        a.close()
        b.close()


def test_server_streams_to_the_offboard_remote_and_replies_to_whoever_sent(udp_peer: socket.socket) -> None:
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.setblocking(False)
    server = SitlMavlinkServer(
        StubVehicle(), offboard_local_port=0, offboard_remote=listener.getsockname(), gcs_remote=None
    )
    dec = DatagramDecoder()
    got: list[Any] = []

    def tick_listener(now: float) -> None:
        server.poll(now)
        got.extend(drain(listener, dec))

    try:
        assert run_until(
            lambda: any(m.get_type() == "LOCAL_POSITION_NED" for m in got),
            2.0,
            tick=tick_listener,
            socks=[listener, *server.sockets],
        )
        types = {m.get_type() for m in got}
        assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED"} <= types
        # a command from another socket: the ACK and the streams now go there
        udp_peer.sendto(MavlinkEncoder(1, 191).set_mode_command("HOLD"), ("127.0.0.1", server.offboard_port))
        replies: list[Any] = []

        def tick_peer(now: float) -> None:
            server.poll(now)
            replies.extend(drain(udp_peer, dec))

        assert run_until(
            lambda: any(m.get_type() == "COMMAND_ACK" for m in replies),
            2.0,
            tick=tick_peer,
            socks=[udp_peer, *server.sockets],
        )
        ack = next(decode_command_ack(m) for m in replies if m.get_type() == "COMMAND_ACK")
        assert ack == CommandAck(176, ACCEPTED, 0, 0, 1, 191)
        assert server.autopilot.mode == "HOLD"
        assert server.offboard_peer == udp_peer.getsockname()
    finally:
        server.close()
        listener.close()


def test_server_survives_garbage_and_rejects_bad_setpoints(udp_peer: socket.socket) -> None:
    vehicle = StubVehicle()
    server = SitlMavlinkServer(vehicle, offboard_local_port=0, offboard_remote=udp_peer.getsockname(), gcs_remote=None)
    dest = ("127.0.0.1", server.offboard_port)
    enc = MavlinkEncoder(1, 191)
    try:
        rng = np.random.default_rng(7)
        for n in (1, 5, 60, 280, 1400):
            udp_peer.sendto(rng.integers(0, 256, n, dtype=np.uint8).tobytes(), dest)
        good = enc.set_attitude_target(6.5, 0.1, 0)
        udp_peer.sendto(good[:-4], dest)  # truncated
        corrupt = bytearray(good)
        corrupt[15] ^= 0xFF
        udp_peer.sendto(bytes(corrupt), dest)  # bad CRC
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        nan_sp = mav.set_attitude_target_encode(0, 1, 1, SETPOINT_TYPE_MASK, [1, 0, 0, 0], 0, 0, 0.1, math.nan)
        udp_peer.sendto(bytes(nan_sp.pack(mav)), dest)
        udp_peer.sendto(enc.set_attitude_target(6.5, 0.1, 0, target_system=2), dest)  # another vehicle's
        udp_peer.sendto(enc.set_attitude_target(6.25, -0.05, 0), dest)  # finally a good one
        assert run_until(lambda: server.stats.setpoints >= 1, 2.0, tick=server.poll, socks=server.sockets), server.stats
        s = server.stats
        assert s.rx_datagrams == 10
        assert s.decode.bad_crc >= 1 and s.decode.truncated >= 1 and s.decode.garbage_runs >= 1
        assert s.decode.internal_errors == 0
        assert s.setpoints == 1 and s.setpoints_rejected == 1 and s.not_for_us == 1
        assert "non-finite" in (s.last_reject_reason or "")
        assert server.autopilot.last_setpoint == pytest.approx((6.25, -0.05), rel=1e-6)
        assert vehicle.flown == 0  # POSCTL: setpoints are streamed but not flown
        assert vehicle.last == (None, None)
    finally:
        server.close()


def test_time_boot_ms_is_each_control_instant_to_the_millisecond() -> None:
    """time_boot_ms rounds, so a control instant k * 25 ms is 25 k ms however its seconds were computed
    (truncation made e.g. 8.075 s = 323 * 25e6 ns / 1e9, or 0.2 s accumulated from 0.025 s steps, one ms
    early). The client's stamps on SET_ATTITUDE_TARGET round the same way."""
    from spiral_avoid.mavlink.client import OffboardClient

    server = SitlMavlinkServer(StubVehicle(), offboard_local_port=0, offboard_remote=("127.0.0.1", 9),
                               clock=lambda: 0.0)
    client = OffboardClient(0, clock=lambda: 0.0)
    try:
        assert server.time_boot_ms(0.35) == client.time_boot_ms(0.35) == 350
        assert server.time_boot_ms(323 * 25_000_000 / 1e9) == 8075
        acc = 0.0
        for k in range(1, 40_000):  # about 17 min of sim time at 40 Hz
            acc += 0.025
            ns = k * 25_000_000
            for t in (ns * 1e-9, ns / 1e9, acc, float(ns // 10**9) + 1e-9 * float(ns % 10**9)):
                assert server.time_boot_ms(t) == client.time_boot_ms(t) == 25 * k, (k, t)
    finally:
        server.close()
        client.close()
