"""Node tests of ``quadrotor_sim``: sim time and camera rates, its PX4-like MAVLink side over real UDP,
the start-up phases, and bit-level agreement of its vehicle and camera with the in-process loop."""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from node_harness import Harness, counter, node_status, stamp_s, start_and_interrupt, status_value
from pymavlink import mavutil
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from spiral_avoid.core.params import load_params
from spiral_avoid.core.pipeline import AvoidancePipeline
from spiral_avoid.mavlink.autopilot import OFFBOARD_LOST_TEXT, OFFBOARD_REJECTED_TEXT
from spiral_avoid.mavlink.client import OffboardClient
from spiral_avoid.mavlink.constants import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_TYPE_QUADROTOR,
)
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError
from spiral_avoid.nodes.quadrotor_sim import QuadrotorSimNode
from spiral_avoid.sim.camera import CameraConfig, SphericalCamera
from spiral_avoid.sim.closed_loop import fly
from spiral_avoid.sim.encounters import EncounterConfig, camera_rng, generate_encounter, plant_rng, size_rng
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant
from spiral_avoid.sim.vehicle import clock_due_after_data

T_S = 0.025
T_I = 0.1
SEED = 390
COM_OF_LOSS_T = 1.0
WARN = DiagnosticStatus.WARN


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_sim(h: Harness, **params: Any) -> QuadrotorSimNode:
    from rclpy.parameter import Parameter

    defaults: dict[str, Any] = {
        "offboard_local_port": 0,
        "offboard_remote_port": free_port(),
        "gcs_local_port": 0,
        "gcs_remote_port": 0,
        "seed": SEED,
        "diagnostics_period_s": 0.1,
    }
    defaults.update(params)
    overrides = [Parameter(k, value=v) for k, v in defaults.items()]  # type: ignore[no-untyped-call]
    node = QuadrotorSimNode(context=h.context, parameter_overrides=overrides)
    h.add(node)
    return node


@pytest.fixture
def harness() -> Iterator[Harness]:
    with Harness() as h:
        yield h


def sim_status(diags: list[DiagnosticArray]) -> Any:
    return node_status(diags, "quadrotor_sim")


# --- sim time, camera, ground station ------------------------------------------------------------


@pytest.mark.parametrize("rtf", [1.0, 5.0])
def test_clock_advances_one_control_period_per_step_at_the_real_time_factor(harness: Harness, rtf: float) -> None:
    h = harness
    clocks: list[tuple[float, float]] = []

    def on_clock(m: Any) -> None:
        clocks.append((time.monotonic(), stamp_s(m.clock)))

    h.probe.create_subscription(Clock, topics.CLOCK.name, on_clock, topics.qos_for(topics.CLOCK))
    make_sim(h, real_time_factor=rtf, wait_for_offboard=False)
    assert h.spin_until(lambda: len(clocks) > 5, 10.0)
    window = 2.0
    n0 = len(clocks)
    h.spin_for(window)
    got = clocks[n0:]
    stamps = np.array([c[1] for c in got])
    walls = np.array([c[0] for c in got])
    steps = np.diff(stamps)
    assert np.all(np.abs(steps - T_S) < 1e-9), f"sim time must advance by exactly T_s per /clock: {set(steps)}"
    expected = window * rtf / T_S
    assert abs(len(got) - expected) <= 0.1 * expected + 2, (len(got), expected)
    slope = float(np.polyfit(walls - walls[0], stamps, 1)[0])  # sim seconds per wall second
    assert slope == pytest.approx(rtf, rel=0.1)


def test_camera_bearings_at_10_hz_of_sim_time_and_the_encounter_is_latched(harness: Harness) -> None:
    h = harness
    bearings = h.collect(topics.CAMERA_BEARING, Vector3Stamped)
    ranges = h.collect(topics.TRUTH_RANGE, Float64)
    sim = make_sim(h, real_time_factor=5.0, wait_for_offboard=False)
    assert h.spin_until(lambda: len(bearings) >= 20, 15.0)
    stamps = np.array([stamp_s(b.header.stamp) for b in bearings])
    assert stamps[0] == pytest.approx(sim.encounter_start_s or 0.0, abs=1e-9)
    assert np.allclose(np.diff(stamps), T_I, atol=1e-9), np.diff(stamps)
    for b in bearings:
        assert b.header.frame_id == "camera_frd"
        assert math.isclose(math.hypot(b.vector.x, b.vector.y, b.vector.z), 1.0, rel_tol=1e-9)
    assert len(ranges) >= 4 * len(bearings) - 4  # ground truth at the control rate
    # A late joiner still gets the exact encounter record (transient local).
    late: list[String] = []
    h.probe.create_subscription(String, topics.ENCOUNTER.name, late.append, topics.qos_for(topics.ENCOUNTER))
    assert h.spin_until(lambda: bool(late), 5.0)
    enc = generate_encounter("collision", SEED, EncounterConfig.from_params(load_params()["quadrotor_sim"]))
    assert late[0].data == enc.to_json()


