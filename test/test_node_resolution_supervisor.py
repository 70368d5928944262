"""Node test of ``resolution_supervisor``: regular -> avoiding -> resolved exactly at the first
J_psi* <= epsilon after k_d, setpoint source switching, stale and fallback VPC outputs."""

from __future__ import annotations

import math
import time
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from node_harness import Harness, counter, sim_time_overrides, stamp_s, start_and_interrupt
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from spiral_avoid.nodes import topics
from spiral_avoid.nodes.messages import joint_state, vpc_output_names
from spiral_avoid.nodes.resolution_supervisor import ResolutionSupervisorNode

T_S = 0.025
PSI_KD = 0.3
EPSILON = 0.15
HOVER_THRUST = 0.66 * 9.81  # regular control with z_dot = 0, inside [6, 7] N
VPC_THRUST, VPC_YAW_RATE = 6.8, 0.1


def _stamp_of(sample: Any) -> float | None:
    """Stamp (s) of a stored input sample: a (stamp, value) tuple or a record with ``t``; None if absent."""
    if sample is None:
        return None
    return float(sample[0]) if isinstance(sample, tuple) else float(sample.t)


class Rig:
    def __init__(self, h: Harness, **overrides: Any) -> None:
        self.h = h
        self.node = ResolutionSupervisorNode(
            context=h.context, parameter_overrides=sim_time_overrides(diagnostics_period_s=0.05, **overrides)
        )
        h.add(self.node)
        self.setpoints: list[JointState] = h.collect(topics.SETPOINT, JointState)
        self.j_psi: list[Float64] = h.collect(topics.J_PSI, Float64)
        self.modes: list[String] = h.collect(topics.MODE, String)
        self.names = vpc_output_names(10)

    def publish_vpc(self, t: float, j_s: float, *, fallback: bool = False, thrust: float = VPC_THRUST) -> None:
        msg = joint_state(
            t, self.names, [thrust, VPC_YAW_RATE, j_s, *([PSI_KD] * 11)], frame_id="fallback" if fallback else ""
        )
        self.h.publisher(topics.VPC_OUTPUT, JointState).publish(msg)
        out = self.node
        assert self.h.spin_until(lambda: (o := out.vpc_output_history.latest()) is not None and o.t == pytest.approx(t))

    def tick(self, k: int, j_s: float | None = None, *, fallback: bool = False, yaw: float = PSI_KD) -> JointState:
        """Run control step ``k`` (sim time k T_s); with a VPC output stamped now when ``j_s`` is given."""
        t = k * T_S
        self.h.publish_velocity(t, z_dot=0.0)
        self.h.publish_attitude(t, yaw=yaw)
        node = self.node
        assert self.h.spin_until(
            lambda: (
                (v := node.velocity_history.latest()) is not None
                and v.t == pytest.approx(t)
                and (a := node.attitude_history.latest()) is not None
                and a.t == pytest.approx(t)
            )
        )
        if j_s is not None:
            self.publish_vpc(t, j_s, fallback=fallback)
        self.h.set_time(t, wait_for=[node])
        assert self.h.spin_until(lambda: any(stamp_s(m.header.stamp) == pytest.approx(t) for m in self.setpoints))
        return next(m for m in self.setpoints if stamp_s(m.header.stamp) == pytest.approx(t))


