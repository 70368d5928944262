"""OffboardClient <-> SitlMavlinkServer over real UDP on loopback (ephemeral ports, deadline-bounded loops)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.autopilot import OFFBOARD_LOST_TEXT, OFFBOARD_REJECTED_TEXT
from spiral_avoid.mavlink.client import (
    ClientUpdate,
    HandshakeState,
    LinkState,
    OffboardClient,
    OffboardHandshake,
    SendResult,
    run_offboard_handshake,
)
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.mavlink.testing import StubVehicle, run_until

F32_EPS = float(np.finfo(np.float32).eps)
HOVER_N = 6.47
CLOCK = time.monotonic


class Rig:
    """A client and a server on ephemeral loopback ports, pumped from the test's own loop."""

    def __init__(self, *, link_timeout_s: float = 3.0) -> None:
        self.vehicle = StubVehicle()
        self.client = OffboardClient(0, link_timeout_s=link_timeout_s)
        self.server: SitlMavlinkServer | None = None
        self.updates: list[ClientUpdate] = []
        self.start_server()

    def start_server(self, *, background: bool = False) -> SitlMavlinkServer:
        self.server = SitlMavlinkServer(
            self.vehicle,
            offboard_local_port=0,
            offboard_remote=("127.0.0.1", self.client.port),
            gcs_remote=None,
        )
        self.background = background
        if background:
            self.server.start()
        return self.server

    @property
    def srv(self) -> SitlMavlinkServer:
        assert self.server is not None
        return self.server

    def tick(self, now: float) -> None:
        if self.server is not None and not self.background:
            self.server.poll(now)
        self.updates.append(self.client.poll(now))

    def run_until(
        self, pred: Callable[[], bool], timeout_s: float, on_tick: Callable[[float], object] | None = None
    ) -> bool:
        def tick(now: float) -> None:
            if on_tick is not None:
                on_tick(now)
            self.tick(now)

        socks = [self.client.socket, *(self.server.sockets if self.server is not None else [])]
        return run_until(pred, timeout_s, tick=tick, socks=socks)

    def connect(self) -> None:
        assert self.run_until(
            lambda: self.client.link_state.state is LinkState.CONNECTED and self.client.local_position is not None, 3.0
        ), "client never connected"

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        self.client.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


class Streamer:
    """Sends the hover setpoint at a fixed rate from inside the pump loop."""

    def __init__(self, client: OffboardClient, rate_hz: float) -> None:
        self.client, self.period, self.next_t = client, 1.0 / rate_hz, -math.inf
        self.last_sent: float | None = None
        self.enabled = True

    def __call__(self, now: float) -> None:
        if self.enabled and now >= self.next_t:
            assert self.client.send_setpoint(HOVER_N, 0.05, now, now) is SendResult.SENT
            self.last_sent = now
            self.next_t = now + self.period


def ack_result(client: OffboardClient, command: int) -> int | None:
    rec = client.last_ack(command)
    return None if rec is None else rec.ack.result


def test_connects_and_decodes_telemetry(rig: Rig) -> None:
    rig.connect()
    c = rig.client
    events = [e for u in rig.updates for e in u.link_events]
    assert [(e.previous, e.state) for e in events] == [(LinkState.WAITING, LinkState.CONNECTED)]
    assert c.autopilot_address == ("127.0.0.1", rig.srv.offboard_port)
    assert c.mode == "POSCTL" and c.armed is False
    assert c.heartbeat is not None and c.heartbeat.mav_type == mavlink2.MAV_TYPE_QUADROTOR
    pos, att = c.local_position, c.attitude
    assert pos is not None and att is not None
    assert (pos.x, pos.y, pos.z) == (1.0, 2.0, -10.0)
    assert att.roll == pytest.approx(0.01, rel=F32_EPS) and att.pitch == pytest.approx(-0.02, rel=F32_EPS)
    # the client heartbeats back, so the server learns where the offboard peer is
    assert rig.run_until(lambda: rig.srv.offboard_peer == ("127.0.0.1", c.port), 2.0)
    status = c.link_state
    assert status.seconds_since_heartbeat is not None and status.seconds_since_heartbeat < 1.5


def test_offboard_refused_without_a_stream(rig: Rig) -> None:
    rig.connect()
    assert rig.client.request_offboard()
    assert rig.run_until(lambda: ack_result(rig.client, 176) is not None, 2.0)
    assert ack_result(rig.client, 176) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.run_until(lambda: any(r.status.text == OFFBOARD_REJECTED_TEXT for r in rig.client.statustexts), 1.0)
    assert rig.srv.autopilot.mode == "POSCTL" and rig.client.mode == "POSCTL"


def test_offboard_refused_with_a_1hz_stream(rig: Rig) -> None:
    rig.connect()
    streamer = Streamer(rig.client, 1.0)
    start = CLOCK()
    assert rig.run_until(lambda: rig.srv.stats.setpoints >= 3, 3.5, on_tick=streamer)
    assert CLOCK() - start >= 2.0
    assert rig.srv.autopilot.last_setpoint_t is not None
    assert rig.client.request_offboard()  # right after a setpoint
    assert rig.run_until(lambda: ack_result(rig.client, 176) is not None, 2.0, on_tick=streamer)
    assert ack_result(rig.client, 176) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.srv.autopilot.mode == "POSCTL"