def test_a_ground_station_sees_a_quadrotor_heartbeat_and_live_attitude(harness: Harness) -> None:
    h = harness
    gcs_port = free_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255)
    try:
        make_sim(h, real_time_factor=2.0, wait_for_offboard=False, gcs_remote_port=gcs_port)
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=10.0)
        assert hb is not None, "no HEARTBEAT on the GCS link"
        assert hb.type == MAV_TYPE_QUADROTOR and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        times: list[int] = []
        deadline = time.monotonic() + 10.0
        while len(times) < 20 and time.monotonic() < deadline:
            att = gcs.recv_match(type="ATTITUDE", blocking=True, timeout=1.0)
            if att is not None:
                times.append(int(att.time_boot_ms))
        assert len(times) >= 20, "ATTITUDE is not streaming"
        steps = np.diff(times)
        assert np.all(steps > 0) and np.median(steps) == 25, steps  # sim-time ms, one sample per 25 ms step
        assert all(t % 25 == 0 for t in times), times  # each instant on its exact millisecond
    finally:
        gcs.close()


# --- PX4-like offboard protocol against the node -----------------------------------------------


class Gcs:
    """An offboard API in the test (OffboardClient) whose clock is the sim time carried by the telemetry."""

    def __init__(self, port: int) -> None:
        self.t = 0.0
        self.client = OffboardClient(port, clock=lambda: self.t)
        self.yaw_rates: list[tuple[float, float]] = []
        self.hold_t: float | None = None
        self.hold_seen_at: float | None = None

    def poll(self) -> bool:
        """Read what is pending; True when a new ATTITUDE (a new sim instant) arrived."""
        self.client.wait(0.02)
        upd = self.client.poll(self.t)
        new = False
        for att in upd.attitudes:
            t = att.time_boot_ms * 1e-3
            if t > self.t:
                self.t, new = t, True
            self.yaw_rates.append((t, att.yawspeed))
        if self.hold_t is None and any(hb.mode == "HOLD" for hb in upd.heartbeats):
            self.hold_t = self.t
        return new

    def run_until(self, cond: Any, timeout_s: float, *, stream: tuple[float, float] | None = None) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.poll() and stream is not None:
                self.client.send_setpoint(stream[0], stream[1], self.t, self.t)
            if cond():
                return True
        return bool(cond())

    def ack(self, command: int, after: float) -> int | None:
        rec = self.client.last_ack(command)
        return rec.ack.result if rec is not None and rec.t >= after else None

    def texts(self) -> list[str]:
        return [r.status.text for r in self.client.statustexts]