def test_switches_exactly_at_first_j_psi_below_epsilon_after_k_d() -> None:
    with Harness() as h:
        rig = Rig(h)
        node = rig.node
        assert node.cfg.epsilon == EPSILON
        k0 = 400
        h.set_time((k0 - 1) * T_S, wait_for=[node])
        assert h.spin_until(lambda: [m.data for m in rig.modes] == ["regular"])  # latched, at start
        source: dict[int, str] = {}

        # before k_d: VPC outputs are ignored, regular control
        for k in range(k0, k0 + 4):
            sp = rig.tick(k, 0.01)
            source[k] = sp.header.frame_id
            assert list(sp.name) == ["thrust", "yaw_rate"]
            assert list(sp.position) == pytest.approx([HOVER_THRUST, 0.0])
        assert rig.j_psi == []

        k_d = k0 + 5
        h.publish_reference(k_d * T_S, 1.0, -math.pi / 2, PSI_KD)  # arrives before k_d: used from k_d on
        assert h.spin_until(lambda: node.reference is not None)

        # (k, j_s or None for "no new output", fallback flag)
        script: list[tuple[int, float | None, bool]] = [(k0 + 4, 0.01, False)]  # still before k_d
        j_seq = [0.10, 0.9, 0.7, 0.5, 0.3]  # 0.10 <= eps at k_d itself: no resolution (needs k > k_d)
        script += [(k_d + i, j, False) for i, j in enumerate(j_seq)]
        k = k_d + len(j_seq)
        script += [(k + i, None, False) for i in range(6)]  # VPC output goes stale
        k += 6
        script += [(k, 0.25, True)]  # a fallback output is not used either
        k += 1
        script += [(k + i, j, False) for i, j in enumerate([0.2, 0.16, 0.12])]  # 0.12: first <= eps after k_d
        k_s = k + 2
        k += 3
        script += [(k + i, j, False) for i, j in enumerate([0.9, 0.05, 2.0])]  # after k_s: never back
        for k, j, fb in script:
            source[k] = rig.tick(k, j, fallback=fb).header.frame_id
        # regular control holds the heading it had at k_s: a 0.05 rad yaw error gives -k_psi * 0.05
        held = rig.tick(k + 1, 0.05, yaw=PSI_KD + 0.05)
        source[k + 1] = held.header.frame_id
        gain = float(node.params["heading_gain_per_s"])
        assert list(held.position) == pytest.approx([HOVER_THRUST, -gain * 0.05])

        h.spin_for(0.05)
        assert [m.data for m in rig.modes] == ["regular", "avoiding", "resolved"]
        # J_psi* = J_s* here (headings = psi_kd): published at each avoiding step with a fresh output (the
        # last one, 0.3, stays fresh for 2 more periods, a 3rd is at the limit), up to k_s inclusive
        values = [m.data for m in rig.j_psi]
        assert values[:7] == [0.10, 0.9, 0.7, 0.5, 0.3, 0.3, 0.3]
        assert values[-3:] == [0.2, 0.16, 0.12] and len(values) in (10, 11)
        assert node.supervisor.k_s == k_s
        last_vpc_stamp = k_d + len(j_seq) - 1
        for kk in sorted(source):
            if kk < k_d:
                expected = "regular"
            elif kk >= k_s:
                expected = "regular"  # from k_s on, never back
            elif last_vpc_stamp < kk <= last_vpc_stamp + 7:
                # stale (or fallback) VPC output: regular; ages of 1-2 periods are still fresh
                if kk - last_vpc_stamp <= 2:
                    expected = "vpc"
                elif kk - last_vpc_stamp == 3:
                    continue  # exactly at the 3-period limit: either is acceptable
                else:
                    expected = "regular"
            else:
                expected = "vpc"
            assert source[kk] == expected, f"k={kk} (k_d={k_d}, k_s={k_s})"
        vpc_sp = [m for m in rig.setpoints if m.header.frame_id == "vpc"]
        assert vpc_sp and all(list(m.position) == pytest.approx([VPC_THRUST, VPC_YAW_RATE]) for m in vpc_sp)
        reg_sp = [m for m in rig.setpoints if m.header.frame_id == "regular"]
        assert all(list(m.position) == pytest.approx([HOVER_THRUST, 0.0]) for m in reg_sp if m is not held)


