"""The graph benchmark's measuring parts: kernel receive stamps, the offboard-link tap over real UDP,
loop traces, period jitter and the matching of VPC commands to the wire."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from spiral_avoid.bench.graph import (
    SO_TIMESTAMPNS,
    MavlinkTap,
    analyse,
    forwarded_unchanged,
    kernel_rx_time,
    match_wire,
    missed_instants,
    on_wire,
    period_jitter,
    read_trace,
    realtime_to_monotonic_offset,
)
from spiral_avoid.bench.stall_witness import StallWitness
from spiral_avoid.mavlink.encoder import MavlinkEncoder

T = 0.025


def udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def test_the_kernel_stamp_lies_between_sending_and_reading() -> None:
    rx, tx = udp(), udp()
    try:
        rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        # Linux switches receive stamping on asynchronously: until it has, a datagram is stamped when
        # read. Wait (to a deadline) until one that waited 20 ms is stamped on arrival.
        deadline = time.monotonic() + 5.0
        while True:
            tx.sendto(b"w", rx.getsockname())
            time.sleep(0.02)
            _d, anc, _f, _a = rx.recvmsg(64, socket.CMSG_SPACE(16))
            if time.monotonic() - kernel_rx_time(anc) >= 0.015 or time.monotonic() > deadline:
                break
        before = time.monotonic()
        tx.sendto(b"x", rx.getsockname())
        time.sleep(0.05)  # the datagram waits in the socket: the stamp must not move with the read
        _data, anc, _flags, _addr = rx.recvmsg(64, socket.CMSG_SPACE(16))
        read_at = time.monotonic()
        t = kernel_rx_time(anc)
        assert before - 1e-3 <= t <= before + 0.04
        assert read_at - t >= 0.04
    finally:
        rx.close()
        tx.close()


def test_the_clock_offset_is_realtime_minus_monotonic() -> None:
    off = realtime_to_monotonic_offset()
    assert time.time() - time.monotonic() == pytest.approx(off, abs=1e-3)


def test_without_a_kernel_stamp_the_read_time_is_used() -> None:
    t0 = time.monotonic()
    assert t0 <= kernel_rx_time([]) <= time.monotonic()


def test_the_tap_relays_both_ways_and_stamps_each_setpoint() -> None:
    bridge, sim = udp(), udp()
    tap = MavlinkTap(bridge.getsockname()[1])
    enc = MavlinkEncoder(255, 190)
    try:
        sim.sendto(b"telemetry", ("127.0.0.1", tap.port))
        assert bridge.recvfrom(64)[0] == b"telemetry"
        frame = enc.set_attitude_target(6.5, 0.1, time_boot_ms=1250)
        before = time.monotonic()
        bridge.sendto(frame, ("127.0.0.1", tap.port))
        assert sim.recvfrom(256)[0] == frame  # back to where the sim sent from
        deadline = time.monotonic() + 2.0
        while not tap.setpoints and time.monotonic() < deadline:
            time.sleep(0.005)
        (t, thrust, yaw_rate), = tap.setpoints
        assert before - 1e-3 <= t <= time.monotonic()
        assert thrust == pytest.approx(6.5 / 13.0, abs=1e-6) and yaw_rate == pytest.approx(0.1, abs=1e-7)
        assert match_wire({50: t + 0.02}, tap.setpoints) == {}  # 20 ms before the send: not its datagram
        assert match_wire({50: t + 1e-4}, tap.setpoints) == {50: (t, thrust, yaw_rate)}
    finally:
        tap.close()
        bridge.close()
        sim.close()


def test_a_trace_cut_short_keeps_every_whole_line(tmp_path: Path) -> None:
    p = tmp_path / "vpc_controller.csv"
    p.write_text("instant_s,wall_s\n0.025000,10.0\n0.050000,10.025\n0.050000,10.030\n0.0750")
    assert read_trace(p, T) == {1: 10.0, 2: 10.025}  # a repeated instant keeps its first serving
    p.write_text("instant_s,wall_s\n0.025000,10.0\n0.075000,10.07")  # cut inside the wall time
    assert read_trace(p, T) == {1: 10.0}
    assert read_trace(tmp_path / "missing.csv", T) == {}


def test_period_jitter_counts_missed_instants_and_measures_only_consecutive_ones() -> None:
    times = {k: k * T for k in range(10, 21)}
    times[15] += 0.002
    del times[18]
    dev, missed = period_jitter(times, 10, 22, T)
    assert missed == 3  # 18, 21 and 22
    assert sorted(round(d * 1e3, 6) for d in dev) == [0.0] * 6 + [2.0, 2.0]


def test_a_vpc_command_is_forwarded_only_when_its_setpoint_matches_as_float32() -> None:
    thrust, yaw = 6.7, -0.123456789
    sp = (float(np.float32(thrust / 13.0)), float(np.float32(yaw)))
    assert on_wire(thrust, yaw) == sp
    assert forwarded_unchanged((thrust, yaw, False), sp)
    assert not forwarded_unchanged((thrust, yaw, True), sp)  # a fallback is never "the VPC's command"
    assert not forwarded_unchanged((thrust + 0.01, yaw, False), sp)
    assert not forwarded_unchanged((thrust, yaw + 1e-4, False), sp)
    assert not forwarded_unchanged((thrust, yaw, False), None)
    assert on_wire(20.0, 0.0) == (1.0, 0.0)  # thrust saturates at full scale


def test_each_instant_the_bridge_sent_takes_the_datagram_the_tap_saw_just_before() -> None:
    a, b = on_wire(6.2, 0.1), on_wire(6.9, -0.1)
    wire = [  # (kernel time, thrust, yaw rate), sorted by time
        (1.0000, *a),  # k=10
        (1.0250, *b),  # k=11
        (1.0370, *b),  # a gap fill of k=11 (not a new instant in the bridge's trace)
        (1.0760, *a),  # k=13
    ]
    sent = {10: 1.0003, 11: 1.0252, 12: 1.0501, 13: 1.0761}  # k=12's datagram never reached the tap
    got = match_wire(sent, wire)
    assert got == {10: wire[0], 11: wire[1], 13: wire[3]}
    assert match_wire({11: 1.0252 + 0.011}, wire) == {}  # too long before the send: not its datagram


def test_missed_ticks_are_put_down_to_a_machine_stall_only_right_after_one() -> None:
    w = StallWitness()
    w.close()
    w.stalls = [(10.0, 0.08)]  # a sleep that began at 10.0 s woke 80 ms late
    assert w.near(10.05, 0.15)  # during the stall
    assert w.near(10.08 + 0.149, 0.15)  # within the window after it
    assert not w.near(10.08 + 0.151, 0.15)
    assert not w.near(9.99, 0.15)  # before it
    assert missed_instants({1: 0.0, 2: 0.0, 4: 0.0}, 1, 5) == [3, 5]


class _Mon:
    """The parts of the bench's monitor that :func:`analyse` reads (plain data)."""

    def __init__(self, vpc: dict[int, tuple[float, float, bool]]) -> None:
        self.vpc = vpc
        self.solve_times = [0.0005] * len(vpc)
        self.diagnostics = {n: {"scheduling": "normal scheduling"} for n in
                            ("quadrotor_sim", "vpc_controller", "resolution_supervisor", "mavlink_bridge")}

    def sim(self) -> dict[str, str]:
        return {"encounter_start_s": "2.5", "encounter_time_s": "1.0", "overruns": "0",
                "max_step_lateness_ms": "0.5", "achieved_real_time_factor": "1.0"}


