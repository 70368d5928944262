"""A pymavlink ground station connects to the SITL server the way QGroundControl does, over real UDP.

Sequence (QGC's ``InitialConnectStateMachine``, reduced): HEARTBEAT, AUTOPILOT_VERSION by
MAV_CMD_REQUEST_MESSAGE, the status streams, the parameter list, then reading and writing one.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.autopilot import OffboardAutopilot, ParameterTable, SetOutcome, constant_parameter
from spiral_avoid.mavlink.constants import MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32
from spiral_avoid.mavlink.datagram import DatagramDecoder, decode_datagram
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.param_wire import param_from_wire, param_to_wire
from spiral_avoid.mavlink.records import CommandLong
from spiral_avoid.mavlink.signing import SigningConfig
from spiral_avoid.mavlink.sitl import (
    DEFAULT_HOME,
    EARTH_RADIUS_M,
    PARAM_BURST,
    SitlMavlinkServer,
    ned_to_global,
)
from spiral_avoid.mavlink.testing import StubVehicle, run_until

ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
DENIED = mavlink2.MAV_RESULT_DENIED
REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE
EXTRA = [constant_parameter("SIM_MASS_KG", 0.66, description="test")]


def recv(gcs: Any, msg_type: str, pred: Callable[[Any], bool] = lambda m: True, timeout: float = 3.0) -> Any:
    """The first ``msg_type`` message satisfying ``pred`` within ``timeout`` s (others are skipped)."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = gcs.recv_match(type=msg_type, blocking=True, timeout=left)
        if msg is not None and pred(msg):
            return msg
    raise AssertionError(f"no matching {msg_type} within {timeout} s")


def value_of(msg: Any) -> float:
    """A PARAM_VALUE's value, byte-wise decoded as PX4 encodes INT32."""
    return param_from_wire(float(msg.param_value), int(msg.param_type))


def request(gcs: Any, msg_id: int) -> None:
    gcs.mav.command_long_send(1, 1, REQUEST_MESSAGE, 0, float(msg_id), 0, 0, 0, 0, 0, 0)