def test_stale_vpc_output_while_avoiding_gives_regular_setpoint_and_late_mode_subscriber() -> None:
    with Harness() as h:
        rig = Rig(h)
        node = rig.node
        k_d = 200
        h.set_time((k_d - 1) * T_S, wait_for=[node])
        assert h.spin_until(lambda: [m.data for m in rig.modes] == ["regular"])  # latched depth 1: wait for it
        h.publish_reference(k_d * T_S, 1.0, math.pi / 2, PSI_KD)
        assert h.spin_until(lambda: node.reference is not None)
        assert rig.tick(k_d, 3.0).header.frame_id == "vpc"
        # the output is never refreshed: regular control once it is older than 3 periods, mode kept
        sources = [rig.tick(k_d + i).header.frame_id for i in range(1, 8)]
        assert sources[:2] == ["vpc", "vpc"] and sources[3:] == ["regular"] * 4
        assert rig.tick(k_d + 8, 2.0).header.frame_id == "vpc"  # fresh again: avoidance resumes
        h.spin_for(0.05)
        assert [m.data for m in rig.modes] == ["regular", "avoiding"]
        values = [m.data for m in rig.j_psi]  # only while a fresh output exists; 4th: at the 3-period limit
        assert values[:3] == [3.0, 3.0, 3.0] and values[-1] == 2.0 and len(values) in (4, 5)
        # a late subscriber gets the current mode (latched)
        late = h.add(Node("late_mode", context=h.context))
        late_modes = h.collect(topics.MODE, String, node=late)
        assert h.spin_until(lambda: len(late_modes) == 1)
        assert late_modes[0].data == "avoiding"


def test_a_vpc_command_outside_the_bounds_is_not_flown_and_is_reported() -> None:
    """As in-process (core.supervisor): regular control for that step, never a clamped VPC command; the
    stamped /supervisor/state gives each step's mode and J_psi*."""
    with Harness() as h:
        rig = Rig(h)
        node = rig.node
        states: list[JointState] = h.collect(topics.SUPERVISOR_STATE, JointState)
        k_d = 300
        h.set_time((k_d - 1) * T_S, wait_for=[node])
        h.publish_reference(k_d * T_S, 1.0, math.pi / 2, PSI_KD)
        assert h.spin_until(lambda: node.reference is not None)
        assert rig.tick(k_d, 3.0).header.frame_id == "vpc"
        t = (k_d + 1) * T_S
        h.publish_velocity(t, z_dot=0.0)
        h.publish_attitude(t, yaw=PSI_KD)
        rig.publish_vpc(t, 3.0, thrust=node.cfg.thrust_max_n + 0.5)
        h.set_time(t, wait_for=[node])
        assert h.spin_until(lambda: any(stamp_s(m.header.stamp) == pytest.approx(t) for m in rig.setpoints))
        sp = next(m for m in rig.setpoints if stamp_s(m.header.stamp) == pytest.approx(t))
        assert sp.header.frame_id == "regular" and sp.position[0] <= node.cfg.thrust_max_n
        assert node.health.counters.get("dropped_vpc_command_out_of_bounds") == 1
        assert rig.tick(k_d + 2, 3.0).header.frame_id == "vpc"  # a command within the bounds flies again
        assert h.spin_until(lambda: len(states) >= 3)
        by_step = {int(m.position[0]): m for m in states}
        assert by_step[k_d].header.frame_id == "avoiding" and list(by_step[k_d].name) == ["step", "j_psi"]
        assert by_step[k_d].position[1] == pytest.approx(3.0)  # J_psi* = J_s* with the headings at psi_kd
        assert all(stamp_s(m.header.stamp) == pytest.approx(int(m.position[0]) * T_S) for m in states)


