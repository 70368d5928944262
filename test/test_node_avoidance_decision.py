"""Node test of ``avoidance_decision``: head-on decision, latching, decided once."""

from __future__ import annotations

import math

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TwistStamped
from node_harness import Harness, counter, sim_time_overrides, stamp_s, start_and_interrupt, status_value
from rclpy.node import Node
from sensor_msgs.msg import JointState
from test_image_cue import fly_to_kd
from test_pipeline_overtaking import DEAD_AHEAD

from spiral_avoid.nodes import topics
from spiral_avoid.nodes.avoidance_decision import AvoidanceDecisionNode
from spiral_avoid.nodes.messages import features_msg_from_estimate
from spiral_avoid.nodes.stamps import time_msg

NAME = "avoidance_decision"
SIGMA_OFFSET = math.radians(35.0)


def make_node(h: Harness, **params: object) -> AvoidanceDecisionNode:
    node = AvoidanceDecisionNode(
        context=h.context, parameter_overrides=sim_time_overrides(diagnostics_period_s=0.05, **params)
    )
    h.add(node)
    return node


def test_head_on_convergent_target_turns_right_latched_and_decided_once() -> None:
    with Harness() as h:
        node = make_node(h)
        refs = h.collect(topics.REFERENCE, JointState)
        decisions = h.collect(topics.DECISION, DiagnosticStatus)
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        h.set_time(30.0, wait_for=[node])
        h.publish_attitude(29.9, yaw=0.3)
        h.publish_attitude(30.04, yaw=0.41)
        assert h.spin_until(lambda: counter(diags, NAME, "attitudes_received") == 2)

        # head-on, slightly above the horizon, converging in azimuth: gamma * gamma_dot < 0 < eta
        sigma, gamma, sigma_dot, gamma_dot = math.pi / 2 + 0.1, 0.05, 0.0, -0.05  # product -2.5e-3
        h.publish_features(30.0, sigma, gamma, sigma_dot, gamma_dot, ready=False)  # rate filter not warm yet
        assert h.spin_until(lambda: counter(diags, NAME, "features_not_ready") == 1)
        assert refs == [] and decisions == []

        h.set_time(30.05, wait_for=[node])
        # the controller's (responsive) rates say "diverging right"; Algorithms 1-2 must use the decision rates
        h.publish_features(30.05, sigma, gamma, sigma_dot, 0.5, decision_rates=(sigma_dot, gamma_dot))
        assert h.spin_until(lambda: len(refs) == 1 and len(decisions) == 1)
        ref = refs[0]
        assert list(ref.name) == ["sigma_ref", "gamma_ref", "psi_kd"]
        sigma_ref, gamma_ref, psi_kd = ref.position
        assert gamma_ref == pytest.approx(-math.pi / 2, abs=1e-12)
        assert sigma_ref == pytest.approx(math.pi / 2 - SIGMA_OFFSET, abs=1e-6)  # static above: climb
        assert psi_kd == pytest.approx(0.41, abs=1e-9)  # heading of the attitude nearest the features
        assert stamp_s(ref.header.stamp) == pytest.approx(30.05, abs=1e-9)  # time of k_d
        d = decisions[0]
        assert d.level == DiagnosticStatus.OK
        assert d.name == NAME
        assert "CAR 162(2)" in d.message
        assert status_value(d, "azimuth_rule") == "CAR 162(2)"
        assert status_value(d, "azimuth_branch") == "danger/convergent"
        assert float(status_value(d, "gamma_ref")) == gamma_ref
        assert float(status_value(d, "sigma_ref")) == sigma_ref
        assert float(status_value(d, "psi_kd")) == psi_kd
        assert float(status_value(d, "k_d_s")) == pytest.approx(30.05)
        for key in ("branch", "colatitude_branch", "colatitude_rule"):
            assert status_value(d, key), key
        # features without a size entry: the image cue cannot say "overtaking", and says why
        assert (status_value(d, "overtaking"), status_value(d, "overtaking_source"),
                status_value(d, "overtaking_reason")) == ("false", "image", "no_size")

        # a second, different (divergent, right) target does not change the decision
        h.set_time(30.15, wait_for=[node])
        h.publish_features(30.15, math.pi / 2 - 0.3, 1.0, -0.2, 0.2)
        assert h.spin_until(lambda: counter(diags, NAME, "features_after_decision") == 1)
        assert len(refs) == 1 and len(decisions) == 1

        # a late-joining subscriber still gets the (original) reference and decision
        late = h.add(Node("late_joiner", context=h.context))
        late_refs = h.collect(topics.REFERENCE, JointState, node=late)
        late_decisions = h.collect(topics.DECISION, DiagnosticStatus, node=late)
        assert h.spin_until(lambda: len(late_refs) == 1 and len(late_decisions) == 1)
        assert list(late_refs[0].position) == list(ref.position)
        assert late_decisions[0].message == d.message
        h.spin_for(0.1)
        assert len(late_refs) == 1 and len(refs) == 1


