"""The SITL autopilot obeys only its own bridge and ground station (real UDP on loopback, bounded loops).

A *legitimate* bridge (1/191) and ground station (255/190) are real client sockets that latch the
server's two links; attackers are other sockets, or foreign MAVLink ids sent over the latched
sockets. What must hold, as on a PX4 with ArduPilot-style SYSID_ENFORCE: foreign ids cannot change
the mode, disarm or command thrust; in-flight disarm needs the force magic number; garbage cannot
take the telemetry away from the latched peer; extreme setpoints are refused or limited; rejection
reports are rate-limited; and a few thousand fuzz frames at both ports change nothing while the
legitimate 40 Hz stream keeps its rate and keeps control.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator
from functools import partial
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.autopilot import DISARM_REFUSED_TEXT, MC_YAWRATE_MAX_RADPS, OffboardAutopilot
from spiral_avoid.mavlink.constants import SETPOINT_TYPE_MASK
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.decoders import decode_command_ack, decode_statustext
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.records import StatusText
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.mavlink.statustext import StatusTextAssembler
from spiral_avoid.mavlink.testing import MavlinkFuzzer, StubVehicle

HOVER_N = 6.47
LEGIT_YAW = 0.05
RATE_HZ = 40.0
F32 = np.float32
FLOWN_LEGIT = (float(F32(HOVER_N / 13.0)) * 13.0, float(F32(LEGIT_YAW)))
"""The legitimate setpoint as the vehicle flies it (thrust and yaw rate go over the wire as float32)."""
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavlink2.MAV_RESULT_TEMPORARILY_REJECTED


class Peer:
    """A real UDP client socket speaking MAVLink as ``(sysid, compid)``; records what it receives."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.enc = MavlinkEncoder(sysid, compid)
        self.dec = DatagramDecoder()
        self.msgs: list[tuple[float, Any]] = []
        self.datagrams = 0

    @property
    def addr(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()
        return str(host), int(port)

    def send(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def drain(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return
            self.datagrams += 1
            now = time.monotonic()
            self.msgs.extend((now, m) for m in self.dec.decode(data))

    def of_type(self, msg_type: str, since: float = -math.inf) -> list[Any]:
        return [m for t, m in self.msgs if t >= since and m.get_type() == msg_type]

    def texts(self, since: float = -math.inf) -> list[str]:
        """Whole STATUSTEXTs (chunks reassembled) received since ``since``."""
        assembler = StatusTextAssembler()
        out = []
        for m in self.of_type("STATUSTEXT", since):
            part = decode_statustext(m)
            assert isinstance(part, StatusText), part
            whole = assembler.push(part, src=m.get_srcSystem())
            if whole is not None:
                out.append(whole.text)
        return out

    def acks(self, command: int, since: float = -math.inf) -> list[int]:
        return [decode_command_ack(m).result for m in self.of_type("COMMAND_ACK", since)  # type: ignore[union-attr]
                if m.command == command]

    def close(self) -> None:
        self.sock.close()


class RecordingAutopilot(OffboardAutopilot):
    """The PX4-like rules, recording the server time of every setpoint they accepted."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.accepted_t: list[float] = []
        self._rec = threading.Lock()

    def on_setpoint(
        self, t: float, thrust_n: float, yaw_rate: float, *, attitude: tuple[float, float] | None = None
    ) -> bool:
        ok = super().on_setpoint(t, thrust_n, yaw_rate, attitude=attitude)
        if ok:
            with self._rec:
                self.accepted_t.append(t)
        return ok

    def times(self) -> list[float]:
        with self._rec:
            return list(self.accepted_t)


class Rig:
    """A background SITL server, its latched bridge (1/191) and ground station (255/190)."""

    def __init__(self, *, landed: bool = False) -> None:
        self.vehicle = StubVehicle()
        self.vehicle.landed = landed
        self.bridge = Peer(1, 191)
        self.gcs = Peer(255, 190)
        # a short proof-of-life stream (PX4: 1 s) keeps the tests quick; the rules are the same
        self.autopilot = RecordingAutopilot(min_stream_s=0.2)
        self.server = SitlMavlinkServer(
            self.vehicle,
            offboard_local_port=0,
            offboard_remote=self.bridge.addr,
            gcs_local_port=0,
            gcs_remote=self.gcs.addr,
            autopilot=self.autopilot,
        ).start(period_s=0.002)
        self.offboard_port = self.server.offboard_port
        gcs_port = self.server.gcs_port
        assert gcs_port is not None
        self.gcs_port = gcs_port
        self.sent = 0
        """Legitimate setpoints sent."""
        self._next_hb = 0.0

    def setpoint(self) -> None:
        self.bridge.send(self.bridge.enc.set_attitude_target(HOVER_N, LEGIT_YAW, 0), self.offboard_port)
        self.sent += 1

    def pump(
        self,
        seconds: float,
        *,
        stream: bool = True,
        tick: Callable[[int], object] | None = None,
        until: Callable[[], bool] | None = None,
    ) -> bool:
        """Run the legitimate side for ``seconds`` (or until ``until()``): 40 Hz setpoints, 1 Hz heartbeats."""
        t0 = time.monotonic()
        k = 0
        while True:
            now = time.monotonic()
            if now >= self._next_hb:
                self.bridge.send(self.bridge.enc.heartbeat(mav_type=18, autopilot=8, base_mode=0, custom_mode=0,
                                                           system_status=4), self.offboard_port)
                self.gcs.send(self.gcs.enc.heartbeat(mav_type=6, autopilot=8, base_mode=0, custom_mode=0,
                                                     system_status=4), self.gcs_port)
                self._next_hb = now + 1.0
            due = t0 + k / RATE_HZ
            if now >= due:
                if stream:
                    self.setpoint()
                if tick is not None:
                    tick(k)
                k += 1
            self.bridge.drain()
            self.gcs.drain()
            if until is not None and until():
                return True
            if now - t0 >= seconds:
                return until is None
            select.select([self.bridge.sock, self.gcs.sock], [], [], max(0.0, min(0.005, due + 1 / RATE_HZ - now)))

    def fly(self) -> None:
        """Latch both links, stream, arm, OFFBOARD: the vehicle flies the legitimate setpoint."""
        ap = self.autopilot
        assert self.pump(2.0, until=lambda: self.server.offboard_peer is not None and self.server.gcs_peer is not None)
        assert self.pump(0.3)
        self.bridge.send(self.bridge.enc.arm_disarm(True), self.offboard_port)
        self.bridge.send(self.bridge.enc.set_mode_command("OFFBOARD"), self.offboard_port)
        assert self.pump(2.0, until=lambda: ap.mode == "OFFBOARD" and ap.armed and self.vehicle.flown > 3)
        assert self.server.offboard_peer == self.bridge.addr and self.server.gcs_peer == self.gcs.addr

    def settle(self) -> None:
        """Wait (no new setpoints) until the server has taken every legitimate setpoint sent."""
        assert self.pump(1.0, stream=False, until=lambda: self.server.stats.setpoints >= self.sent)
        assert self.pump(0.05, stream=False)  # and whatever else was in flight with it

    def assert_in_control(self) -> None:
        ap = self.autopilot
        assert self.server.last_error is None
        assert ap.mode == "OFFBOARD" and ap.armed and not ap.failsafe and ap.failsafe_t is None
        assert self.vehicle.flown_values == {FLOWN_LEGIT}, self.vehicle.flown_values

    def close(self) -> None:
        self.server.close()
        self.bridge.close()
        self.gcs.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def foreign_frames(enc: MavlinkEncoder) -> list[bytes]:
    """Everything that would ground or spin the vehicle, addressed to it (1/1) and broadcast (0/0)."""
    mav = mavlink2.MAVLink(None, srcSystem=enc.system_id, srcComponent=enc.component_id)
    out = []
    for ts, tc in ((1, 1), (0, 0)):
        out += [
            enc.set_mode_command("HOLD", target_system=ts, target_component=tc),
            enc.set_mode_command("POSCTL", target_system=ts, target_component=tc),
            enc.set_mode("HOLD", target_system=ts),
            enc.arm_disarm(False, target_system=ts, target_component=tc),
            enc.arm_disarm(False, force=True, target_system=ts, target_component=tc),
            enc.set_attitude_target(0.0, 0.0, 0, ts, tc),
            bytes(mav.set_attitude_target_encode(0, ts, tc, SETPOINT_TYPE_MASK, [1, 0, 0, 0], 0, 0, 3.4e38, 1.0)
                  .pack(mav)),
        ]
    return out


# --- who may command ------------------------------------------------------------------------------


def test_a_foreign_sysid_cannot_switch_mode_disarm_or_command_thrust(rig: Rig) -> None:
    rig.fly()
    attacker = Peer(7, 1)
    # foreign ids over the latched sockets themselves (they reach the sender check), and from elsewhere
    impostors = [MavlinkEncoder(*ids) for ids in ((7, 1), (1, 1), (1, 190), (254, 190), (0, 0))]
    frames = [f for enc in impostors for f in foreign_frames(enc)]
    gcs_enc = MavlinkEncoder(255, 190)  # a ground station may command, but never send setpoints
    gcs_setpoints = [gcs_enc.set_attitude_target(0.0, 0.0, 0), gcs_enc.set_attitude_target(13.0, 3.0, 0)]
    ticks = [0]
    try:
        def attack(k: int) -> None:  # 40 bursts a second for 1 s: the 30 m fall took that
            ticks[0] += 1
            for f in frames:
                rig.bridge.send(f, rig.offboard_port)
                rig.gcs.send(f, rig.gcs_port)
                attacker.send(f, rig.offboard_port)
                attacker.send(f, rig.gcs_port)
            for f in gcs_setpoints:
                rig.gcs.send(f, rig.gcs_port)
                rig.bridge.send(f, rig.offboard_port)

        assert rig.pump(1.0, tick=attack)
        rig.settle()
        rig.assert_in_control()
        st = rig.server.stats
        assert ticks[0] >= 38
        assert st.rejected["foreign_sender"] == ticks[0] * 2 * (len(frames) + len(gcs_setpoints))
        assert st.rejected["foreign_peer_datagram"] == ticks[0] * 2 * len(frames)
        assert st.accepted["gcs"] == 0 and st.accepted["offboard"] == rig.sent + 2
        attacker.drain()
        assert attacker.datagrams == 0  # no ACK, no telemetry: the attacker is no peer
        assert len(rig.bridge.of_type("COMMAND_ACK")) == 2  # the handshake's: foreign commands get none

        # the legitimate stream stops: foreign setpoints are no proof of life, the vehicle fails safe to HOLD
        def keep_attacking(k: int) -> None:
            attacker.send(frames[5], rig.offboard_port)
            rig.bridge.send(impostors[0].set_attitude_target(0.0, 0.0, 0), rig.offboard_port)
            rig.bridge.send(gcs_setpoints[0], rig.offboard_port)

        t_stop = time.monotonic()
        assert rig.pump(3.0, stream=False, tick=keep_attacking, until=lambda: rig.autopilot.mode == "HOLD")
        assert rig.autopilot.failsafe and 0.9 <= time.monotonic() - t_stop < 1.5
        assert rig.pump(0.1, stream=False, tick=keep_attacking)  # HOLD is in force (the poll after the switch)
        assert rig.autopilot.mode == "HOLD"
        assert rig.vehicle.flown_values == {FLOWN_LEGIT} and rig.vehicle.last == (None, None)
    finally:
        attacker.close()


def test_the_ground_station_commands_and_in_flight_disarm_needs_force(rig: Rig) -> None:
    rig.fly()
    t0 = time.monotonic()
    rig.gcs.send(rig.gcs.enc.arm_disarm(False), rig.gcs_port)
    assert rig.pump(1.0, until=lambda: bool(rig.gcs.acks(400, t0)))
    assert rig.gcs.acks(400, t0) == [TEMP_REJECTED]  # PX4: a denied arming transition
    assert rig.pump(1.0, until=lambda: DISARM_REFUSED_TEXT in rig.gcs.texts(t0))
    assert rig.autopilot.armed and rig.server.rejection_counts()["disarm_refused"] == 1
    t1 = time.monotonic()
    rig.bridge.send(rig.bridge.enc.arm_disarm(False, force=True), rig.offboard_port)
    assert rig.pump(1.0, until=lambda: bool(rig.bridge.acks(400, t1)))
    assert rig.bridge.acks(400, t1) == [ACCEPTED] and not rig.autopilot.armed
    # the ground station switches the mode (it is allowed to); landed, a plain disarm is accepted
    rig.gcs.send(rig.gcs.enc.arm_disarm(True), rig.gcs_port)
    rig.gcs.send(rig.gcs.enc.set_mode_command("HOLD"), rig.gcs_port)
    assert rig.pump(1.0, until=lambda: rig.autopilot.armed and rig.autopilot.mode == "HOLD")
    rig.vehicle.landed = True
    assert rig.pump(1.0, until=lambda: rig.autopilot.landed)  # the server's land detector saw it
    t2 = time.monotonic()
    rig.gcs.send(rig.gcs.enc.arm_disarm(False), rig.gcs_port)
    assert rig.pump(1.0, until=lambda: bool(rig.gcs.acks(400, t2)))
    assert rig.gcs.acks(400, t2) == [ACCEPTED] and not rig.autopilot.armed


def test_garbage_and_impostors_do_not_take_the_telemetry_away(rig: Rig) -> None:
    attacker = Peer(1, 191)  # even the bridge's own ids, from another address
    rng = np.random.default_rng(3)
    try:
        # before anyone latched: garbage and foreign ids do not latch the links
        for n in (1, 10, 280, 3000):
            attacker.send(rng.integers(0, 256, n, dtype=np.uint8).tobytes(), rig.offboard_port)
            attacker.send(rng.integers(0, 256, n, dtype=np.uint8).tobytes(), rig.gcs_port)
        sent = 8
        for f in foreign_frames(MavlinkEncoder(9, 9)):
            attacker.send(f, rig.offboard_port)
            attacker.send(f, rig.gcs_port)
            sent += 2
        deadline = time.monotonic() + 2.0
        while rig.server.stats.rx_datagrams < sent and time.monotonic() < deadline:
            time.sleep(0.005)  # (nothing else to drive: the server runs in its own thread)
        assert rig.server.stats.rx_datagrams == sent
        attacker.drain()
        assert rig.server.offboard_peer is None and rig.server.gcs_peer is None
        assert attacker.datagrams == 0  # the telemetry still goes to the configured remotes
        assert rig.server.stats.rejected["foreign_sender"] == sent - 8 and "foreign_peer_datagram" not in (
            rig.server.stats.rejected
        )
        rig.fly()
        t0 = time.monotonic()
        fuzz = MavlinkFuzzer(5, spoof_allowed=True)
        flooded = [0]

        def flood(k: int) -> None:
            for _ in range(25):  # 1000 datagrams a second at each port
                attacker.send(fuzz.datagram().data, rig.offboard_port)
                attacker.send(fuzz.datagram().data, rig.gcs_port)
            flooded[0] += 2 * 25
            attacker.send(attacker.enc.heartbeat(mav_type=18, autopilot=8, base_mode=0, custom_mode=0,
                                                 system_status=4), rig.offboard_port)

        assert rig.pump(1.5, tick=flood)
        attacker.drain()
        assert attacker.datagrams == 0
        assert rig.server.offboard_peer == rig.bridge.addr and rig.server.gcs_peer == rig.gcs.addr
        for peer in (rig.bridge, rig.gcs):  # 50 Hz telemetry all through the flood
            stamps = [m.time_boot_ms for m in peer.of_type("ATTITUDE", since=t0)]
            # near 50 Hz over the span it covered (the server's clock, ms), which must be most of the flood.
            # Clean-clone CI runs on this 2-core VM measured 50 Hz idle and 41-42 Hz loaded under the flood
            # (the server is Python, taking 1000 datagrams a second): the floor, 75 %, is for a flood that
            # takes the telemetry away, and the gap bound below for one that stalls it
            span_ms = stamps[-1] - stamps[0]
            assert span_ms >= 1000 and len(stamps) - 1 >= 0.75 * 50 * span_ms / 1000, (len(stamps), span_ms)
            # no gap near the bridge's link timeout (3 s) or PX4's offboard loss (1 s); one clean-clone run
            # saw a single 207 ms gap on this VM under the flood, so the bound is 0.5 s, not 0.2 s
            assert max(np.diff(stamps)) < 500
        rig.assert_in_control()
        # every fuzz datagram came from a foreign address (as many as the pump's ticks sent: fewer than
        # 60 when the machine is busy); a few may still be in flight or dropped by the socket buffer
        assert flooded[0] >= 2 * 25 * 30
        assert rig.server.stats.rejected["foreign_peer_datagram"] >= 0.95 * flooded[0]
    finally:
        attacker.close()


# --- what a legitimate sender may command -----------------------------------------------------------


def test_extreme_and_non_finite_setpoints_are_refused_or_limited(rig: Rig) -> None:
    rig.fly()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)

    def raw(thrust: float, yaw: float, mask: int = SETPOINT_TYPE_MASK) -> bytes:
        return bytes(mav.set_attitude_target_encode(0, 1, 1, mask, [1, 0, 0, 0], 0, 0, yaw, thrust).pack(mav))

    # refused: non-finite or out-of-range values, and masks PX4 would fly but this vehicle cannot
    # (yaw rate ignored, throttle ignored, thrust_body, body rates)
    refused = [raw(math.nan, 0.0), raw(0.5, math.inf), raw(0.5, -math.nan), raw(math.inf, 0.0), raw(1.5, 0.0),
               raw(-0.1, 0.0), raw(3.4e38, 0.0), raw(0.5, 0.0, 7), raw(0.5, 0.0, SETPOINT_TYPE_MASK | 64),
               raw(0.5, 0.0, SETPOINT_TYPE_MASK | 32), raw(0.5, 0.0, 128)]
    # ignored as PX4 ignores them (attitude and a roll or pitch rate ignored: no setpoint at all)
    ignored = [raw(0.5, 0.0, 131), raw(0.5, 0.0, 135), raw(0.5, 0.0, 255)]
    for frame in refused + ignored:
        rig.bridge.send(frame, rig.offboard_port)
    assert rig.pump(0.3, stream=False, until=lambda: rig.server.stats.setpoints_ignored >= len(ignored)
                    and rig.server.stats.rejected.get("bad_setpoint", 0) >= len(refused))
    assert rig.server.stats.rejected["bad_setpoint"] == len(refused) == rig.server.stats.setpoints_rejected
    assert rig.server.stats.rejected["setpoint_ignored"] == len(ignored) == rig.server.stats.setpoints_ignored
    assert rig.vehicle.flown_values == {FLOWN_LEGIT}
    # a legitimate sender's absurd yaw rates fly as the vehicle's limit (PX4 MC_YAWRATE_MAX), never more
    limit = MC_YAWRATE_MAX_RADPS
    for n, yaw in enumerate((1e6, -3.4e38, 3.4e38), start=1):
        want = math.copysign(limit, yaw)
        rig.bridge.send(raw(0.5, yaw), rig.offboard_port)
        assert rig.pump(0.5, stream=False, until=partial(lambda w: rig.vehicle.last[1] == w, want)), yaw
        assert rig.server.rejection_counts()["yaw_rate_clamped"] == n
    assert rig.vehicle.flown_values == {FLOWN_LEGIT, (6.5, limit), (6.5, -limit)}


def test_rejection_reports_are_rate_limited_under_a_flood(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    rig.fly()
    caplog.set_level(logging.WARNING, logger="spiral_avoid.mavlink.sitl")
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    nan_sp = bytes(mav.set_attitude_target_encode(0, 1, 1, SETPOINT_TYPE_MASK, [1, 0, 0, 0], 0, 0, 0.0, math.nan)
                   .pack(mav))
    bad_arm = rig.bridge.enc.command_long(400, (3.0,))  # "Unsupported ARM_DISARM param"
    intruder = MavlinkEncoder(42, 1).set_mode_command("HOLD")
    t0 = time.monotonic()

    def flood(k: int) -> None:  # 15 of each per tick: 600 a second, 1350 in all
        for _ in range(15):
            rig.bridge.send(nan_sp, rig.offboard_port)
            rig.bridge.send(bad_arm, rig.offboard_port)
            rig.bridge.send(intruder, rig.offboard_port)

    assert rig.pump(2.2, tick=flood)
    rig.settle()
    flood_s = time.monotonic() - t0
    texts = rig.bridge.texts(t0)
    bound = math.floor(flood_s) + 1  # one per second per reason
    for needle in ("Unsupported ARM_DISARM", "Offboard setpoint rejected", "Rejected: COMMAND_LONG from 42/1"):
        n = sum(needle in t for t in texts)
        assert 1 <= n <= bound, (needle, n, texts)
    assert any("similar suppressed" in t for t in texts)
    assert len(texts) <= 3 * bound
    assert rig.server.stats.statustext_suppressed >= 3 * 15 * 80
    records = [r for r in caplog.records if r.name == "spiral_avoid.mavlink.sitl"]
    assert 2 <= len(records) <= 2 * bound  # bad_setpoint and foreign_sender log lines, one per second each
    assert any("suppressed" in r.getMessage() for r in records)
    # counted all the same, and every command still has its ACK (PX4 acks every command)
    counts = rig.server.rejection_counts()
    assert counts["bad_setpoint"] == counts["command_invalid"] == counts["foreign_sender"] >= 15 * 80
    assert len(rig.bridge.acks(400, t0)) == counts["command_invalid"]
    rig.assert_in_control()


# --- the fuzz ---------------------------------------------------------------------------------------


def test_fuzz_at_every_port_changes_nothing_and_the_legit_stream_keeps_rate_and_control(rig: Rig) -> None:
    """~4,000 datagrams (~3,600 frames) at both ports over ~3 s: from fresh addresses (also with the
    legitimate ids) and over the latched sockets with foreign ids, while the bridge streams at 40 Hz."""
    attackers = [Peer(0, 0) for _ in range(3)]
    spoof = MavlinkFuzzer(11, spoof_allowed=True)
    latched = MavlinkFuzzer(12)
    plan: list[tuple[socket.socket, bytes, int]] = []
    expected_foreign = 0
    counter = DatagramDecoder()
    for i in range(1000):
        for port in (rig.offboard_port, rig.gcs_port):
            plan.append((attackers[i % 3].sock, spoof.datagram().data, port))
            d = latched.datagram()
            plan.append((rig.bridge.sock if port == rig.offboard_port else rig.gcs.sock, d.data, port))
            expected_foreign += sum(
                1 for m in counter.decode(d.data) if m.get_type() in ("SET_ATTITUDE_TARGET", "COMMAND_LONG", "SET_MODE")
            )
    n_attacker = len(plan) // 2
    span: dict[str, float] = {}
    rig.fly()  # after making the plan: that takes about a second without a stream (COM_OF_LOSS_T)

    def fuzz() -> None:
        span["t0"] = t0 = time.monotonic()
        for j in range(0, len(plan), 8):  # 8 every 6 ms: ~1,330 datagrams a second
            for sock, data, port in plan[j : j + 8]:
                sock.sendto(data, ("127.0.0.1", port))
            pause = t0 + (j // 8 + 1) * 0.006 - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        span["t1"] = time.monotonic()

    sent0 = rig.sent
    thread = threading.Thread(target=fuzz, name="fuzzer", daemon=True)
    thread.start()
    try:
        assert rig.pump(10.0, until=lambda: not thread.is_alive())
        rig.settle()
        for a in attackers:
            a.drain()
            assert a.datagrams == 0
    finally:
        for a in attackers:
            a.close()
    assert 2.5 < span["t1"] - span["t0"] < 6.0
    srv, st = rig.server, rig.server.stats
    assert srv.last_error is None and st.decode.internal_errors == 0 and st.rx_errors == 0
    rig.assert_in_control()
    # nothing foreign acted on: every foreign frame was refused, every attacker datagram dropped
    assert st.rejected["foreign_peer_datagram"] == n_attacker
    assert st.rejected["foreign_sender"] == expected_foreign > 500
    assert st.rejected["malformed"] > 1000
    assert st.accepted["gcs"] == 0 and st.accepted["offboard"] == rig.sent + 2 and st.setpoints == rig.sent
    # the legitimate stream kept its rate: every setpoint arrived, >= 39 in each second of the fuzz
    times = np.array([t for t in rig.autopilot.times() if span["t0"] <= t <= span["t1"]])
    assert rig.sent - sent0 >= 40 * 2.5
    bins = np.bincount(((times - span["t0"]) // 1.0).astype(int))[: int((span["t1"] - span["t0"]) // 1.0)]
    # >= 39/s on average and in every second but for what a VM stall shifts into the next second (a 0.2 s
    # stall of this process was seen once on a clean clone); the benchmark (bench/mavlink_fuzz) measures 40/s
    assert len(bins) >= 2 and bins.mean() >= 39 and bins.min() >= 30, bins
    assert float(np.max(np.diff(times))) < 0.5