def test_offboard_rules_over_udp_and_the_encounter_waits_for_offboard(harness: Harness) -> None:
    h = harness
    port = free_port()
    gcs = Gcs(port)
    diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
    try:
        sim = make_sim(
            h,
            real_time_factor=4.0,
            offboard_remote_port=port,
            wait_for_offboard=True,
            preroll_settle_s=0.5,
            turbulence_enabled=False,
            actuation_noise_enabled=False,
            wind_enabled=False,
        )

        def spin_and(cond: Any) -> Any:
            def f() -> bool:
                h.executor.spin_once(timeout_sec=0.0)
                return bool(cond())

            return f

        assert gcs.run_until(spin_and(lambda: gcs.client.mode == "POSCTL" and gcs.t > 0.2), 10.0)
        # 1. No setpoint stream: OFFBOARD is refused, with PX4's reason.
        t_req = gcs.t
        gcs.client.request_offboard()
        assert gcs.run_until(spin_and(lambda: gcs.ack(MAV_CMD_DO_SET_MODE, t_req) is not None), 5.0)
        assert gcs.ack(MAV_CMD_DO_SET_MODE, t_req) == MAV_RESULT_TEMPORARILY_REJECTED
        assert gcs.run_until(lambda: OFFBOARD_REJECTED_TEXT in gcs.texts(), 5.0)
        assert sim.phase.value == "preroll" and sim.server.autopilot.mode == "POSCTL"
        # 2. Arm, stream > 2 Hz for > 1 s of sim time (one setpoint per 25 ms instant), then OFFBOARD is accepted.
        yaw_cmd = 0.1
        thrust = 0.66 * 9.81
        t_arm = gcs.t
        gcs.client.request_arm(True)
        assert gcs.run_until(
            spin_and(lambda: gcs.ack(MAV_CMD_COMPONENT_ARM_DISARM, t_arm) is not None), 5.0, stream=(thrust, yaw_cmd)
        )
        assert gcs.ack(MAV_CMD_COMPONENT_ARM_DISARM, t_arm) == MAV_RESULT_ACCEPTED
        t_stream = gcs.t
        assert gcs.run_until(lambda: gcs.t >= t_stream + 1.2, 10.0, stream=(thrust, yaw_cmd))
        t_req = gcs.t
        gcs.client.request_offboard()
        assert gcs.run_until(lambda: gcs.ack(MAV_CMD_DO_SET_MODE, t_req) is not None, 5.0, stream=(thrust, yaw_cmd))
        assert gcs.ack(MAV_CMD_DO_SET_MODE, t_req) == MAV_RESULT_ACCEPTED
        assert gcs.run_until(lambda: gcs.client.mode == "OFFBOARD" and gcs.client.armed, 5.0, stream=(thrust, yaw_cmd))
        t_offboard = gcs.t
        # 3. The encounter clock starts preroll_settle_s after OFFBOARD engaged (start-up sequencing).
        assert gcs.run_until(spin_and(lambda: sim.phase.value == "running"), 10.0, stream=(thrust, yaw_cmd))
        assert sim.encounter_start_s is not None
        assert sim.encounter_start_s == pytest.approx(t_offboard + 0.5, abs=2 * T_S + 1e-9)
        assert h.spin_until(lambda: status_value(sim_status(diags), "phase") == "running", 5.0)
        # The vehicle flies the offboard yaw rate while setpoints stream ...
        t_fly = gcs.t
        assert gcs.run_until(lambda: gcs.t >= t_fly + 1.5, 10.0, stream=(thrust, yaw_cmd))
        flying = [w for t, w in gcs.yaw_rates if t > t_fly + 1.0]
        assert np.mean(flying) == pytest.approx(yaw_cmd, abs=0.01)
        # 4. Stop streaming: failsafe to HOLD within COM_OF_LOSS_T + 0.2 s of sim time, with the STATUSTEXT.
        t_last = gcs.t
        assert gcs.run_until(lambda: gcs.hold_t is not None and OFFBOARD_LOST_TEXT in gcs.texts(), 10.0)
        assert gcs.hold_t is not None
        assert COM_OF_LOSS_T - T_S <= gcs.hold_t - t_last <= COM_OF_LOSS_T + 0.2, (t_last, gcs.hold_t)
        # ... and its own controller (heading hold: the yaw rate dies out) once HOLD is in force.
        t_hold = gcs.hold_t
        assert gcs.run_until(lambda: gcs.t >= t_hold + 1.5, 10.0)
        held = [w for t, w in gcs.yaw_rates if t > t_hold + 1.0]
        assert np.max(np.abs(held)) < 0.2 * yaw_cmd
    finally:
        gcs.client.close()