def test_while_avoiding_a_step_waits_for_the_vpc_output_of_the_same_step() -> None:
    """In the graph the VPC's output for step k arrives after the supervisor's timer of k fired (same /clock,
    plus a solve): the step waits for it, so the setpoint of k is the VPC command of k, not of k - 1."""
    wait_s = 0.2
    with Harness() as h:
        rig = Rig(h, vpc_output_wait_s=wait_s)
        node = rig.node
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        k_d = 300
        h.set_time((k_d - 1) * T_S, wait_for=[node])
        assert h.spin_until(lambda: [m.data for m in rig.modes] == ["regular"])
        h.publish_reference(k_d * T_S, 1.0, -math.pi / 2, PSI_KD)
        assert h.spin_until(lambda: node.reference is not None)

        def command(k: int) -> tuple[float, float]:
            return 6.1 + 0.01 * (k - k_d), 0.02 * (k - k_d + 1)

        def publish_output(k: int) -> None:
            thrust, yaw_rate = command(k)
            msg = joint_state(k * T_S, rig.names, [thrust, yaw_rate, 0.5, *([PSI_KD] * 11)])
            h.publisher(topics.VPC_OUTPUT, JointState).publish(msg)

        def setpoint(k: int) -> JointState | None:
            return next((m for m in rig.setpoints if stamp_s(m.header.stamp) == pytest.approx(k * T_S)), None)

        def clock_then_output(k: int, *, output: bool = True) -> float:
            h.publish_velocity(k * T_S, z_dot=0.0)
            h.publish_attitude(k * T_S, yaw=PSI_KD)
            assert h.spin_until(lambda: _stamp_of(node.velocity_history.latest()) == pytest.approx(k * T_S))
            t0 = time.monotonic()
            h.set_time(k * T_S, wait_for=[node])
            h.spin_for(0.03)  # the solve
            assert setpoint(k) is None, k  # the step is waiting for its VPC output
            if output:
                publish_output(k)
            assert h.spin_until(lambda: setpoint(k) is not None, timeout_s=2.0), k
            return time.monotonic() - t0

        for k in range(k_d, k_d + 4):
            clock_then_output(k)
            sp = setpoint(k)
            assert sp is not None and sp.header.frame_id == "vpc"
            assert list(sp.position) == pytest.approx(command(k), abs=1e-12), k
        assert h.spin_until(lambda: counter(diags, "resolution_supervisor", "setpoints_vpc") == 4)
        assert counter(diags, "resolution_supervisor", "vpc_output_waits_expired") == 0
        # No output for this step: after the wait, the step runs with the freshest one (the previous step's).
        k = k_d + 4
        elapsed = clock_then_output(k, output=False)
        sp = setpoint(k)
        assert sp is not None and list(sp.position) == pytest.approx(command(k - 1), abs=1e-12)
        assert elapsed >= wait_s
        assert h.spin_until(lambda: counter(diags, "resolution_supervisor", "vpc_output_waits_expired") == 1)
        # The next tick before the output: the waiting step runs at once with what there is.
        k += 1
        h.publish_velocity(k * T_S, z_dot=0.0)
        h.publish_attitude(k * T_S, yaw=PSI_KD)
        h.set_time(k * T_S, wait_for=[node])
        h.spin_for(0.02)
        assert setpoint(k) is None
        h.set_time((k + 1) * T_S, wait_for=[node])
        assert h.spin_until(lambda: setpoint(k) is not None, timeout_s=wait_s / 2)
        assert list(setpoint(k).position) == pytest.approx(command(k - 2), abs=1e-12)  # type: ignore[union-attr]
        publish_output(k + 1)
        assert h.spin_until(lambda: setpoint(k + 1) is not None)
        assert list(setpoint(k + 1).position) == pytest.approx(command(k + 1), abs=1e-12)  # type: ignore[union-attr]
        assert h.spin_until(lambda: counter(diags, "resolution_supervisor", "vpc_output_waits_expired") == 2)
        assert [m.data for m in rig.modes] == ["regular", "avoiding"]