class _Tap:
    def __init__(self, setpoints: list[tuple[float, float, float]]) -> None:
        self.setpoints = setpoints
        self.scheduling = "normal scheduling"


class _Cpu:
    def percent(self) -> dict[str, float]:
        return {"vpc_controller": 12.0}


def test_analyse_measures_each_loop_over_the_encounter_and_puts_misses_down_to_stalls(tmp_path: Path) -> None:
    k0, k1 = 100, 139  # encounter from 2.5 s for 1.0 s: the instants whose commands fly in it
    wall0 = 1000.0

    def due(k: int) -> float:
        return wall0 + (k - k0) * T

    def write(name: str, walls: dict[int, float]) -> None:
        lines = ["instant_s,wall_s"] + [f"{k * T:.6f},{w:.6f}" for k, w in sorted(walls.items())]
        (tmp_path / f"{name}.csv").write_text("\n".join(lines) + "\n")

    ks = [k for k in range(k0 - 5, k1 + 3)]  # the traces run before and after the encounter
    served = [k for k in ks if k != 120]  # instant 120 lost by the VPC, supervisor and bridge
    write("quadrotor_sim", {k: due(k) for k in ks})
    vpc = {k: due(k) + 0.0006 + (0.001 if k == 110 else 0.0) for k in served}  # tick 110 is 1 ms late
    write("vpc_controller", vpc)
    write("resolution_supervisor", {k: vpc[k] + 0.0012 for k in served})
    bridge = {k: vpc[k] + 0.002 for k in served}
    write("mavlink_bridge", bridge)
    cmd = {k: (6.5, 0.05, False) for k in served}
    wire = [(bridge[k] - 5e-5, *on_wire(*cmd[k][:2])) for k in served if k != 130]
    wire.append((bridge[130] - 5e-5, *on_wire(6.6, 0.0)))  # the supervisor sent regular control at 130
    wire.sort()
    witness = StallWitness()
    witness.close()
    witness.stalls = [(due(120) - 0.03, 0.05)]  # the machine stalled around instant 120
    res = analyse(_Mon(cmd), _Tap(wire), _Cpu(), tmp_path, T, 1.0, witness)  # type: ignore[arg-type]
    assert res["instants"] == 40
    assert res["missed"] == {"quadrotor_sim": 0, "vpc_controller": 1, "resolution_supervisor": 1,
                             "mavlink_bridge": 1, "wire": 1}
    assert res["missed_near_stall"]["vpc_controller"] == 1 and res["missed_near_stall"]["wire"] == 1
    assert res["jitter"]["quadrotor_sim"]["max_ms"] == pytest.approx(0.0, abs=1e-3)
    assert res["jitter"]["vpc_controller"]["max_ms"] == pytest.approx(1.0, abs=1e-3)  # 110 late, 111 early
    lat = res["vpc_tick_to_wire"]
    assert lat["not_forwarded"] == 1 and lat["negative"] == 0
    assert lat["n"] == 38 and lat["p50_ms"] == pytest.approx(1.95, abs=1e-3)
    assert res["clock_to_vpc_tick"]["p50_ms"] == pytest.approx(0.6, abs=1e-3)
    assert res["machine_stalls"]["n"] == 1
