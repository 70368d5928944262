"""``avoidance_decision``: Algorithms 1-2 once, at first detection k_d.

Subscribes ``/avoidance/features`` (``sensor_msgs/JointState`` from ``feature_ingest``) and
``/vehicle/attitude`` (``sensor_msgs/Imu``). The first features message with ``effort[0] == 1``
(rate filter ready), fresh on the node clock and with an attitude sample within
``attitude_max_age_s`` of its stamp, defines k_d: the node runs
:func:`~spiral_avoid.core.decision.decide` on its features and decision rates (``effort[2:4]``;
``velocity`` if a message lacks them), ``overtaking`` from the parameter of that name,
records ``psi_kd`` = heading (ZYX yaw of that attitude, rad) and publishes, latched
(transient-local, depth 1, so late joiners get them):

- ``/avoidance/reference`` (``sensor_msgs/JointState``): ``name`` ``["sigma_ref", "gamma_ref",
  "psi_kd"]``, ``position`` in rad, ``header.stamp`` = time of k_d (the features' stamp);
- ``/avoidance/decision`` (``diagnostic_msgs/DiagnosticStatus``): level OK, name
  ``avoidance_decision``, ``message`` = the decision's one-line explanation, ``values``: branch,
  colatitude_branch, azimuth_branch, colatitude_rule, azimuth_rule, sigma_ref, gamma_ref, psi_kd
  (rad, ``repr`` floats), k_d_s (s), overtaking.

The decision is taken once per node lifetime; later features are counted and ignored.
"""

from __future__ import annotations

import sys
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.decision import Decision, DecisionConfig, decide
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import declare_node_params, run_node
from spiral_avoid.nodes.conversions import (
    AttitudeBuffer,
    InputSpec,
    NodeHealth,
    age_ok,
    declare_local_params,
    joint_state,
    logger,
    now_s,
    parse_attitude,
    parse_features,
)

NODE_NAME = "avoidance_decision"
LOCAL = LOCAL_SCHEMA[NODE_NAME]


def decision_status(d: Decision, *, psi_kd: float, k_d_s: float, overtaking: bool) -> DiagnosticStatus:
    """The DECISION message of a decision taken at ``k_d_s`` (s) with heading ``psi_kd`` (rad)."""
    info = d.as_dict()
    st = DiagnosticStatus()
    st.level = DiagnosticStatus.OK
    st.name = NODE_NAME
    st.hardware_id = "spiral_avoid"
    st.message = d.explanation
    pairs: list[tuple[str, str]] = [
        (key, str(info[key]))
        for key in ("branch", "colatitude_branch", "azimuth_branch", "colatitude_rule", "azimuth_rule")
    ]
    pairs += [
        ("sigma_ref", repr(d.sigma_ref)),
        ("gamma_ref", repr(d.gamma_ref)),
        ("psi_kd", repr(psi_kd)),
        ("k_d_s", repr(k_d_s)),
        ("eta", repr(d.eta)),
        ("overtaking", str(overtaking).lower()),
    ]
    st.values = [KeyValue(key=k, value=v) for k, v in pairs]
    return st


class AvoidanceDecisionNode(Node):
    """The avoidance-decision stage as a node; ``kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.params = declare_node_params(self, NODE_NAME)
        image_period = float(self.params["image_period_s"])
        local = declare_local_params(
            self,
            LOCAL,
            {
                "overtaking": False,
                "attitude_max_age_s": 0.2,
                "features_max_age_s": 3.0 * image_period,
                "diagnostics_period_s": 1.0,
            },
        )
        self.attitude_max_age_s = float(local["attitude_max_age_s"])
        self.features_max_age_s = float(local["features_max_age_s"])
        self.max_ahead_s = image_period
        self.cfg = DecisionConfig.from_params(self.params)
        self.attitudes = AttitudeBuffer()
        self.decision: Decision | None = None
        self.psi_kd: float | None = None
        self.k_d_s: float | None = None
        self.health = NodeHealth(
            self,
            {
                "attitude": InputSpec(self.attitude_max_age_s, required=True),
                "features": InputSpec(self.features_max_age_s, required=False),
            },
            period_s=float(local["diagnostics_period_s"]),
        )
        self.health.info(decided="false")
        self.ref_pub = self.create_publisher(JointState, topics.REFERENCE.name, topics.qos_for(topics.REFERENCE))
        self.decision_pub = self.create_publisher(
            DiagnosticStatus, topics.DECISION.name, topics.qos_for(topics.DECISION)
        )
        self.create_subscription(Imu, topics.ATTITUDE.name, self.on_attitude, topics.qos_for(topics.ATTITUDE))
        self.create_subscription(JointState, topics.FEATURES.name, self.on_features, topics.qos_for(topics.FEATURES))

    def on_attitude(self, msg: Imu) -> None:
        """Store a checked attitude sample."""
        a = self.health.accept("attitude", parse_attitude, msg, lambda v: v.t)
        if a is not None:
            self.attitudes.add(a)
            self.health.count("attitudes_received")

    def on_features(self, msg: JointState) -> None:
        """Take the decision at the first usable, ready features."""
        try:
            self._on_features(msg)
        except Exception as exc:  # never let one bad message take the node down
            self.health.reject("internal_error", f"{type(exc).__name__}: {exc}")

    def _on_features(self, msg: JointState) -> None:
        try:
            f = parse_features(msg)
        except InvalidInputError as exc:
            self.health.reject("features", str(exc))
            return
        now = now_s(self)
        if not age_ok(now, f.t, self.features_max_age_s, max_ahead_s=self.max_ahead_s):
            self.health.reject("stale_features", f"features stamp {f.t:.3f} s vs node time {now:.3f} s")
            return
        self.health.seen("features", f.t)
        if self.decision is not None:
            self.health.count("features_after_decision")
            return
        if not f.ready:
            self.health.count("features_not_ready")
            return
        try:
            att = self.attitudes.nearest(f.t, self.attitude_max_age_s)
        except InvalidInputError as exc:
            self.health.drop("decision_waiting_for_attitude", f"cannot decide at t={f.t:.3f} s: {exc}")
            return
        self._decide(f, wrap(att.yaw))

    def _decide(self, f: FeatureEstimate, psi_kd: float) -> None:
        overtaking = bool(self.get_parameter("overtaking").value)
        try:
            d = decide(
                f.sigma, f.gamma, f.decision_sigma_dot, f.decision_gamma_dot, overtaking=overtaking, cfg=self.cfg
            )
            ref = joint_state(f.t, topics.REFERENCE_NAMES, (d.sigma_ref, d.gamma_ref, psi_kd))
        except InvalidInputError as exc:
            self.health.reject("decision_input", str(exc))
            return
        self.decision, self.psi_kd, self.k_d_s = d, psi_kd, f.t
        self.ref_pub.publish(ref)
        self.decision_pub.publish(decision_status(d, psi_kd=psi_kd, k_d_s=f.t, overtaking=overtaking))
        self.health.info(decided="true", k_d_s=f"{f.t:.3f}", branch=d.branch)
        logger(self).info(f"decision at k_d (t={f.t:.3f} s, psi_kd={psi_kd:.3f} rad): {d.explanation}")


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid avoidance_decision``."""
    return run_node(AvoidanceDecisionNode, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