def test_a_supervisor_that_fell_behind_flies_each_step_with_the_vpc_output_of_that_step() -> None:
    """The VPC's outputs of k and k + 1 (and the inputs of both) have arrived when the tick of k runs: the
    setpoint of k is the VPC command of k, at once, not the newest output."""
    with Harness() as h:
        rig = Rig(h, vpc_output_wait_s=0.2)
        node = rig.node
        k_d = 500
        h.set_time((k_d - 1) * T_S, wait_for=[node])
        h.publish_reference(k_d * T_S, 1.0, -math.pi / 2, PSI_KD)
        assert h.spin_until(lambda: node.reference is not None)
        sp = rig.tick(k_d, j_s=0.5)
        assert sp.header.frame_id == "vpc"
        commands = {k_d + 1: (6.2, 0.05), k_d + 2: (6.9, -0.05)}
        for k, (thrust, yaw_rate) in commands.items():
            h.publish_velocity(k * T_S, z_dot=0.0)
            h.publish_attitude(k * T_S, yaw=PSI_KD)
            msg = joint_state(k * T_S, rig.names, [thrust, yaw_rate, 0.5, *([PSI_KD] * 11)])
            h.publisher(topics.VPC_OUTPUT, JointState).publish(msg)
        assert h.spin_until(lambda: _stamp_of(node.vpc_output_history.latest()) == pytest.approx((k_d + 2) * T_S))
        for k, command in commands.items():
            t0 = time.monotonic()
            h.set_time(k * T_S, wait_for=[node])
            assert h.spin_until(lambda k=k: any(stamp_s(m.header.stamp) == pytest.approx(k * T_S)
                                                for m in rig.setpoints))
            assert time.monotonic() - t0 < 0.2  # its output was there: no wait
            sp = next(m for m in rig.setpoints if stamp_s(m.header.stamp) == pytest.approx(k * T_S))
            assert sp.header.frame_id == "vpc"
            assert list(sp.position) == pytest.approx(command, abs=1e-12), k


def test_a_wait_that_expires_with_its_output_queued_flies_that_output() -> None:
    """The wall timer of a waiting step may run in the same executor wait as the VPC output it waits for,
    and timers run first: the step still flies its own output, and no expired wait is counted."""
    with Harness() as h:
        rig = Rig(h, vpc_output_wait_s=0.2)
        node = rig.node
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        k_d = 700
        h.set_time((k_d - 1) * T_S, wait_for=[node])
        h.publish_reference(k_d * T_S, 1.0, -math.pi / 2, PSI_KD)
        assert h.spin_until(lambda: node.reference is not None)
        rig.tick(k_d, j_s=0.5)  # avoiding from k_d on
        k = k_d + 1
        h.publish_velocity(k * T_S, z_dot=0.0)
        h.publish_attitude(k * T_S, yaw=PSI_KD)
        h.set_time(k * T_S, wait_for=[node])
        h.spin_for(0.02)
        assert not any(stamp_s(m.header.stamp) == pytest.approx(k * T_S) for m in rig.setpoints)  # waiting
        h.publisher(topics.VPC_OUTPUT, JointState).publish(
            joint_state(k * T_S, rig.names, [6.3, -0.07, 0.5, *([PSI_KD] * 11)]))
        time.sleep(0.1)  # in the node's reader queue, not yet taken (nothing spins)
        node.on_wait_expired()  # the timer's callback runs before the subscription's
        assert h.spin_until(lambda: any(stamp_s(m.header.stamp) == pytest.approx(k * T_S) for m in rig.setpoints))
        sp = next(m for m in rig.setpoints if stamp_s(m.header.stamp) == pytest.approx(k * T_S))
        assert list(sp.position) == pytest.approx([6.3, -0.07], abs=1e-12)
        h.spin_for(0.15)
        assert counter(diags, "resolution_supervisor", "vpc_output_waits_expired") == 0


def test_executable_starts_and_stops_on_sigint() -> None:
    rc, out = start_and_interrupt("spiral_avoid.nodes.resolution_supervisor", "resolution_supervisor")
    assert rc == 0, out
    assert "Traceback" not in out
