"""``avoidance_decision``: Algorithms 1-2 once, at first detection k_d.

Subscribes ``/avoidance/features`` (``sensor_msgs/JointState`` from ``feature_ingest``),
``/vehicle/attitude`` (``sensor_msgs/Imu``) and ``/vehicle/velocity`` (``geometry_msgs/TwistStamped``,
NED). The first features message with ``effort[0] == 1`` (rate filter ready), fresh on the node
clock and with an attitude sample within ``attitude_max_age_s`` of its stamp, defines k_d: the
node runs :class:`~spiral_avoid.core.decision_stage.DecisionStage` (the in-process pipeline's too:
:func:`~spiral_avoid.core.decision.decide` with the overtaking input) on its features and decision rates
(``effort[2:4]``; ``velocity`` if a message lacks them), records ``psi_kd`` = heading (ZYX yaw of
that attitude, rad) and publishes, latched (transient-local, depth 1, so late joiners get them):

- ``/avoidance/reference`` (``sensor_msgs/JointState``): ``name`` ``["sigma_ref", "gamma_ref",
  "psi_kd"]``, ``position`` in rad, ``header.stamp`` = time of k_d (the features' stamp);
- ``/avoidance/decision`` (``diagnostic_msgs/DiagnosticStatus``): level OK, name
  ``avoidance_decision``, ``message`` = the decision's one-line explanation, ``values``: branch,
  colatitude_branch, azimuth_branch, colatitude_rule, azimuth_rule, sigma_ref, gamma_ref, psi_kd
  (rad, ``repr`` floats), k_d_s (s), eta, overtaking (true/false, the value the decision used),
  overtaking_source (``image`` or ``override``), overtaking_reason (the image cue's reason, one of
  :data:`~spiral_avoid.core.image_cue.REASONS`, or ``override``), overtaking_detail (the cue in
  words), overtaking_image and overtaking_image_reason (the image cue's value and reason, also when
  overridden), image_expansion_rate_per_s,
  image_expansion_std_per_s (1/s), image_nominal_range_m (m), image_intruder_heading_rad (rad),
  image_intruder_speed_mps (m/s) (``nan`` when not computed).

Overtaking (CAR 162(3)) at k_d: the image cue
(:func:`~spiral_avoid.core.image_cue.image_overtaking_cue`) from the features, their
``angular_size`` entry (apparent size and expansion rate; absent when the camera reports no sizes,
and then the cue is false with reason ``no_size``), the heading and yaw rate of that attitude and
the velocity sample nearest the stamp (within ``velocity_max_age_s``, else reason
``no_velocity``), with ``nominal_intruder_size_m`` and ``overtaking_expansion_sigmas``. When the
parameter ``overtaking_override`` is true, the parameter ``overtaking`` decides instead (the cue
is still computed and reported). ``overtaking_cue`` is the in-process runs' choice: the graph has
no ground truth, so ``truth`` there means the image cue too (said once at start-up).

The decision is taken once per node lifetime; later features are counted and ignored.

Every input passes its gate first (:class:`~spiral_avoid.nodes.input_gate.InputGate`): a message whose
``header.frame_id`` is not the contract's (empty for features, ``base_link_frd`` for attitude, ``odom_ned``
for velocity; REP-103 ``base_link`` and ``odom``/``map`` are converted) is rejected
(``rejected_<input>_frame``); beyond the topic's rate limit (30 Hz features,
150 Hz attitude and velocity) messages are dropped (``dropped_<input>_flood``) and the input paused.
"""

from __future__ import annotations

import sys
from collections import deque
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.decision import Decision, DecisionConfig
from spiral_avoid.core.decision_stage import DecisionInput, DecisionStage
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.history import StampedHistory
from spiral_avoid.core.image_cue import ImageCue, ImageCueConfig, check_cue
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import SizeEstimate
from spiral_avoid.core.stage_records import Attitude
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError, declare_node_params, run_node
from spiral_avoid.nodes.health import InputSpec, NodeHealth, logger
from spiral_avoid.nodes.input_gate import GatedCallbackGroup, gated_subscription
from spiral_avoid.nodes.messages import (
    ATTITUDE_DEPTH,
    joint_state,
    parse_attitude,
    parse_features,
    parse_features_size,
    parse_velocity_ned,
)
from spiral_avoid.nodes.node_params import declare_local_params
from spiral_avoid.nodes.stamps import age_ok, now_s