def test_foreign_senders_are_refused_and_every_rejection_is_on_diagnostics(harness: Harness) -> None:
    """The node's server obeys only the configured senders; what it refused is counted on /diagnostics."""
    h = harness
    port = free_port()
    diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(False)
    bridge, intruder = MavlinkEncoder(1, 191), MavlinkEncoder(9, 9)
    dec = DatagramDecoder()
    try:
        sim = make_sim(h, real_time_factor=2.0, wait_for_offboard=False, offboard_remote_port=port)
        dest = ("127.0.0.1", sim.server.offboard_port)
        ap = sim.server.autopilot
        # latch the link and arm (the simulated vehicle is airborne: arming in the air is allowed)
        sock.sendto(bridge.arm_disarm(True), dest)
        assert h.spin_until(lambda: ap.armed and sim.server.offboard_peer == ("127.0.0.1", port), 5.0)
        for frame in (intruder.set_mode_command("HOLD"), intruder.arm_disarm(False, force=True),
                      intruder.set_attitude_target(0.0, 0.0, 0), bridge.arm_disarm(False),
                      bridge.set_attitude_target(6.5, 1e6, 0)):
            sock.sendto(frame, dest)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:  # the bridge's ids, another address
            other.sendto(bridge.arm_disarm(False, force=True), dest)

        def counted() -> bool:
            return (counter(diags, "quadrotor_sim", "rejected_foreign_sender") == 3
                    and counter(diags, "quadrotor_sim", "rejected_disarm_refused") == 1
                    and counter(diags, "quadrotor_sim", "rejected_foreign_peer_datagram") == 1
                    and status_value(sim_status(diags), "limited_yaw_rate") == "1")

        assert h.spin_until(counted, 5.0), sim_status(diags)
        assert ap.mode == "POSCTL" and ap.armed  # nothing foreign took effect, the in-flight disarm was refused
        assert ap.last_setpoint == (6.5, pytest.approx(math.radians(200.0)))
        warned = [st for arr in diags for st in arr.status if st.name == "quadrotor_sim" and st.level == WARN]
        assert any("rejected_foreign_sender" in st.message for st in warned)  # WARN while the counters grow
        st = sim_status(diags)
        assert status_value(st, "accepted_offboard") == "2" and status_value(st, "accepted_gcs") == "0"
        texts: list[str] = []
        deadline = time.monotonic() + 2.0
        while "Disarming denied: not landed" not in texts and time.monotonic() < deadline:
            try:
                data, _ = sock.recvfrom(65535)
            except BlockingIOError:
                h.spin_for(0.02)
                continue
            texts += [str(m.text) for m in dec.decode(data) if m.get_type() == "STATUSTEXT"]
        assert "Disarming denied: not landed" in texts
    finally:
        sock.close()


@pytest.mark.parametrize(
    ("params", "needle"),
    [
        ({"setpoint_senders": "1"}, "setpoint_senders"),
        ({"command_senders": "1:191,300:*"}, "command_senders"),
        ({"command_senders": ""}, "command_senders"),
        ({"yaw_rate_max_radps": 0.1}, "yaw_rate_max_radps"),  # below the VPC's 10 deg/s
    ],
)
def test_bad_link_parameters_are_refused_with_the_key(harness: Harness, params: dict[str, Any], needle: str) -> None:
    with pytest.raises(NodeConfigError, match=needle):
        make_sim(harness, wait_for_offboard=False, **params)


# --- the vehicle and camera are the in-process ones ---------------------------------------------------


