"""The offboard setpoint stock PX4 flies, over real UDP: attitude + yaw rate + thrust reaches the
vehicle; the former yaw-rate-only mask (131) is ignored the way PX4 ignores it."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.client import HandshakeState, LinkState, OffboardClient, SendResult, run_offboard_handshake
from spiral_avoid.mavlink.constants import LEGACY_TYPE_MASK, SETPOINT_TYPE_MASK
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.mavlink.testing import StubVehicle, run_until

HOVER_N = 6.47


class Rig:
    """Client and server on ephemeral loopback ports; the server runs its own thread."""

    def __init__(self) -> None:
        self.vehicle = StubVehicle()
        self.client = OffboardClient(0)
        self.server = SitlMavlinkServer(
            self.vehicle, offboard_local_port=0, offboard_remote=("127.0.0.1", self.client.port), gcs_remote=None
        )
        self.server.start()

    def pump(
        self, pred: Callable[[], bool], timeout_s: float, on_tick: Callable[[float], object] | None = None
    ) -> bool:
        def tick(now: float) -> None:
            if on_tick is not None:
                on_tick(now)
            self.client.poll(now)

        return run_until(pred, timeout_s, tick=tick, socks=[self.client.socket])

    def connect(self) -> None:
        assert self.pump(
            lambda: self.client.link_state.state is LinkState.CONNECTED and self.client.attitude is not None, 3.0
        )

    def close(self) -> None:
        self.server.close()
        self.client.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def test_attitude_setpoint_flies_roll_pitch_yaw_rate_and_thrust(rig: Rig) -> None:
    rig.connect()
    status = run_offboard_handshake(rig.client, HOVER_N, 0.05, arm=True, timeout_s=8.0)
    assert status.state is HandshakeState.ACCEPTED, status
    assert rig.server.autopilot.mode == "OFFBOARD"
    assert rig.vehicle.last_attitude == pytest.approx((0.0, 0.0), abs=1e-6)  # None given: level

    roll, pitch = 0.12, -0.07
    yaw = rig.client.attitude.yaw if rig.client.attitude is not None else 0.0

    def send(now: float) -> None:
        attitude = (roll, pitch, yaw)
        assert rig.client.send_setpoint(6.3, -0.04, now, now, attitude=attitude) is SendResult.SENT

    def flying() -> bool:
        att = rig.vehicle.last_attitude
        return att is not None and abs(att[0] - roll) < 1e-6 and abs(att[1] - pitch) < 1e-6

    assert rig.pump(flying, 2.0, on_tick=send)
    thrust, yaw_rate = rig.vehicle.last
    assert thrust == pytest.approx(6.3, abs=13.0 * 1e-7) and yaw_rate == pytest.approx(-0.04, rel=1e-6)
    assert rig.server.stats.setpoints_ignored == 0 and rig.server.stats.setpoints_rejected == 0


def test_the_old_yaw_rate_only_mask_is_ignored_as_px4_ignores_it(rig: Rig) -> None:
    """Mask 131 (attitude and roll/pitch rates ignored): PX4 publishes no setpoint and no offboard
    proof of life, so OFFBOARD is refused however long the stream runs, and nothing ever flies."""
    rig.connect()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)

    def legacy(now: float) -> None:
        msg = mav.set_attitude_target_encode(0, 1, 1, LEGACY_TYPE_MASK, [1, 0, 0, 0], 0, 0, 0.05, 0.5)
        rig.client.socket.sendto(bytes(msg.pack(mav)), ("127.0.0.1", rig.server.offboard_port))

    start = time.monotonic()
    assert rig.pump(lambda: time.monotonic() - start >= 1.5, 3.0, on_tick=legacy) is True
    assert rig.server.stats.setpoints_ignored >= 20
    assert rig.server.stats.setpoints == 0 and rig.server.autopilot.last_setpoint is None
    assert rig.client.request_offboard()
    assert rig.pump(lambda: rig.client.last_ack(mavlink2.MAV_CMD_DO_SET_MODE) is not None, 2.0, on_tick=legacy)
    ack = rig.client.last_ack(mavlink2.MAV_CMD_DO_SET_MODE)
    assert ack is not None and ack.ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.server.autopilot.mode == "POSCTL" and rig.vehicle.flown == 0
    # PX4 says nothing on the link about such a message: no STATUSTEXT names it
    assert not any("131" in r.status.text or "type_mask" in r.status.text for r in rig.client.statustexts)
    assert rig.server.rejection_counts()["setpoint_ignored"] == rig.server.stats.setpoints_ignored


@pytest.mark.parametrize(
    ("type_mask", "fragment"),
    [
        (128, "body-rate"),
        (SETPOINT_TYPE_MASK | 4, "yaw rate ignored"),
        (SETPOINT_TYPE_MASK | 64, "throttle"),
    ],
)
def test_setpoints_px4_takes_but_the_sim_cannot_fly_are_refused_aloud(rig: Rig, type_mask: int, fragment: str) -> None:
    rig.connect()
    frame = MavlinkEncoder(1, 191).set_attitude_target(HOVER_N, 0.0, 0, type_mask=type_mask)
    rig.client.socket.sendto(frame, ("127.0.0.1", rig.server.offboard_port))
    assert rig.pump(lambda: any("rejected" in r.status.text.lower() for r in rig.client.statustexts), 2.0)
    assert rig.server.stats.setpoints_rejected == 1 and fragment in (rig.server.stats.last_reject_reason or "")
    assert rig.server.autopilot.last_setpoint is None  # refused: not even stored as the last setpoint