NODE_NAME = "avoidance_decision"
LOCAL = LOCAL_SCHEMA[NODE_NAME]


VELOCITY_HISTORY = 64
"""Velocity samples kept to find the one nearest the features' stamp (1.3 s of 50 Hz telemetry)."""


def overtaking_values(overtaking: bool, source: str, cue: ImageCue | None) -> list[tuple[str, str]]:
    """The DECISION key-values of the overtaking input: the value used, its source (``image``, ``override``,
    in-process also ``truth``), the reason and, when computed, the image cue and its estimates."""
    pairs = [("overtaking", str(overtaking).lower())]
    if source:
        reason = cue.reason if source == "image" and cue is not None else source
        pairs += [("overtaking_source", source), ("overtaking_reason", reason)]
    if cue is not None:
        pairs += [
            ("overtaking_detail", cue.detail),
            ("overtaking_image", str(cue.overtaking).lower()),
            ("overtaking_image_reason", cue.reason),
            ("image_expansion_rate_per_s", repr(cue.expansion_rate_per_s)),
            ("image_expansion_std_per_s", repr(cue.expansion_std_per_s)),
            ("image_nominal_range_m", repr(cue.nominal_range_m)),
            ("image_intruder_heading_rad", repr(cue.intruder_heading_rad)),
            ("image_intruder_speed_mps", repr(cue.intruder_speed_mps)),
        ]
    return pairs


