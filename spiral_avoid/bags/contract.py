"""What the bags carry, in terms of the graph's topic contract (:mod:`spiral_avoid.nodes.topics`).

Replay inputs are the sensor side of the graph (bearing, attitude, velocity); replay outputs are
what the four avoidance nodes publish; ground truth and the encounter record come from the sim.
QoS profiles are written in rosbag2's metadata-v9 form.
"""

from __future__ import annotations

from typing import Any

from spiral_avoid.bags.writer import QosDict, default_qos
from spiral_avoid.nodes import topics

INPUTS: tuple[topics.Topic, ...] = (topics.CAMERA_BEARING, topics.ATTITUDE, topics.VELOCITY)
"""Topics offline replay needs (their header stamps are the time base)."""

OUTPUTS: tuple[topics.Topic, ...] = (
    topics.FEATURES, topics.REFERENCE, topics.DECISION, topics.VPC_OUTPUT, topics.MODE, topics.J_PSI,
    topics.SUPERVISOR_STATE, topics.SETPOINT,
)
"""What the avoidance nodes publish; replay writes its own versions of these."""

TRUTH: tuple[topics.Topic, ...] = (topics.TRUTH_OWN, topics.TRUTH_INTRUDER, topics.TRUTH_RANGE, topics.ENCOUNTER)
"""Ground truth and the encounter record (sim only); copied into replay bags for context."""

BY_NAME: dict[str, topics.Topic] = {t.root_name: t for t in topics.ALL_TOPICS}


def contract_qos(topic: topics.Topic) -> list[QosDict]:
    """The offered QoS of ``topic``'s publisher, as one rosbag2 profile dict."""
    if topic.latched:
        return [default_qos(durability="transient_local", depth=1)]
    deadline = round(3.0 * topic.period_s * 1e9) if topic.period_s > 0 else None
    return [default_qos(depth=5, deadline_ns=deadline)]


def qos_from_profile(profile: Any) -> QosDict:
    """An rclpy ``QoSProfile`` (e.g. from ``get_publishers_info_by_topic``) as a rosbag2 profile dict."""

    def name(policy: Any) -> str:
        return str(getattr(policy, "name", policy)).lower()

    def dur(d: Any) -> dict[str, int]:
        ns = int(getattr(d, "nanoseconds", 0))
        if ns <= 0 or ns >= 9223372036854775807:
            return {"sec": 9223372036, "nsec": 854775807}
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

    return {
        "history": name(profile.history),
        "depth": int(profile.depth),
        "reliability": name(profile.reliability),
        "durability": name(profile.durability),
        "deadline": dur(profile.deadline),
        "lifespan": dur(profile.lifespan),
        "liveliness": name(profile.liveliness),
        "liveliness_lease_duration": dur(profile.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(profile.avoid_ros_namespace_conventions),
    }
