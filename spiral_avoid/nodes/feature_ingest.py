"""``feature_ingest``: camera bearing + attitude -> de-rotated spherical features and their rates.

Subscribes ``/camera/bearing`` (``geometry_msgs/Vector3Stamped``, bearing in the camera frame, any
non-zero length) and ``/vehicle/attitude`` (``sensor_msgs/Imu``, orientation of body FRD w.r.t.
NED). Each bearing is paired, after the attitude messages already queued have been taken (see
:mod:`.input_history`), with the attitude sample nearest its stamp (rejected when none lies
within ``attitude_max_age_s``). When the attitude of the bearing's own instant has not arrived yet
(it travels simulator -> MAVLink -> bridge -> DDS, the bearing straight over DDS), the bearing waits
for it, at most ``attitude_wait_s`` (default 50 ms) of wall time, then goes with the nearest older
sample (``bearings_attitude_late``): so the graph pairs each frame with its own instant's attitude as
the in-process loop does, whatever the transport's timing. The bearing is then expressed in the body
frame through the camera mount, levelled with roll and pitch (eq. 19,
:func:`~spiral_avoid.core.geometry.derotate_bearing`) and fused by the feature-rate filter at the
bearing's stamp (:class:`~spiral_avoid.core.rates.FeatureRateFilter`): the stage
:class:`~spiral_avoid.core.feature_stage.FeatureStage`, which the in-process pipeline uses too.

Subscribes ``/camera/angular_size`` (``sensor_msgs/JointState``, ``name ["angular_size"]``,
``position [theta]`` rad, stamped with its bearing's stamp) too, when the camera reports sizes: a
size is paired with the bearing of the same stamp (the sizes queued are taken first, as the
attitudes are) and fused by the expansion-rate filter
(:class:`~spiral_avoid.core.size_rate.SizeRateFilter`); a size that arrives after its bearing was
published is fused then (``sizes_late``) and shows in the next frame's features.

Publishes ``/avoidance/features`` (``sensor_msgs/JointState``), stamped with the bearing's stamp:

- ``name``: ``["sigma", "gamma"]``, plus ``"angular_size"`` while sizes arrive (the last one fused
  within ``max_frame_gap_s``); consumers that read sigma and gamma read the first two entries
- ``position``: ``[sigma, gamma]``, rad (colatitude from +z down in [0, pi], azimuth in [-pi, pi)),
  then theta (rad), the filtered apparent size
- ``velocity``: ``[sigma_dot, gamma_dot]``, rad/s, from the responsive rate filter (the controller's),
  then the expansion rate ``d ln(theta)/dt`` (1/s, positive while the range closes)
- ``effort`` (not per joint: a documented auxiliary vector of 5 values, 8 with the size entry):
  ``[ready, frames, decision_sigma_dot, decision_gamma_dot, rate_std(, size_ready, size_frames,
  expansion_std)]``. ``ready`` is 1.0 once the filter may be used for the decision (at least
  ``min_frames_for_rate`` frames since its last (re)start and the slow filter's rate std at most
  ``ready_rate_std_radps``), else 0.0; ``frames`` is that frame count; ``decision_*_dot`` (rad/s)
  are the slow filter's rates, the ones Algorithms 1-2 use; ``rate_std`` (rad/s) is its rate
  standard deviation; ``size_ready`` (1/0) and ``size_frames`` are the size filter's, and
  ``expansion_std`` (1/s) the standard deviation of the expansion rate.

Every input passes its gate first (:class:`~spiral_avoid.nodes.input_gate.InputGate`): a message whose
``header.frame_id`` is not the contract's (``camera_frd`` for bearings and sizes, ``base_link_frd``
for attitude; the REP-103 frames ``*_optical_frame`` and ``base_link`` are converted into them, see
:func:`~spiral_avoid.nodes.native_frames.to_native`) is rejected (``rejected_<input>_frame``), and beyond
the topic's rate limit (30 Hz bearings and sizes, 150 Hz attitude; :mod:`~spiral_avoid.nodes.topics`)
messages are dropped (``dropped_<input>_flood``) and the input paused, so a flood cannot starve the node.

Rejected (nothing published, a ``rejected_*`` counter and a throttled log line): non-finite or
zero-length bearings, bearings with no attitude near their stamp, bearings older than
``bearing_max_age_s`` or from the future (node clock), frames out of time order, bad attitudes.
Sizes that are not finite, not in ``[1e-6, pi]`` rad, stale or from the future (same limits as the
bearings) or out of time order are rejected alone (``rejected_bad_size``, ``rejected_stale_size``):
the bearing is still published, without a new size.
``/diagnostics`` carries the counters and the input ages.
"""