def decision_status(
    d: Decision, *, psi_kd: float, k_d_s: float, overtaking: bool, source: str = "", cue: ImageCue | None = None
) -> DiagnosticStatus:
    """The DECISION message of a decision taken at ``k_d_s`` (s) with heading ``psi_kd`` (rad); ``source``
    and ``cue`` say where the ``overtaking`` input came from (see :func:`overtaking_values`)."""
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
        *overtaking_values(overtaking, source, cue),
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
                "attitude_max_age_s": 0.2,
                "velocity_max_age_s": 0.2,
                "features_max_age_s": 3.0 * image_period,
                "diagnostics_period_s": 1.0,
            },
        )
        self.attitude_max_age_s = float(local["attitude_max_age_s"])
        self.velocity_max_age_s = float(local["velocity_max_age_s"])
        self.features_max_age_s = float(local["features_max_age_s"])
        self.max_ahead_s = image_period
        try:
            cue_choice = check_cue(str(self.params["overtaking_cue"]))
        except ParameterError as exc:
            raise NodeConfigError(f"{NODE_NAME}: parameter 'overtaking_cue': {exc}") from exc
        if cue_choice == "truth":
            logger(self).info("overtaking_cue 'truth' is the in-process simulator's ground truth; the graph has "
                              "none and derives the overtaking cue from the image (overtaking_override: manual)")
        # The graph has no ground truth: cue "truth" is the image cue here; the override is read at k_d.
        self.stage = DecisionStage(
            DecisionConfig.from_params(self.params), ImageCueConfig.from_params(self.params), cue="image"
        )
        self.cfg = self.stage.cfg
        self.attitudes: StampedHistory[Attitude] = StampedHistory(ATTITUDE_DEPTH, what="attitude")
        self.velocities: deque[tuple[float, tuple[float, float, float]]] = deque(maxlen=VELOCITY_HISTORY)
        self.image_cue: ImageCue | None = None
        self.overtaking_source = ""
        self.decision: Decision | None = None
        self.psi_kd: float | None = None
        self.k_d_s: float | None = None
        self.health = NodeHealth(
            self,
            {
                "attitude": InputSpec(self.attitude_max_age_s, required=True),
                "velocity": InputSpec(self.velocity_max_age_s, required=False),
                "features": InputSpec(self.features_max_age_s, required=False),
            },
            period_s=float(local["diagnostics_period_s"]),
        )
        self.health.info(decided="false")
        self.ref_pub = self.create_publisher(JointState, topics.REFERENCE.name, topics.qos_for(topics.REFERENCE))
        self.decision_pub = self.create_publisher(
            DiagnosticStatus, topics.DECISION.name, topics.qos_for(topics.DECISION)
        )
        # Every input behind its gate (contract frame, rate limit), all in one mutually exclusive group.
        self.input_group = GatedCallbackGroup()
        g, h = self.input_group, self.health
        self.attitude_sub = gated_subscription(self, h, g, "attitude", topics.ATTITUDE, Imu, self.on_attitude)
        self.velocity_sub = gated_subscription(
            self, h, g, "velocity", topics.VELOCITY, TwistStamped, self.on_velocity
        )
        self.features_sub = gated_subscription(
            self, h, g, "features", topics.FEATURES, JointState, self.on_features
        )

    def on_attitude(self, msg: Imu) -> None:
        """Store a checked attitude sample."""
        a = self.health.store("attitude", parse_attitude, msg, self.attitudes)
        if a is not None:
            self.health.count("attitudes_received")

    def on_velocity(self, msg: TwistStamped) -> None:
        """Store a checked velocity sample (NED, m/s)."""
        v = self.health.accept("velocity", parse_velocity_ned, msg, lambda s: s[0])
        if v is not None:
            self.velocities.append(v)
            self.health.count("velocities_received")

    def velocity_near(self, t: float) -> tuple[float, float, float] | None:
        """The velocity sample nearest ``t`` (s) if within ``velocity_max_age_s``, else None."""
        if not self.velocities:
            return None
        stamp, v = min(self.velocities, key=lambda s: abs(s[0] - t))
        return v if abs(stamp - t) <= self.velocity_max_age_s else None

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
        self._decide(f, att, self._size_of(msg))

    def _size_of(self, msg: JointState) -> SizeEstimate | None:
        """The features' size entry; a malformed one is rejected and counts as absent."""
        try:
            return parse_features_size(msg)
        except InvalidInputError as exc:
            self.health.reject("features_size", str(exc))
            return None

    def _decide(self, f: FeatureEstimate, att: Attitude, size: SizeEstimate | None) -> None:
        override = bool(self.get_parameter("overtaking_override").value)
        self.stage.override = bool(self.get_parameter("overtaking").value) if override else None
        try:
            rec = self.stage.decide(DecisionInput(f.t, f, size, wrap(att.yaw), att.yaw_rate, self.velocity_near(f.t)))
            ref = joint_state(f.t, topics.REFERENCE_NAMES, (rec.reference.sigma_ref, rec.reference.gamma_ref,
                                                            rec.reference.psi_kd))
        except InvalidInputError as exc:
            self.health.reject("decision_input", str(exc))
            return
        d, ov, psi_kd = rec.decision, rec.overtaking, rec.reference.psi_kd
        self.image_cue, self.overtaking_source = ov.cue, ov.source
        self.decision, self.psi_kd, self.k_d_s = d, psi_kd, f.t
        self.ref_pub.publish(ref)
        self.decision_pub.publish(decision_status(
            d, psi_kd=psi_kd, k_d_s=f.t, overtaking=ov.used, source=ov.source, cue=ov.cue
        ))
        used = str(ov.used).lower()
        self.health.info(decided="true", k_d_s=f"{f.t:.3f}", branch=d.branch, overtaking=used,
                         overtaking_source=ov.source)
        logger(self).info(f"decision at k_d (t={f.t:.3f} s, psi_kd={psi_kd:.3f} rad): {d.explanation}; "
                          f"overtaking {used} ({ov.source}: {ov.cue.detail})")


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid avoidance_decision``."""
    return run_node(AvoidanceDecisionNode, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
