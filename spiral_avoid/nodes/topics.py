"""The graph's topic contract: names, standard message types, frames, units, rates and QoS.

Only standard messages travel between nodes. Where none fits exactly, the closest one carries a
documented field mapping (see README, "Topics"). Small named vectors use ``sensor_msgs/JointState``:
``name`` labels each entry, ``position`` holds the values, ``velocity`` their rates, and the header
stamp (sim time) lets every consumer reject stale data.
"""

from __future__ import annotations

from dataclasses import dataclass

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


@dataclass(frozen=True)
class Topic:
    """One topic of the graph; ``period_s`` is the nominal period in sim time (0 = on change)."""

    name: str
    type_name: str
    frame: str
    units: str
    period_s: float
    publisher: str
    subscribers: tuple[str, ...]
    latched: bool = False


CAMERA_BEARING = Topic("/camera/bearing", "geometry_msgs/msg/Vector3Stamped", "camera (FRD)", "unit vector",
                       0.1, "quadrotor_sim", ("feature_ingest",))
CAMERA_ANGULAR_SIZE = Topic("/camera/angular_size", "sensor_msgs/msg/JointState", "camera (FRD)",
                            "position [theta] rad, name ['angular_size'], stamp = its bearing's", 0.1,
                            "quadrotor_sim", ("feature_ingest",))
ATTITUDE = Topic("/vehicle/attitude", "sensor_msgs/msg/Imu", "base_link FRD w.r.t. NED", "quaternion, rad/s",
                 0.02, "mavlink_bridge",
                 ("feature_ingest", "avoidance_decision", "vpc_controller", "resolution_supervisor"))
VELOCITY = Topic("/vehicle/velocity", "geometry_msgs/msg/TwistStamped", "NED", "m/s",
                 0.02, "mavlink_bridge", ("avoidance_decision", "vpc_controller", "resolution_supervisor"))
POSE = Topic("/vehicle/pose", "geometry_msgs/msg/PoseStamped", "NED", "m, quaternion",
             0.02, "mavlink_bridge", ())
FEATURES = Topic("/avoidance/features", "sensor_msgs/msg/JointState", "level, yaw-aligned FRD",
                 "position [sigma, gamma(, angular_size)] rad, velocity rad/s (expansion 1/s)", 0.1, "feature_ingest",
                 ("avoidance_decision", "vpc_controller"))
REFERENCE = Topic("/avoidance/reference", "sensor_msgs/msg/JointState", "level, yaw-aligned FRD",
                  "position [sigma*, gamma*, psi_kd] rad", 0.0, "avoidance_decision",
                  ("vpc_controller", "resolution_supervisor"), latched=True)
DECISION = Topic("/avoidance/decision", "diagnostic_msgs/msg/DiagnosticStatus", "-", "text, key-values",
                 0.0, "avoidance_decision", (), latched=True)
VPC_OUTPUT = Topic("/vpc/output", "sensor_msgs/msg/JointState", "-",
                   "position [thrust N, yaw_rate rad/s, J_s, psi_0..psi_N rad]", 0.025, "vpc_controller",
                   ("resolution_supervisor",))
VPC_SOLVE_TIME = Topic("/vpc/solve_time", "std_msgs/msg/Float64", "-", "s", 0.025, "vpc_controller", ())
MODE = Topic("/supervisor/mode", "std_msgs/msg/String", "-", "regular|avoiding|resolved", 0.0,
             "resolution_supervisor", (), latched=True)
J_PSI = Topic("/supervisor/j_psi", "std_msgs/msg/Float64", "-", "-", 0.025, "resolution_supervisor", ())
SETPOINT = Topic("/setpoint/active", "sensor_msgs/msg/JointState", "base_link FRD",
                 "position [thrust N, yaw_rate rad/s]", 0.025, "resolution_supervisor", ("mavlink_bridge",))
TRUTH_OWN = Topic("/sim/own/pose", "geometry_msgs/msg/PoseStamped", "NED", "m", 0.025, "quadrotor_sim", ())
TRUTH_INTRUDER = Topic("/sim/intruder/pose", "geometry_msgs/msg/PoseStamped", "NED", "m", 0.025,
                       "quadrotor_sim", ())
TRUTH_RANGE = Topic("/sim/range", "std_msgs/msg/Float64", "-", "m", 0.025, "quadrotor_sim", ())
ENCOUNTER = Topic("/sim/encounter", "std_msgs/msg/String", "-", "JSON encounter record", 0.0,
                  "quadrotor_sim", (), latched=True)
CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", "-", "s", 0.0, "quadrotor_sim", ("all",))
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "-", "-", 1.0, "all", ())

ALL_TOPICS = (
    CAMERA_BEARING, CAMERA_ANGULAR_SIZE, ATTITUDE, VELOCITY, POSE, FEATURES, REFERENCE, DECISION, VPC_OUTPUT,
    VPC_SOLVE_TIME, MODE, J_PSI, SETPOINT, TRUTH_OWN, TRUTH_INTRUDER, TRUTH_RANGE, ENCOUNTER, CLOCK, DIAGNOSTICS,
)

VPC_OUTPUT_FIXED = ("thrust", "yaw_rate", "j_s")
SETPOINT_NAMES = ("thrust", "yaw_rate")
FEATURE_NAMES = ("sigma", "gamma")
SIZE_NAME = "angular_size"
"""Name of the apparent-size entry: the only one of CAMERA_ANGULAR_SIZE, the optional third of FEATURES."""
REFERENCE_NAMES = ("sigma_ref", "gamma_ref", "psi_kd")


def stream_qos(topic: Topic, *, depth: int = 5) -> QoSProfile:
    """Best-effort-free reliable stream; a deadline of 3 nominal periods (wall time) when periodic."""
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE)
    if topic.period_s > 0.0:
        qos.deadline = Duration(seconds=3.0 * topic.period_s)
    return qos


def latched_qos() -> QoSProfile:
    """Transient-local, depth 1: late joiners get the last message (decision, reference, mode)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def qos_for(topic: Topic) -> QoSProfile:
    """The QoS every publisher and subscriber of ``topic`` uses."""
    return latched_qos() if topic.latched else stream_qos(topic)