from __future__ import annotations

import math
import sys
from typing import Any

from geometry_msgs.msg import Vector3Stamped
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.feature_stage import FeatureStage
from spiral_avoid.core.history import SNAP_S, StampedHistory
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.params import load_params
from spiral_avoid.core.size_rate import SizeEstimate
from spiral_avoid.core.stage_records import Attitude
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import declare_node_params, run_node, stamp_to_s
from spiral_avoid.nodes.health import InputSpec, NodeHealth
from spiral_avoid.nodes.input_gate import GatedCallbackGroup, gated_subscription
from spiral_avoid.nodes.input_history import take_pending
from spiral_avoid.nodes.messages import (
    ATTITUDE_DEPTH,
    features_msg_from_estimate,
    parse_angular_size,
    parse_attitude,
)
from spiral_avoid.nodes.node_params import declare_local_params
from spiral_avoid.nodes.stamps import age_ok, now_s

NODE_NAME = "feature_ingest"
LOCAL = LOCAL_SCHEMA[NODE_NAME]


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
                "attitude_wait_s": 0.05,
                "bearing_max_age_s": 5.0 * image_period,
                "camera_mount_rpy_rad": mount_default,
                "diagnostics_period_s": 1.0,
            },
        )
        self.attitude_max_age_s = float(local["attitude_max_age_s"])
        self.attitude_wait_s = float(local["attitude_wait_s"])
        self._waiting: tuple[float, tuple[float, float, float]] | None = None
        """A bearing (stamp s, camera-frame vector) waiting for the attitude of its instant (``wait_timer``)."""
        self.bearing_max_age_s = float(local["bearing_max_age_s"])
        self.max_ahead_s = image_period
        self.stage = FeatureStage.from_mount_rpy(self.params, [float(v) for v in local["camera_mount_rpy_rad"]])
        self.mount = self.stage.mount
        self.filter = self.stage.filter
        self.size_filter = self.stage.size_filter
        self.sizes: StampedHistory[tuple[float, float]] = StampedHistory()
        """(stamp s, theta rad) of the sizes not fused yet, looked up by their bearing's stamp."""
        self._last_bearing_t: float | None = None
        self.attitudes: StampedHistory[Attitude] = StampedHistory(ATTITUDE_DEPTH, what="attitude")
        self.health = NodeHealth(
            self,
            {
                "attitude": InputSpec(self.attitude_max_age_s, required=True),
                "bearing": InputSpec(self.bearing_max_age_s, required=False),
                "size": InputSpec(self.bearing_max_age_s, required=False),
            },
            period_s=float(local["diagnostics_period_s"]),
        )
        self.pub = self.create_publisher(JointState, topics.FEATURES.name, topics.qos_for(topics.FEATURES))
        # Every input behind its gate (contract frame, rate limit), all in one mutually exclusive group.
        self.input_group = GatedCallbackGroup()
        g, h = self.input_group, self.health
        self.attitude_sub = gated_subscription(self, h, g, "attitude", topics.ATTITUDE, Imu, self.on_attitude)
        self.size_sub = gated_subscription(self, h, g, "size", topics.CAMERA_ANGULAR_SIZE, JointState, self.on_size)
        self.bearing_sub = gated_subscription(
            self, h, g, "bearing", topics.CAMERA_BEARING, Vector3Stamped, self.on_bearing
        )
        # A bearing whose instant's attitude has not arrived yet (it travels sim -> MAVLink -> bridge -> DDS,
        # the bearing sim -> DDS) waits for it on the wall clock, at most attitude_wait_s.
        self.wait_timer = self.create_timer(
            max(self.attitude_wait_s, 1e-3), self._on_wait_expired, callback_group=g,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self.wait_timer.cancel()

    def on_attitude(self, msg: Imu) -> None:
        """Store a checked attitude sample."""
        a = self.health.store("attitude", parse_attitude, msg, self.attitudes)
        if a is not None:
            self.health.count("attitudes_received")
            waiting = self._waiting
            if waiting is not None and a.t >= waiting[0] - SNAP_S:
                self._release_waiting()

    def _on_wait_expired(self) -> None:
        if self._waiting is not None:
            self.health.count("bearings_attitude_late")
            self._release_waiting()

    def _release_waiting(self) -> None:
        waiting, self._waiting = self._waiting, None
        self.wait_timer.cancel()
        if waiting is not None:
            try:
                self._derotate(waiting[0], waiting[1])
            except Exception as exc:  # never let one bad frame take the node down
                self.health.reject("internal_error", f"{type(exc).__name__}: {exc}")

    def on_size(self, msg: JointState) -> None:
        """Keep a checked size for its bearing; fuse it at once if that bearing was already published."""
        try:
            self._take_size(msg)
        except Exception as exc:  # never let one bad message take the node down
            self.health.reject("internal_error", f"{type(exc).__name__}: {exc}")

    def _take_size(self, msg: JointState) -> None:
        try:
            t, theta = parse_angular_size(msg)
        except InvalidInputError as exc:
            self.health.reject("bad_size", str(exc))
            return
        now = now_s(self)
        if not age_ok(now, t, self.bearing_max_age_s, max_ahead_s=self.max_ahead_s):
            self.health.reject("stale_size", f"size stamp {t:.3f} s vs node time {now:.3f} s")
            return
        self.health.seen("size", t)
        self.health.count("sizes_received")
        if self._last_bearing_t is not None and abs(t - self._last_bearing_t) <= SNAP_S:
            if self._fuse_size(t, theta):  # its bearing went out without it: the next frame carries it
                self.health.count("sizes_late")
            return
        self.sizes.add(t, (t, theta))

    def _fuse_size(self, t: float, theta: float) -> bool:
        """Fuse the size of the frame at ``t`` (once); False when rejected or fused already."""
        try:
            return self.stage.size(t, theta)
        except InvalidInputError as exc:
            self.health.reject("bad_size", f"size at t={t:.3f} s: {exc}")
            return False

    def _size_for(self, t: float) -> SizeEstimate | None:
        """Fuse the size stamped ``t`` if one is held; the size estimate at ``t`` while sizes arrive, else None."""
        held = self.sizes.at(t)
        if held is not None and abs(held[0] - t) <= SNAP_S:
            self._fuse_size(t, held[1])
        return self.stage.size_estimate(t)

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
        take_pending((self.attitude_sub, self.size_sub))  # this instant's attitude and size may be queued behind it
        if self._waiting is not None:  # the previous frame still waits: it goes with what there is
            self.health.count("bearings_attitude_late")
            self._release_waiting()
        latest = self.attitudes.latest()
        if self.attitude_wait_s > 0.0 and (latest is None or latest.t < t - SNAP_S):
            self._waiting = (t, p)
            self.wait_timer.reset()
            return
        self._derotate(t, p)

    def _derotate(self, t: float, p: tuple[float, float, float]) -> None:
        """De-rotate the bearing ``p`` (camera frame) of instant ``t`` with the nearest attitude; publish."""
        try:
            att = self.attitudes.nearest(t, self.attitude_max_age_s)
        except InvalidInputError as exc:
            self.health.reject("no_attitude", f"bearing at t={t:.3f} s: {exc}")
            return
        try:
            est = self.stage.frame(t, p, att.roll, att.pitch)
        except InvalidInputError as exc:
            self.health.reject("bad_bearing", f"bearing at t={t:.3f} s: {exc}")
            return
        self._last_bearing_t = t
        out = features_msg_from_estimate(est, self._size_for(t))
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