@pytest.fixture
def connected() -> Iterator[tuple[Any, SitlMavlinkServer, StubVehicle]]:
    """A server with a GCS link and a pymavlink GCS (sysid 255) that has seen its HEARTBEAT and sent one."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    vehicle = StubVehicle()
    server = SitlMavlinkServer(
        vehicle,
        offboard_local_port=0,
        offboard_remote=("127.0.0.1", 9),
        gcs_local_port=0,
        gcs_remote=("127.0.0.1", gcs.port.getsockname()[1]),
        parameters=EXTRA,
    ).start()
    try:
        hb = recv(gcs, "HEARTBEAT", lambda m: m.get_srcSystem() == 1)
        assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4 and hb.type == mavlink2.MAV_TYPE_QUADROTOR
        gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert run_until(lambda: server.gcs_peer is not None, 2.0), "the GCS link did not latch the ground station"
        yield gcs, server, vehicle
        assert server.last_error is None
    finally:
        server.close()
        gcs.close()


def test_qgc_connection_sequence_autopilot_version_and_status_streams(
    connected: tuple[Any, SitlMavlinkServer, StubVehicle],
) -> None:
    gcs, server, vehicle = connected
    request(gcs, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    version = recv(gcs, "AUTOPILOT_VERSION")
    ack = recv(gcs, "COMMAND_ACK", lambda m: m.command == REQUEST_MESSAGE)
    assert ack.result == ACCEPTED and (ack.target_system, ack.target_component) == (255, 190)
    caps = int(version.capabilities)
    for bit in ("MAVLINK2", "PARAM_FLOAT", "PARAM_ENCODE_BYTEWISE", "SET_ATTITUDE_TARGET"):
        assert caps & getattr(mavlink2, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    for bit in ("COMMAND_INT", "MISSION_INT", "FTP", "PARAM_ENCODE_C_CAST"):  # not implemented: not claimed
        assert not caps & getattr(mavlink2, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert (version.flight_sw_version >> 24, (version.flight_sw_version >> 16) & 0xFF) == (0, 1)  # 0.1.0

    # the older capabilities command gets the same answer
    gcs.mav.command_long_send(1, 1, mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0)
    assert recv(gcs, "AUTOPILOT_VERSION").capabilities == caps
    assert recv(gcs, "COMMAND_ACK", lambda m: m.command == 520).result == ACCEPTED

    # HOME_POSITION on request; a message the server cannot make is DENIED (PX4)
    request(gcs, mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
    home = recv(gcs, "HOME_POSITION")
    assert recv(gcs, "COMMAND_ACK", lambda m: m.command == REQUEST_MESSAGE).result == ACCEPTED
    assert (home.latitude, home.longitude, home.altitude) == (473977420, 85455940, 488000)
    assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
    request(gcs, 9999)
    assert recv(gcs, "COMMAND_ACK", lambda m: m.command == REQUEST_MESSAGE).result == DENIED
    assert server.rejection_counts().get("request_denied") == 1

    status = recv(gcs, "SYS_STATUS")
    assert status.onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    assert status.onboard_control_sensors_health == status.onboard_control_sensors_present
    assert not status.onboard_control_sensors_present & mavlink2.MAV_SYS_STATUS_SENSOR_GPS  # none simulated
    assert status.battery_remaining == -1
    ext = recv(gcs, "EXTENDED_SYS_STATE")
    assert ext.vtol_state == mavlink2.MAV_VTOL_STATE_MC and ext.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR

    # GLOBAL_POSITION_INT: the stub hovers at NED (1, 2, -10) m with v = (0.1, 0, 0) m/s
    gpi = recv(gcs, "GLOBAL_POSITION_INT")
    north_deg = math.degrees(1.0 / EARTH_RADIUS_M)
    east_deg = math.degrees(2.0 / (EARTH_RADIUS_M * math.cos(math.radians(DEFAULT_HOME.lat_deg))))
    assert abs(gpi.lat - round((DEFAULT_HOME.lat_deg + north_deg) * 1e7)) <= 1
    assert abs(gpi.lon - round((DEFAULT_HOME.lon_deg + east_deg) * 1e7)) <= 1
    assert (gpi.alt, gpi.relative_alt, gpi.vx, gpi.vy, gpi.vz) == (498000, 10000, 10, 0, 0)
    assert 0 <= gpi.hdg < 36000

    # invalid telemetry: sensors unhealthy, and no position claimed
    vehicle.valid = False
    status = recv(gcs, "SYS_STATUS", lambda m: m.onboard_control_sensors_health == 0, timeout=3.0)
    assert status.onboard_control_sensors_present != 0


def test_parameter_list_read_and_set_as_a_ground_station(
    connected: tuple[Any, SitlMavlinkServer, StubVehicle],
) -> None:
    gcs, server, _ = connected
    gcs.mav.param_request_list_send(1, 0)  # QGC addresses MAV_COMP_ID_ALL
    seen: dict[int, Any] = {}
    count = None
    deadline = time.monotonic() + 5.0
    while (count is None or len(seen) < count) and time.monotonic() < deadline:
        msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is None:
            continue
        count = int(msg.param_count) if count is None else count
        assert msg.param_count == count and 0 <= msg.param_index < count
        assert msg.param_index not in seen, f"index {msg.param_index} sent twice"
        seen[int(msg.param_index)] = msg
    assert count is not None and len(seen) == count == len(server.parameters)
    by_name = {m.param_id: m for m in seen.values()}
    assert set(by_name) == {"COM_OF_LOSS_T", "MC_YAWRATE_MAX", "MAV_SYS_ID", "MAV_TYPE", "SIM_MASS_KG"}
    assert by_name["MAV_SYS_ID"].param_type == MAV_PARAM_TYPE_INT32 and value_of(by_name["MAV_SYS_ID"]) == 1.0
    assert value_of(by_name["MAV_TYPE"]) == mavlink2.MAV_TYPE_QUADROTOR
    assert by_name["COM_OF_LOSS_T"].param_type == MAV_PARAM_TYPE_REAL32 and value_of(by_name["COM_OF_LOSS_T"]) == 1.0
    assert abs(value_of(by_name["MC_YAWRATE_MAX"]) - 200.0) < 1e-3
    assert abs(value_of(by_name["SIM_MASS_KG"]) - 0.66) < 1e-6

    # read by name and by index
    gcs.mav.param_request_read_send(1, 1, b"MC_YAWRATE_MAX", -1)
    got = recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "MC_YAWRATE_MAX")
    assert got.param_index == by_name["MC_YAWRATE_MAX"].param_index
    gcs.mav.param_request_read_send(1, 1, b"", by_name["SIM_MASS_KG"].param_index)
    assert recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "SIM_MASS_KG").param_count == count

    # a settable one: the echo carries the new value and the autopilot flies with it
    gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.3, MAV_PARAM_TYPE_REAL32)
    echo = recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")
    assert abs(value_of(echo) - 0.3) < 1e-6 and echo.param_index == by_name["COM_OF_LOSS_T"].param_index
    assert abs(server.autopilot.com_of_loss_t_s - 0.3) < 1e-6

    # read-only and invalid values are answered with the unchanged value
    gcs.mav.param_set_send(1, 1, b"MAV_SYS_ID", param_to_wire(7, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32)
    assert value_of(recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "MAV_SYS_ID")) == 1.0
    gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", math.nan, MAV_PARAM_TYPE_REAL32)
    assert abs(value_of(recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")) - 0.3) < 1e-6

    # a foreign system on the latched GCS address: its PARAM_SET is dropped, no echo
    gcs.mav.srcSystem = 42
    gcs.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 5.0, MAV_PARAM_TYPE_REAL32)
    gcs.mav.srcSystem = 255
    gcs.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    assert abs(value_of(recv(gcs, "PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")) - 0.3) < 1e-6
    assert abs(server.autopilot.com_of_loss_t_s - 0.3) < 1e-6
    counts = server.rejection_counts()
    assert counts.get("foreign_sender") == 1 and counts.get("param_read_only") == 1
    assert counts.get("param_invalid") == 1
    assert server.stats.params_set == 1


def test_com_of_loss_t_set_by_parameter_changes_the_failsafe_time() -> None:
    """The same stream stop: HOLD 0.4 s later with COM_OF_LOSS_T 0.3, still OFFBOARD with the default 1 s."""

    def mode_after_stop(com_of_loss_t: float | None) -> str:
        ap = OffboardAutopilot()
        server = SitlMavlinkServer(StubVehicle(), offboard_local_port=0, gcs_remote=None, autopilot=ap)
        try:
            if com_of_loss_t is not None:
                outcome, _ = server.parameters.set("COM_OF_LOSS_T", com_of_loss_t, MAV_PARAM_TYPE_REAL32)
                assert outcome is SetOutcome.SET
        finally:
            server.close()
        t = 0.0
        while t < 1.5:
            assert ap.on_setpoint(t, 6.5, 0.0)
            t += 0.05
        cmd = CommandLong(176, 0, (1.0, 6.0, 0.0, 0, 0, 0, 0), 1, 1)
        ack = ap.on_command_long(t, cmd)
        assert ack is not None and ack.result == ACCEPTED
        ap.tick(t + 0.4)
        return ap.mode

    assert mode_after_stop(None) == "OFFBOARD"
    assert mode_after_stop(0.3) == "HOLD"


def test_the_list_is_paced_per_poll() -> None:
    """One poll sends PARAM_BURST PARAM_VALUEs of a list request, not the whole list."""
    many = [constant_parameter(f"SIM_P{i}", float(i)) for i in range(20)]
    t = [0.0]
    server = SitlMavlinkServer(
        StubVehicle(), offboard_local_port=0, gcs_remote=None, parameters=many, clock=lambda: t[0]
    )
    try:
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        try:
            enc = MavlinkEncoder(255, 190)
            asking = enc.param_request_list(target_system=1, target_component=0)
            client.sendto(asking, ("127.0.0.1", server.offboard_port))
            assert run_until(lambda: server.stats.params_sent > 0, 2.0, tick=lambda _now: server.poll(t[0]))
            assert server.stats.params_sent == PARAM_BURST
            polls = 1
            while server.stats.params_sent < len(server.parameters):
                t[0] += 0.02
                server.poll(t[0])
                polls += 1
            assert polls == math.ceil(len(server.parameters) / PARAM_BURST)
            client.settimeout(1.0)
            values: list[int] = []
            while len(values) < len(server.parameters):
                for msg in decode_datagram(client.recvfrom(65535)[0]):
                    if msg.get_type() == "PARAM_VALUE":
                        values.append(int(msg.param_index))
            assert sorted(values) == list(range(len(server.parameters)))
        finally:
            client.close()
    finally:
        server.close()


def test_parameter_table_and_codec_helpers() -> None:
    table = ParameterTable([constant_parameter("A", 1.0)])
    assert table.set("A", 2.0, MAV_PARAM_TYPE_REAL32)[0] is SetOutcome.READ_ONLY
    assert table.set("B", 2.0, MAV_PARAM_TYPE_REAL32)[0] is SetOutcome.UNKNOWN
    assert table.set("A", 2.0, MAV_PARAM_TYPE_INT32)[0] is SetOutcome.TYPE_MISMATCH
    with pytest.raises(ValueError, match=r"1\.\.16"):
        ParameterTable([constant_parameter("X" * 17, 0.0)])
    with pytest.raises(ValueError, match="twice"):
        ParameterTable([constant_parameter("A", 0.0), constant_parameter("A", 1.0)])
    # byte-wise INT32: the float on the wire has the integer's bits
    assert struct.pack("<f", param_to_wire(7, MAV_PARAM_TYPE_INT32)) == struct.pack("<i", 7)
    assert param_from_wire(param_to_wire(-123456, MAV_PARAM_TYPE_INT32), MAV_PARAM_TYPE_INT32) == -123456.0
    lat, lon, alt = ned_to_global(DEFAULT_HOME, 0.0, 0.0, -5.0)
    assert (lat, lon, alt) == (DEFAULT_HOME.lat_deg, DEFAULT_HOME.lon_deg, DEFAULT_HOME.alt_m + 5.0)
    lat, _, _ = ned_to_global(DEFAULT_HOME, 1000.0, 0.0, 0.0)
    assert abs((lat - DEFAULT_HOME.lat_deg) - math.degrees(1000.0 / EARTH_RADIUS_M)) < 1e-9


def test_the_simulator_hands_its_physical_constants_read_only() -> None:
    from spiral_avoid.nodes.quadrotor_sim import sim_parameters
    from spiral_avoid.sim.plant import PlantConfig

    cfg = PlantConfig()
    params = {p.name: p for p in sim_parameters(cfg, 13.0)}
    assert not any(p.settable for p in params.values())
    assert abs(params["MPC_THR_HOVER"].get() - cfg.mass_kg * cfg.gravity_mps2 / 13.0) < 1e-12
    assert params["SIM_MASS_KG"].get() == cfg.mass_kg
    server = SitlMavlinkServer(StubVehicle(), offboard_local_port=0, gcs_remote=None, parameters=params.values())
    try:  # names are valid and do not clash with the autopilot's
        assert server.parameters.names[:2] == ["COM_OF_LOSS_T", "MC_YAWRATE_MAX"]
        assert set(params) <= set(server.parameters.names)
    finally:
        server.close()


def test_signed_gcs_link_takes_only_signed_parameter_traffic_from_allowed_senders(tmp_path: Path) -> None:
    key = os.urandom(32)
    server = SitlMavlinkServer(
        StubVehicle(),
        offboard_local_port=0,
        offboard_remote=("127.0.0.1", 9),
        gcs_local_port=0,
        gcs_remote=("127.0.0.1", 9),
        gcs_signing=SigningConfig(key, link_id=3, timestamp_file=tmp_path / "sitl_gcs.ts"),
    )
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.setblocking(False)
    gcs_cfg = SigningConfig(key, link_id=4, timestamp_file=tmp_path / "gcs.ts")
    signed, unsigned, foreign = MavlinkEncoder(255, 190, signing=gcs_cfg), MavlinkEncoder(255, 190), None
    decoder = DatagramDecoder(signing=gcs_cfg)
    got: list[Any] = []

    def pump(now: float) -> None:
        server.poll(now)
        while True:
            try:
                got.extend(decoder.decode(client.recvfrom(65535)[0]))
            except BlockingIOError:
                return

    def values(name: str) -> list[float]:
        return [value_of(m) for m in got if m.get_type() == "PARAM_VALUE" and m.param_id == name]

    dest = ("127.0.0.1", int(server.gcs_port or 0))
    try:
        foreign = MavlinkEncoder(42, 190, signing=gcs_cfg)  # signed with the key, but not an allowed sender
        client.sendto(unsigned.param_set("COM_OF_LOSS_T", 2.0, MAV_PARAM_TYPE_REAL32), dest)
        client.sendto(foreign.param_set("COM_OF_LOSS_T", 3.0, MAV_PARAM_TYPE_REAL32), dest)
        client.sendto(foreign.param_request_list(target_system=1, target_component=0), dest)
        client.sendto(signed.param_set("COM_OF_LOSS_T", 0.5, MAV_PARAM_TYPE_REAL32), dest)
        assert run_until(lambda: bool(values("COM_OF_LOSS_T")), 2.0, tick=pump, socks=[client])
        assert values("COM_OF_LOSS_T") == [0.5] and server.autopilot.com_of_loss_t_s == 0.5
        # the foreign list request (handled before the signed PARAM_SET) would have started in that poll
        assert server.stats.params_sent == 1 and sum(m.get_type() == "PARAM_VALUE" for m in got) == 1
        assert server.signing_counts()["gcs"]["unsigned_rejected"] == 1
        assert server.rejection_counts().get("foreign_sender") == 2
    finally:
        for enc in (signed, unsigned, foreign):
            if enc is not None:
                enc.close()
        decoder.close()
        client.close()
        server.close()
