"""Fail-operational supervisor (issue 11): a dead or hung avoidance node is detected within 0.5 s and the
supervisor flies regular control within 3 control periods.

Node tests (tier 2): the supervisor in the test's executor, the avoidance nodes played by the probe (VPC
outputs, and each node's ``/diagnostics`` heartbeat), ticks driven through ``/clock``. The last test runs
a real ``feature_ingest`` process and SIGSTOPs / SIGKILLs it, so the heartbeat loss is the one DDS
really gives for a stopped and a killed process.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from node_harness import ROOT, Harness, sim_time_overrides, stamp_s
from sensor_msgs.msg import JointState

from spiral_avoid.nodes import topics
from spiral_avoid.nodes.messages import joint_state, vpc_output_names
from spiral_avoid.nodes.resolution_supervisor import WATCHED_NODES, NodeLiveness, ResolutionSupervisorNode

T_S = 0.025
PSI_KD = 0.3
HEARTBEAT_TIMEOUT_S = 0.4
"""What the launcher gives the supervisor (the watched nodes report every 0.1 s there)."""
DETECT_WITHIN_S = 0.5
VPC_COMMAND = (6.8, 0.1)
NAME = "resolution_supervisor"


def values(msg: DiagnosticArray, name: str = NAME) -> dict[str, str] | None:
    for st in msg.status:
        if st.name == name:
            return {kv.key: kv.value for kv in st.values}
    return None


class Rig:
    """The supervisor with heartbeat watching on, the probe playing the avoidance nodes."""

    def __init__(self, h: Harness, **overrides: Any) -> None:
        self.h = h
        self.node = ResolutionSupervisorNode(
            context=h.context,
            parameter_overrides=sim_time_overrides(heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S, **overrides),
        )
        h.add(self.node)
        self.setpoints: list[JointState] = h.collect(topics.SETPOINT, JointState)
        self.reports: list[tuple[float, dict[str, str]]] = []
        """(wall time of arrival, values) of every supervisor report."""
        h.probe.create_subscription(DiagnosticArray, topics.DIAGNOSTICS.name, self._on_diag,
                                    topics.qos_for(topics.DIAGNOSTICS))
        self.names = vpc_output_names(10)
        self.last_beat: dict[str, float] = {}

    def _on_diag(self, msg: DiagnosticArray) -> None:
        v = values(msg)
        if v is not None:
            self.reports.append((time.monotonic(), v))

    def beat(self, names: Iterable[str]) -> None:
        """One /diagnostics report of each of ``names`` (as their NodeHealth would publish it)."""
        arr = DiagnosticArray()
        arr.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name=n, message="ok") for n in names]
        self.h.publisher(topics.DIAGNOSTICS, DiagnosticArray).publish(arr)
        now = time.monotonic()
        self.last_beat.update({n: now for n in names})

    def setpoint(self, k: int) -> JointState | None:
        return next((m for m in self.setpoints if stamp_s(m.header.stamp) == pytest.approx(k * T_S)), None)

    def tick(self, k: int, *, output: bool, beating: Iterable[str] = WATCHED_NODES) -> JointState:
        """Control step ``k``: heartbeats of ``beating``, inputs, the VPC output of ``k`` if ``output``."""
        self.beat(beating)
        t = k * T_S
        self.h.publish_velocity(t, z_dot=0.0)
        self.h.publish_attitude(t, yaw=PSI_KD)
        node = self.node
        assert self.h.spin_until(lambda: (v := node.velocity_history.latest()) is not None and v.t == pytest.approx(t)
                                 and (a := node.attitude_history.latest()) is not None and a.t == pytest.approx(t))
        if output:
            msg = joint_state(t, self.names, [*VPC_COMMAND, 0.5, *([PSI_KD] * 11)])
            self.h.publisher(topics.VPC_OUTPUT, JointState).publish(msg)
            assert self.h.spin_until(lambda: (o := node.vpc_output_history.latest()) is not None
                                     and o.t == pytest.approx(t))
        self.h.set_time(t, wait_for=[node])
        assert self.h.spin_until(lambda: self.setpoint(k) is not None)
        sp = self.setpoint(k)
        assert sp is not None
        return sp

    def start_avoiding(self, k_d: int) -> None:
        self.beat(WATCHED_NODES)
        self.h.set_time((k_d - 1) * T_S, wait_for=[self.node])
        self.h.publish_reference(k_d * T_S, 1.0, -math.pi / 2, PSI_KD)
        assert self.h.spin_until(lambda: self.node.reference is not None)
        for k in range(k_d, k_d + 4):
            assert self.tick(k, output=True).header.frame_id == "vpc"

    def first_report(self, pred: Any) -> tuple[float, dict[str, str]] | None:
        return next(((t, v) for t, v in self.reports if pred(v)), None)


def test_a_dead_vpc_controller_gives_regular_control_3_periods_after_its_last_output_and_is_reported() -> None:
    """vpc_controller killed or stopped: no more outputs, no more heartbeats. Measured from its last output
    (k_last), the setpoint of k_last + 3 is regular control at the latest (sim time); /diagnostics names it
    within 0.5 s of its last heartbeat (wall time), and from then on no step waits for its output."""
    with Harness() as h:
        rig = Rig(h, vpc_output_wait_s=0.1)
        node = rig.node
        k_d = 200
        rig.start_avoiding(k_d)
        k_last = k_d + 3  # the last output of the dead node
        others = [n for n in WATCHED_NODES if n != "vpc_controller"]
        sources: dict[int, str] = {}
        step_wall: dict[int, float] = {}
        k = k_last
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not node.liveness.lost():
            k += 1
            t0 = time.monotonic()
            sources[k] = rig.tick(k, output=False, beating=others).header.frame_id
            step_wall[k] = time.monotonic() - t0
        assert node.liveness.lost() == ["vpc_controller"], "the loss was never detected"
        # Regular control within 3 control periods of the last output, and for every step after.
        assert [sources[k_last + 1], sources[k_last + 2]] == ["vpc", "vpc"]  # 1 and 2 periods old: still fresh
        assert all(sources[kk] == "regular" for kk in sources if kk >= k_last + 3), sources
        # Detected within 0.5 s of the last heartbeat, and not before the timeout (no false alarm).
        assert h.spin_until(lambda: rig.first_report(lambda v: v.get("lost_nodes") == "vpc_controller") is not None,
                            timeout_s=1.0)
        found = rig.first_report(lambda v: v.get("lost_nodes") == "vpc_controller")
        assert found is not None
        delay = found[0] - rig.last_beat["vpc_controller"]
        assert HEARTBEAT_TIMEOUT_S <= delay <= DETECT_WITHIN_S, delay
        report = found[1]
        assert report["lost_vpc_controller_at_s"] != "" and int(report["node_losses"]) == 1
        assert report["regular_fallback_since_s"] == f"{(k_last + 3) * T_S:.3f}"
        assert report["regular_fallback_reason"] == "VPC output stale or missing"
        # Lost: regular control at once (no 0.1 s wait for an output that cannot come), mode kept.
        for _ in range(3):
            k += 1
            t0 = time.monotonic()
            assert rig.tick(k, output=False, beating=others).header.frame_id == "regular"
            assert time.monotonic() - t0 < 0.1
        assert node.supervisor.mode.value == "avoiding"
        # It comes back (restarted): its fresh outputs are flown again at once.
        k += 1
        assert rig.tick(k, output=True).header.frame_id == "vpc"
        assert node.liveness.lost() == []
        assert h.spin_until(lambda: rig.reports[-1][1].get("regular_fallback_until_s") == f"{k * T_S:.3f}"
                            and rig.reports[-1][1].get("node_recoveries") == "1", timeout_s=2.0)


@pytest.mark.parametrize("dead", ["feature_ingest", "avoidance_decision"])
def test_a_lost_avoidance_node_without_an_output_here_gives_regular_control_at_the_next_step(dead: str) -> None:
    """feature_ingest / avoidance_decision send the supervisor nothing periodic: their heartbeat is what
    stops. The VPC's outputs stay fresh, yet from the first step after the detection on (within 3 control
    periods of it) the setpoint is regular control, holding the heading and altitude of the loss."""
    with Harness() as h:
        rig = Rig(h)
        node = rig.node
        k_d = 300
        rig.start_avoiding(k_d)
        alive = [n for n in WATCHED_NODES if n != dead]
        k = k_d + 3
        sources: dict[int, str] = {}
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not node.liveness.lost():
            k += 1
            sources[k] = rig.tick(k, output=True, beating=alive).header.frame_id
        assert node.liveness.lost() == [dead]
        detected_wall = time.monotonic()
        assert detected_wall - rig.last_beat[dead] <= DETECT_WITHIN_S + 0.05  # +: this loop's own step
        # Before the detection every step flew the (fresh) VPC output; the detection's own step may be either.
        assert all(sources[kk] == "vpc" for kk in sorted(sources)[:-1]), sources
        assert h.spin_until(lambda: rig.first_report(lambda v: v.get("lost_nodes") == dead) is not None, timeout_s=1.0)
        found = rig.first_report(lambda v: v.get("lost_nodes") == dead)
        assert found is not None
        lost_at = float(found[1][f"lost_{dead}_at_s"])
        first_regular = None
        for _ in range(4):
            k += 1
            sp = rig.tick(k, output=True, beating=alive)
            assert sp.header.frame_id == "regular"
            assert list(sp.position) == pytest.approx([0.66 * 9.81, 0.0])  # level, heading held (z_dot 0, psi const)
            first_regular = first_regular if first_regular is not None else stamp_s(sp.header.stamp)
        assert h.spin_until(lambda: rig.first_report(lambda v: v.get("regular_fallback_since_s")) is not None,
                            timeout_s=2.0)
        since = rig.first_report(lambda v: v.get("regular_fallback_since_s"))
        assert since is not None and since[1]["regular_fallback_reason"] == f"{dead} lost"
        regular_since = float(since[1]["regular_fallback_since_s"])
        assert regular_since - lost_at <= 3 * T_S + 1e-9, (regular_since, lost_at)
        assert h.spin_until(lambda: int(rig.reports[-1][1].get("dropped_node_lost", "0")) > 0, timeout_s=2.0)


def test_the_liveness_rule() -> None:
    live = NodeLiveness(["a", "b"], 0.4)
    assert live.check(100.0) == []  # nobody reported: nobody lost (start-up order)
    live.beat("a", 0.0)
    live.beat("c", 0.0)  # not watched
    assert live.check(0.4) == [] and live.check(0.41) == ["a"] and live.check(5.0) == []  # once per loss
    assert live.lost() == ["a"] and live.age("a", 1.0) == pytest.approx(1.0) and live.age("b", 1.0) is None
    assert live.beat("a", 6.0) is True and live.lost() == [] and live.beat("a", 6.1) is False
    assert NodeLiveness(["a"], 0.0).check(1e9) == []  # timeout 0: off


def _start_feature_ingest() -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([ROOT, *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    return subprocess.Popen(
        [sys.executable, "-m", "spiral_avoid.nodes.feature_ingest", "--ros-args", "-p", "use_sim_time:=true",
         "-p", "diagnostics_period_s:=0.1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True,
    )


def test_a_stopped_and_a_killed_process_are_each_detected_within_half_a_second() -> None:
    """A real feature_ingest reporting every 0.1 s: SIGSTOP (hung) is detected within 0.5 s and SIGCONT
    brings it back; SIGKILL (dead) is detected within 0.5 s too."""
    proc = _start_feature_ingest()
    try:
        with Harness() as h:
            rig = Rig(h, watched_nodes="feature_ingest")
            node = rig.node
            h.set_time(1.0, wait_for=[node])

            def heard_from_it() -> bool:
                return node.liveness.age("feature_ingest", time.monotonic()) is not None

            assert h.spin_until(heard_from_it, timeout_s=30.0), "feature_ingest never reported"
            h.spin_for(0.6)
            assert node.liveness.lost() == []  # it keeps reporting: never lost

            for sig in (signal.SIGSTOP, signal.SIGKILL):
                # The report just before the signal: spin until one arrives fresh, then signal at once.
                assert h.spin_until(lambda: (a := node.liveness.age("feature_ingest", time.monotonic())) is not None
                                    and a < 0.02, timeout_s=2.0)
                t_sig = time.monotonic()
                os.kill(proc.pid, sig)
                assert h.spin_until(lambda: node.liveness.lost() == ["feature_ingest"], timeout_s=2.0), sig
                delay = time.monotonic() - t_sig
                assert delay <= DETECT_WITHIN_S, (sig, delay)
                if sig == signal.SIGSTOP:
                    os.kill(proc.pid, signal.SIGCONT)
                    assert h.spin_until(lambda: node.liveness.lost() == [], timeout_s=2.0)
                    assert int(node.health.counters.get("node_recoveries", 0)) == 1
            assert int(node.health.counters["node_losses"]) == 2
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
