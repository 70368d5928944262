"""Any standard publisher feeds the nodes: the sensor-data profile (best effort, what camera and
autopilot drivers use), the default profile and `ros2 topic pub`'s (reliable, volatile, no
deadline) all match feature_ingest's subscriptions, and it publishes features from them."""

from __future__ import annotations

import math
from typing import Any

import pytest
from geometry_msgs.msg import Vector3Stamped
from node_harness import Harness, sim_time_overrides, stamp_s
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.nodes import topics
from spiral_avoid.nodes.feature_ingest import FeatureIngestNode

PROFILES = {
    "sensor_data": qos_profile_sensor_data,
    "default": QoSProfile(depth=10),
    "ros2_topic_pub": QoSProfile(depth=1),
}


@pytest.mark.parametrize("profile", list(PROFILES))
def test_feature_ingest_takes_bearings_and_attitude_from_a_standard_publisher(profile: str) -> None:
    qos = PROFILES[profile]
    with Harness() as h:
        node = FeatureIngestNode(context=h.context, parameter_overrides=sim_time_overrides())
        h.add(node)
        feats = h.collect(topics.FEATURES, JointState)
        pubs: dict[str, Any] = {
            t.name: h.probe.create_publisher(cls, t.name, qos)
            for t, cls in ((topics.ATTITUDE, Imu), (topics.CAMERA_BEARING, Vector3Stamped))
        }
        h._pubs.update(pubs)  # the harness's publish_* helpers now publish with this profile
        assert h.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 5.0), (
            f"{profile}: feature_ingest's subscriptions do not match this publisher"
        )
        for i in range(3):
            t = 10.0 + 0.1 * i
            h.set_time(t, wait_for=[node])
            h.publish_attitude(t)
            assert h.spin_until(lambda t=t: node.attitudes.latest() is not None
                                and node.attitudes.latest().t == pytest.approx(t))
            h.publish_bearing(t, [math.sqrt(0.5), 0.0, math.sqrt(0.5)])
            assert h.spin_until(lambda n=i + 1: len(feats) >= n), f"{profile}: frame {i} not fused"
            assert stamp_s(feats[-1].header.stamp) == pytest.approx(t, abs=1e-9)
            assert feats[-1].position[0] == pytest.approx(math.pi / 4, abs=1e-6)