def test_own_controller_flight_and_camera_match_the_in_process_loop_exactly(harness: Harness) -> None:
    """Without offboard the sim flies regular control: the same plant, seeded the same way, as the
    in-process no-avoidance flight, so poses, bearings and the minimum range agree to rounding."""
    h = harness
    params = load_params()
    enc = generate_encounter("collision", SEED, EncounterConfig.from_params(params["quadrotor_sim"]))
    enc = dataclasses.replace(enc, duration_s=2.0)
    own = h.collect(topics.TRUTH_OWN, PoseStamped)
    bearings = h.collect(topics.CAMERA_BEARING, Vector3Stamped)
    sizes = h.collect(topics.CAMERA_ANGULAR_SIZE, JointState)
    diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
    make_sim(h, real_time_factor=8.0, wait_for_offboard=False, encounter_json=enc.to_json(), duration_s=2.0)
    assert h.spin_until(lambda: status_value(sim_status(diags), "phase") == "finished", 20.0)
    assert h.spin_until(lambda: len(own) == 81, 5.0), len(own)

    sim_p = params["quadrotor_sim"]
    plant = QuadrotorPlant(
        PlantConfig.from_params(sim_p),
        plant_rng(enc),
        position_ned=enc.own_position_ned,
        yaw_rad=enc.own_heading_rad,
        speed_mps=enc.own_speed_mps,
    )
    camera = SphericalCamera(CameraConfig.from_params(sim_p), camera_rng(enc), size_rng(enc))
    shots: list[np.ndarray] = []
    size_shots: list[float] = []

    def cam(state: Any, intruder: np.ndarray) -> np.ndarray:
        shots.append(camera.observe(state, intruder))
        return shots[-1]

    def size_cam(state: Any, intruder: np.ndarray) -> float:
        size_shots.append(camera.observe_size(state, intruder))
        return size_shots[-1]

    log = fly(
        plant,
        cam,
        AvoidancePipeline(params, avoidance=False),
        intruder_p0=np.asarray(enc.intruder_position_ned),
        intruder_v=np.asarray(enc.intruder_velocity_ned),
        duration_s=2.0,
        image_period_s=T_I,
        size_camera=size_cam,
        record=True,
    )
    got = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in own[:80]])
    assert np.max(np.abs(got - np.asarray(log.own))) < 1e-9
    assert len(bearings) == len(shots) == 20
    b = np.array([[m.vector.x, m.vector.y, m.vector.z] for m in bearings])
    assert np.max(np.abs(b - np.asarray(shots))) < 1e-12
    # the apparent sizes too (same camera model and size_rng stream), one per frame with the frame's stamp
    assert h.spin_until(lambda: len(sizes) == 20, 5.0), len(sizes)
    assert [m.name for m in sizes] == [["angular_size"]] * 20 and all(m.header.frame_id == "camera_frd" for m in sizes)
    assert [stamp_s(m.header.stamp) for m in sizes] == [stamp_s(m.header.stamp) for m in bearings]
    assert np.max(np.abs(np.array([m.position[0] for m in sizes]) - np.asarray(size_shots))) < 1e-12
    assert status_value(sim_status(diags), "sizes") == "20"
    assert float(status_value(sim_status(diags), "min_range_m")) == pytest.approx(log.min_range_m, abs=1e-9)
    # Straight and level at v: the unavoided path.
    assert np.max(np.abs(got[-1] - enc.own_unavoided_position_at(79 * T_S))) < 0.05


def test_holds_sim_time_at_zero_until_the_named_nodes_report(harness: Harness) -> None:
    h = harness
    clocks = h.collect(topics.CLOCK, Clock)
    sim = make_sim(h, real_time_factor=4.0, wait_for_offboard=False, wait_for_nodes="test_probe_peer")
    assert h.spin_until(lambda: len(clocks) >= 5, 10.0)
    h.spin_for(0.3)
    assert all(stamp_s(c.clock) == 0.0 for c in clocks) and sim.phase.value == "waiting_for_nodes"
    from rclpy.node import Node

    from spiral_avoid.nodes.health import NodeHealth as Health

    peer = h.add(Node("test_probe_peer", context=h.context))
    Health(peer, {}, period_s=0.05)
    assert h.spin_until(lambda: sim.phase.value == "running", 10.0)
    assert h.spin_until(lambda: stamp_s(clocks[-1].clock) > 0.2, 5.0)


def test_exits_cleanly_on_sigint() -> None:
    code, out = start_and_interrupt(
        "spiral_avoid.nodes.quadrotor_sim",
        "quadrotor_sim",
        args=(
            "--ros-args",
            "-p",
            "offboard_local_port:=0",
            "-p",
            "gcs_remote_port:=0",
            "-p",
            "gcs_local_port:=0",
            "-p",
            f"offboard_remote_port:={free_port()}",
        ),
    )
    assert code == 0, out


@pytest.mark.parametrize(
    ("step_at", "data_out_at", "due", "held"),
    [
        (10.000, 10.001, 10.010, False),  # 1 ms of work: the clock stays on the schedule
        (10.000, 10.004, 10.010, False),  # 4 ms of work: still on the schedule, not 10 ms after the work
        (10.000, 10.005, 10.010, False),  # exactly half the delay left: on the schedule
        (10.000, 10.008, 10.013, True),  # the data went out late: held to half the delay after it
        (10.000, 10.030, 10.035, True),  # a step that started a period late
    ],
)
def test_clock_follows_the_wall_schedule_but_never_overtakes_the_data(
    step_at: float, data_out_at: float, due: float, held: bool
) -> None:
    got, was_held = clock_due_after_data(step_at, data_out_at, 0.010)
    assert got == pytest.approx(due, abs=1e-12) and was_held is held
