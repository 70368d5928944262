"""Avoidance reports: the reporter's schedule (pure), and COLLISION / STATUSTEXT routed by the simulator
from the companion to a pymavlink ground station over real UDP."""

from __future__ import annotations

import math
import time
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.avoidance_report import (
    COLLISION_PERIOD_S,
    DECISION_WAIT_S,
    AvoidanceReporter,
    CollisionReport,
    TextReport,
)
from spiral_avoid.mavlink.client import LinkState, OffboardClient, SendResult
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.sitl import ROUTE_MAX_PER_S, SitlMavlinkServer
from spiral_avoid.mavlink.testing import StubVehicle, run_until

HIGH, NONE_LEVEL = mavlink2.MAV_COLLISION_THREAT_LEVEL_HIGH, mavlink2.MAV_COLLISION_THREAT_LEVEL_NONE
CLIMB_OR_DESCEND, NO_ACTION = mavlink2.MAV_COLLISION_ACTION_ASCEND_OR_DESCEND, mavlink2.MAV_COLLISION_ACTION_NONE


def run(reporter: AvoidanceReporter, t0: float, t1: float, dt: float = 0.025) -> list[tuple[float, Any]]:
    out = []
    for k in range(round((t1 - t0) / dt)):
        t = t0 + k * dt
        out += [(t, r) for r in reporter.due(t)]
    return out


def test_an_avoidance_is_reported_at_once_every_second_and_closed() -> None:
    rep = AvoidanceReporter()
    rep.on_mode("regular", 0.0)
    assert run(rep, 0.0, 1.0) == []
    rep.on_decision("above/convergent", "danger/convergent")
    rep.on_mode("avoiding", 1.0)
    during = run(rep, 1.0, 4.0)
    collisions = [(t, r) for t, r in during if isinstance(r, CollisionReport)]
    assert [round(t, 3) for t, _ in collisions] == [1.0, 2.0, 3.0]
    assert all(r == CollisionReport(1, CLIMB_OR_DESCEND, HIGH) for _, r in collisions)
    texts = [r for _, r in during if isinstance(r, TextReport)]
    assert texts == [TextReport(mavlink2.MAV_SEVERITY_WARNING, "Avoiding: above/convergent | danger/convergent")]
    assert all(len(r.text) <= 50 for r in texts)
    rep.on_mode("resolved", 4.0)
    after = run(rep, 4.0, 6.0)
    assert [r for _, r in after] == [
        CollisionReport(1, NO_ACTION, NONE_LEVEL),
        TextReport(mavlink2.MAV_SEVERITY_INFO, "Traffic avoided, regular flight"),
    ]
    rep.on_mode("avoiding", 10.0)  # a second avoidance has the next threat id
    assert run(rep, 10.0, 10.1)[0][1] == CollisionReport(2, CLIMB_OR_DESCEND, HIGH)


def test_without_a_decision_the_text_waits_then_goes_anyway() -> None:
    rep = AvoidanceReporter()
    rep.on_mode("avoiding", 0.0)
    texts = [(t, r) for t, r in run(rep, 0.0, 1.0) if isinstance(r, TextReport)]
    assert len(texts) == 1 and texts[0][0] == pytest.approx(DECISION_WAIT_S, abs=0.03)
    assert texts[0][1].text == "Avoiding traffic"


def test_a_flapping_mode_cannot_flood_the_link() -> None:
    rep = AvoidanceReporter()
    reports = []
    for k in range(400):  # 40 Hz of alternating modes for 10 s
        t = k * 0.025
        rep.on_mode("avoiding" if k % 2 else "regular", t)
        reports += rep.due(t)
    assert rep.avoidances <= 11 and rep.ignored_transitions >= 15  # one change per MIN_TRANSITION_S at most
    assert len(reports) <= 10 / COLLISION_PERIOD_S * 4 + 4