def test_overtaking_override_and_waiting_for_attitude() -> None:
    """The manual value decides only with overtaking_override (it used to be the only input)."""
    with Harness() as h:
        node = make_node(h, overtaking_override=True, overtaking=True)
        refs = h.collect(topics.REFERENCE, JointState)
        decisions = h.collect(topics.DECISION, DiagnosticStatus)
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        h.set_time(8.0, wait_for=[node])
        # ready features but no attitude: no decision yet (psi_kd unknown), counted
        h.publish_features(8.0, 1.4, 0.05, 0.0, 0.0)
        assert h.spin_until(lambda: counter(diags, NAME, "dropped_decision_waiting_for_attitude") == 1)
        assert refs == []
        # NaN features are rejected, not decided on
        h.publish_attitude(8.0, yaw=-1.0)
        assert h.spin_until(lambda: counter(diags, NAME, "attitudes_received") == 1)
        h.publish_features(8.0, math.nan, 0.05, 0.0, 0.0)
        assert h.spin_until(lambda: counter(diags, NAME, "rejected_features") == 1)
        assert refs == []
        h.publish_features(8.05, 1.4, 0.05, 0.0, 0.0)
        assert h.spin_until(lambda: len(refs) == 1 and len(decisions) == 1)
        sigma_ref, gamma_ref, psi_kd = refs[0].position
        assert sigma_ref == pytest.approx(1.4)  # overtaking, static: no climb or dive (CAR 162(4))
        assert gamma_ref == pytest.approx(-math.pi / 2)  # overtaking: alter heading to the right
        assert psi_kd == pytest.approx(-1.0)
        assert "CAR 162(3)" in decisions[0].message and "CAR 162(4)" in decisions[0].message
        assert status_value(decisions[0], "overtaking") == "true"
        assert status_value(decisions[0], "overtaking_source") == "override"
        assert status_value(decisions[0], "overtaking_reason") == "override"
        # the image cue is still reported: these features carry no size
        assert status_value(decisions[0], "overtaking_image") == "false"
        assert status_value(decisions[0], "overtaking_image_reason") == "no_size"


def test_executable_starts_and_stops_on_sigint() -> None:
    rc, out = start_and_interrupt("spiral_avoid.nodes.avoidance_decision", NAME)
    assert rc == 0, out
    assert "Traceback" not in out


def publish_velocity_ned(h: Harness, t: float, v: tuple[float, float, float]) -> None:
    msg = TwistStamped()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = topics.WORLD_FRAME
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = (float(c) for c in v)
    h.publisher(topics.VELOCITY, TwistStamped).publish(msg)


@pytest.mark.parametrize("with_velocity", [True, False])
def test_overtaking_from_the_features_size_and_own_velocity(with_velocity: bool) -> None:
    """Features (with their size entry) of an intruder overtaken dead ahead, made by the real filters from
    exact kinematics: the node derives "overtaking" itself, or says it lacks the own velocity."""
    g = DEAD_AHEAD
    k = fly_to_kd(g)
    assert k.size is not None and k.features.ready
    with Harness() as h:
        node = make_node(h)
        refs = h.collect(topics.REFERENCE, JointState)
        decisions = h.collect(topics.DECISION, DiagnosticStatus)
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        h.set_time(k.t, wait_for=[node])
        h.publish_attitude(k.t, yaw=k.psi, yaw_rate=g.omega)
        if with_velocity:
            publish_velocity_ned(h, k.t - 0.02, (math.nan, 0.0, 0.0))  # rejected, never used
            publish_velocity_ned(h, k.t, g.own_v)
        assert h.spin_until(lambda: counter(diags, NAME, "attitudes_received") == 1
                            and counter(diags, NAME, "velocities_received") == int(with_velocity))
        h.publisher(topics.FEATURES, JointState).publish(features_msg_from_estimate(k.features, k.size))
        assert h.spin_until(lambda: len(refs) == 1 and len(decisions) == 1)
        d = decisions[0]
        if with_velocity:
            assert counter(diags, NAME, "rejected_velocity") == 1
            assert (status_value(d, "overtaking"), status_value(d, "overtaking_source"),
                    status_value(d, "overtaking_reason")) == ("true", "image", "overtaking")
            assert status_value(d, "azimuth_rule") == "CAR 162(3)" and "CAR 162(4)" in d.message
            assert refs[0].position[0] == pytest.approx(k.features.sigma)  # no climb or dive
            assert float(status_value(d, "image_expansion_rate_per_s")) == pytest.approx(k.size.expansion_rate_per_s)
            assert float(status_value(d, "image_intruder_speed_mps")) == pytest.approx(0.1, abs=0.05)
        else:
            assert (status_value(d, "overtaking"), status_value(d, "overtaking_reason")) == ("false", "no_velocity")
            assert status_value(d, "azimuth_rule") != "CAR 162(3)"