def test_offboard_accepted_after_stream_then_failsafe_to_hold(rig: Rig) -> None:
    rig.connect()
    handshake = OffboardHandshake(rig.client, arm=True, stream_s=1.2)
    assert rig.run_until(
        lambda: handshake.status.state.done, 4.0, on_tick=lambda now: handshake.step(now, HOVER_N, 0.05)
    )
    assert handshake.status.state is HandshakeState.ACCEPTED, handshake.status
    assert handshake.status.result == mavlink2.MAV_RESULT_ACCEPTED
    streamer = Streamer(rig.client, 40.0)
    assert rig.run_until(lambda: rig.client.mode == "OFFBOARD" and rig.client.armed is True, 1.0, on_tick=streamer)
    assert rig.run_until(lambda: rig.vehicle.flown > 5, 1.0, on_tick=streamer)
    thrust, yaw_rate = rig.vehicle.last
    assert thrust is not None and yaw_rate is not None
    assert abs(thrust - HOVER_N) <= 13.0 * F32_EPS and abs(yaw_rate - 0.05) <= 0.05 * F32_EPS

    # the stream stops: PX4 falls back to Hold after COM_OF_LOSS_T
    streamer.enabled = False
    t_stop = streamer.last_sent
    assert t_stop is not None
    lost = [r for r in rig.client.statustexts if r.status.text == OFFBOARD_LOST_TEXT]
    assert not lost
    assert rig.run_until(lambda: any(r.status.text == OFFBOARD_LOST_TEXT for r in rig.client.statustexts), 2.5)
    t_text = next(r.t for r in rig.client.statustexts if r.status.text == OFFBOARD_LOST_TEXT)
    assert 1.0 < t_text - t_stop <= 1.0 + 0.2, t_text - t_stop
    ap = rig.srv.autopilot
    assert ap.failsafe_t is not None and ap.last_setpoint_t is not None
    assert 1.0 < ap.failsafe_t - ap.last_setpoint_t <= 1.0 + 0.2
    assert rig.run_until(lambda: rig.client.mode == "HOLD", 0.5)  # the mode change is heartbeated at once
    assert rig.vehicle.last == (None, None)  # the vehicle's own hold controller flies
    assert rig.client.armed is True


def test_blocking_handshake_against_a_background_server() -> None:
    r = Rig()
    r.srv.close()
    r.start_server(background=True)
    try:
        status = run_offboard_handshake(r.client, HOVER_N, 0.0, arm=True, stream_s=1.1, timeout_s=5.0)
        assert status.state is HandshakeState.ACCEPTED, status
        assert status.attempts == 1
        assert r.srv.autopilot.mode == "OFFBOARD" and r.srv.autopilot.armed
        assert r.srv.last_error is None
    finally:
        r.close()


def test_link_goes_lost_and_reconnects_when_heartbeats_return() -> None:
    r = Rig(link_timeout_s=1.5)
    r.srv.close()
    r.start_server(background=True)
    try:
        r.connect()
        old_port = r.srv.offboard_port
        r.srv.close()
        r.server = None
        t_stop = CLOCK()
        assert r.run_until(lambda: r.client.link_state.state is LinkState.LOST, 4.0)
        status = r.client.link_state
        assert status.seconds_since_heartbeat is not None and status.seconds_since_heartbeat > 1.5
        assert CLOCK() - t_stop < 1.5 + 1.0 + 0.5  # at most one heartbeat period late plus slack
        # it keeps listening: a restarted autopilot (on a new port) is picked up again
        r.start_server(background=True)
        assert r.run_until(lambda: r.client.link_state.state is LinkState.CONNECTED, 3.0)
        assert r.client.autopilot_address == ("127.0.0.1", r.srv.offboard_port) != ("127.0.0.1", old_port)
        events = [e for u in r.updates for e in u.link_events]
        assert [(e.previous, e.state) for e in events] == [
            (LinkState.WAITING, LinkState.CONNECTED),
            (LinkState.CONNECTED, LinkState.LOST),
            (LinkState.LOST, LinkState.CONNECTED),
        ]
        assert events[1].seconds_since_heartbeat is not None and events[1].seconds_since_heartbeat > 1.5
    finally:
        r.close()


def test_stale_future_and_invalid_commands_are_dropped_and_counted(rig: Rig) -> None:
    c = rig.client
    assert c.max_command_age_s == pytest.approx(3 * 0.025)
    now = CLOCK()
    assert c.send_setpoint(HOVER_N, 0.0, now, now) is SendResult.NO_LINK  # nobody heard yet
    rig.connect()
    now = CLOCK()
    assert c.send_setpoint(6.0, 0.0, now - 0.1, now) is SendResult.STALE
    assert c.send_setpoint(6.0, 0.0, now - 0.076, now) is SendResult.STALE
    assert c.send_setpoint(6.2, 0.0, now + 0.2, now) is SendResult.FUTURE
    assert c.send_setpoint(math.nan, 0.0, now, now) is SendResult.INVALID
    assert c.send_setpoint(6.3, math.inf, now, now) is SendResult.INVALID
    assert c.send_setpoint(6.1, 0.02, now - 0.074, now) is SendResult.SENT
    s = c.stats
    assert (s.dropped_stale, s.dropped_future, s.dropped_invalid, s.dropped_no_link, s.sent) == (2, 1, 2, 1, 1)
    assert rig.run_until(lambda: rig.srv.stats.setpoints >= 1, 1.0)
    deadline = CLOCK() + 0.2
    rig.run_until(lambda: CLOCK() > deadline, 0.5)
    assert rig.srv.stats.setpoints == 1 and rig.srv.stats.setpoints_rejected == 0
    last = rig.srv.autopilot.last_setpoint
    assert last is not None and abs(last[0] - 6.1) <= 13.0 * F32_EPS and last[1] == pytest.approx(0.02, rel=F32_EPS)
