"""``feature_ingest``: camera bearing + attitude -> de-rotated spherical features and their rates.

Subscribes ``/camera/bearing`` (``geometry_msgs/Vector3Stamped``, bearing in the camera frame, any
non-zero length) and ``/vehicle/attitude`` (``sensor_msgs/Imu``, orientation of body FRD w.r.t.
NED). Each bearing is paired, after the attitude messages already queued have been taken (see
:mod:`.input_history`), with the attitude sample nearest its stamp (rejected when none lies
within ``attitude_max_age_s``), expressed in the body frame through the camera mount, levelled
with roll and pitch (eq. 19, :func:`~spiral_avoid.core.geometry.derotate_bearing`) and fused by the
feature-rate filter at the bearing's stamp (:class:`~spiral_avoid.core.rates.FeatureRateFilter`).

Publishes ``/avoidance/features`` (``sensor_msgs/JointState``), stamped with the bearing's stamp:

- ``name``: ``["sigma", "gamma"]``
- ``position``: ``[sigma, gamma]``, rad (colatitude from +z down in [0, pi], azimuth in [-pi, pi))
- ``velocity``: ``[sigma_dot, gamma_dot]``, rad/s, from the responsive rate filter (the controller's)
- ``effort`` (not per joint: a documented auxiliary vector of 5 values):
  ``[ready, frames, decision_sigma_dot, decision_gamma_dot, rate_std]``. ``ready`` is 1.0 once the
  filter may be used for the decision (at least ``min_frames_for_rate`` frames since its last
  (re)start and the slow filter's rate std at most ``ready_rate_std_radps``), else 0.0; ``frames``
  is that frame count; ``decision_*_dot`` (rad/s) are the slow filter's rates, the ones
  Algorithms 1-2 use; ``rate_std`` (rad/s) is its rate standard deviation.

Rejected (nothing published, a ``rejected_*`` counter and a throttled log line): non-finite or
zero-length bearings, bearings with no attitude near their stamp, bearings older than
``bearing_max_age_s`` or from the future (node clock), frames out of time order, bad attitudes.
``/diagnostics`` carries the counters and the input ages.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.geometry import Mat3, derotate_bearing, rot_pitch, rot_roll, rot_yaw
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.params import load_params
from spiral_avoid.core.rates import FeatureRateFilter, RateFilterConfig
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import declare_node_params, run_node, stamp_to_s
from spiral_avoid.nodes.conversions import (
    AttitudeBuffer,
    InputSpec,
    NodeHealth,
    age_ok,
    declare_local_params,
    features_msg_from_estimate,
    now_s,
    parse_attitude,
)
from spiral_avoid.nodes.input_history import take_pending

NODE_NAME = "feature_ingest"
LOCAL = LOCAL_SCHEMA[NODE_NAME]


def mount_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """Camera -> body rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` of the mount angles (rad), as the sim uses."""
    return np.asarray(rot_yaw(yaw) @ rot_pitch(pitch) @ rot_roll(roll), dtype=float)


class FeatureIngestNode(Node):
    """The feature-ingest stage as a node; ``kwargs`` go to :class:`rclpy.node.Node` (context, overrides)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.params = declare_node_params(self, NODE_NAME)
        image_period = float(self.params["image_period_s"])
        mount_default = [float(v) for v in load_params()["quadrotor_sim"]["camera_mount_rpy_rad"]]
        local = declare_local_params(
            self,
            LOCAL,
            {
                "attitude_max_age_s": 0.2,
                "bearing_max_age_s": 5.0 * image_period,
                "camera_mount_rpy_rad": mount_default,
                "diagnostics_period_s": 1.0,
            },
        )
        self.attitude_max_age_s = float(local["attitude_max_age_s"])
        self.bearing_max_age_s = float(local["bearing_max_age_s"])
        self.max_ahead_s = image_period
        rpy = [float(v) for v in local["camera_mount_rpy_rad"]]
        self.mount: Mat3 | None = mount_matrix(*rpy) if any(rpy) else None
        self.filter = FeatureRateFilter(RateFilterConfig.from_params(self.params))
        self.attitudes = AttitudeBuffer()
        self.health = NodeHealth(
            self,
            {
                "attitude": InputSpec(self.attitude_max_age_s, required=True),
                "bearing": InputSpec(self.bearing_max_age_s, required=False),
            },
            period_s=float(local["diagnostics_period_s"]),
        )
        self.pub = self.create_publisher(JointState, topics.FEATURES.name, topics.qos_for(topics.FEATURES))
        self.attitude_sub = self.create_subscription(
            Imu, topics.ATTITUDE.name, self.on_attitude, topics.qos_for(topics.ATTITUDE)
        )
        self.create_subscription(
            Vector3Stamped, topics.CAMERA_BEARING.name, self.on_bearing, topics.qos_for(topics.CAMERA_BEARING)
        )

    def on_attitude(self, msg: Imu) -> None:
        """Store a checked attitude sample."""
        a = self.health.accept("attitude", parse_attitude, msg, lambda v: v.t)
        if a is not None:
            self.attitudes.add(a)
            self.health.count("attitudes_received")

    def on_bearing(self, msg: Vector3Stamped) -> None:
        """De-rotate one bearing, update the rate filter, publish the features."""
        try:
            self._ingest(msg)
        except Exception as exc:  # never let one bad frame take the node down
            self.health.reject("internal_error", f"{type(exc).__name__}: {exc}")

    def _ingest(self, msg: Vector3Stamped) -> None:
        t = stamp_to_s(msg.header.stamp)
        p = (float(msg.vector.x), float(msg.vector.y), float(msg.vector.z))
        if not all(math.isfinite(v) for v in p):
            self.health.reject("nonfinite_bearing", f"bearing at t={t:.3f} s has a non-finite component {p!r}")
            return
        now = now_s(self)
        if not age_ok(now, t, self.bearing_max_age_s, max_ahead_s=self.max_ahead_s):
            self.health.reject("stale_bearing", f"bearing stamp {t:.3f} s vs node time {now:.3f} s")
            return
        take_pending((self.attitude_sub,))  # the attitude of this instant may be queued behind the bearing
        try:
            att = self.attitudes.nearest(t, self.attitude_max_age_s)
        except InvalidInputError as exc:
            self.health.reject("no_attitude", f"bearing at t={t:.3f} s: {exc}")
            return
        try:
            f = derotate_bearing(p, att.roll, att.pitch, mount=self.mount)
            est = self.filter.update(t, f.sigma, f.gamma)
        except InvalidInputError as exc:
            self.health.reject("bad_bearing", f"bearing at t={t:.3f} s: {exc}")
            return
        out = features_msg_from_estimate(est)
        self.pub.publish(out)
        self.health.count("features_published")
        self.health.seen("bearing", t)
        self.health.info(filter_restarts=str(self.filter.restarts))
        self.health.info(ready=str(est.ready).lower())


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid feature_ingest``."""
    return run_node(FeatureIngestNode, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