def test_companion_reports_reach_the_ground_station_with_their_own_ids() -> None:
    client = OffboardClient(0)
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    gcs_port = gcs.port.getsockname()[1]
    server = SitlMavlinkServer(StubVehicle(), offboard_local_port=0, offboard_remote=("127.0.0.1", client.port),
                               gcs_local_port=0, gcs_remote=("127.0.0.1", gcs_port))
    server.start()
    try:
        assert run_until(lambda: client.link_state.state is LinkState.CONNECTED, 3.0, tick=client.poll,
                         socks=[client.socket])
        assert client.send_collision(threat_id=7, action=CLIMB_OR_DESCEND, threat_level=HIGH) is SendResult.SENT
        assert client.send_statustext(mavlink2.MAV_SEVERITY_WARNING, "Avoiding: below/divergent | safe/divergent") \
            is SendResult.SENT
        got: dict[str, Any] = {}
        deadline = time.monotonic() + 3.0
        while len(got) < 2 and time.monotonic() < deadline:
            msg = gcs.recv_match(type=["COLLISION", "STATUSTEXT"], blocking=True, timeout=0.2)
            if msg is not None and msg.get_srcComponent() == 191:
                got[msg.get_type()] = msg
        assert set(got) == {"COLLISION", "STATUSTEXT"}, got
        col = got["COLLISION"]
        assert (col.id, col.action, col.threat_level, col.get_srcSystem()) == (7, CLIMB_OR_DESCEND, HIGH, 1)
        assert math.isnan(col.time_to_minimum_delta) and math.isnan(col.horizontal_minimum_delta)
        assert got["STATUSTEXT"].text == "Avoiding: below/divergent | safe/divergent"
        assert server.stats.collision_reports == 1 and server.last_collision is not None
        assert server.last_collision.id == 7
        # a foreign sender's report is not routed; a flood is capped per second
        foreign = MavlinkEncoder(42, 1).collision(threat_id=99, action=NO_ACTION, threat_level=NONE_LEVEL)
        for _ in range(3 * ROUTE_MAX_PER_S):
            client.socket.sendto(foreign, ("127.0.0.1", server.offboard_port))
            client.send_collision(threat_id=8, action=CLIMB_OR_DESCEND, threat_level=HIGH)
        assert run_until(lambda: server.rejection_counts().get("not_routed", 0) >= 3 * ROUTE_MAX_PER_S, 3.0)
        counts = server.rejection_counts()
        assert counts.get("route_flood", 0) >= ROUTE_MAX_PER_S
        assert server.stats.routed <= 2 + 2 * ROUTE_MAX_PER_S
        assert server.last_collision.id == 8
    finally:
        server.close()
        client.close()
        gcs.close()


def test_a_change_within_the_minimum_interval_is_held_not_lost() -> None:
    """The mode is published on change only: a resolution 0.3 s after the avoidance began must still be
    reported (once the interval has passed), or the ground station would show the threat forever."""
    rep = AvoidanceReporter()
    rep.on_mode("avoiding", 10.0)
    rep.on_mode("resolved", 10.3)
    reports = run(rep, 10.0, 13.0)
    closing = [(t, r) for t, r in reports if isinstance(r, CollisionReport) and r.threat_level == NONE_LEVEL]
    assert len(closing) == 1 and closing[0][0] == pytest.approx(10.5, abs=0.03)
    assert not rep.avoiding and rep.ignored_transitions == 1
    assert [r for t, r in reports if t > 10.6] == []  # no HIGH report after the closing one
    # the other way round: a new avoidance right after a resolution is reported, with the next id
    rep.on_mode("avoiding", 13.0)
    later = run(rep, 13.0, 14.0)
    assert next(r for _, r in later if isinstance(r, CollisionReport)) == CollisionReport(2, CLIMB_OR_DESCEND, HIGH)
    # a change undone within the interval is never reported
    rep2 = AvoidanceReporter()
    rep2.on_mode("avoiding", 0.0)
    rep2.on_mode("resolved", 0.1)
    rep2.on_mode("avoiding", 0.2)
    assert all(not (isinstance(r, CollisionReport) and r.threat_level == NONE_LEVEL) for _, r in run(rep2, 0.0, 2.0))
