"""The graph's topic contract: names, standard message types, frames, units, rates and QoS.

Only standard messages travel between nodes. Where none fits exactly, the closest one carries a
documented field mapping (see README, "Topics"). Small named vectors use ``sensor_msgs/JointState``:
``name`` labels each entry, ``position`` holds the values, ``velocity`` their rates, and the header
stamp (sim time) lets every consumer reject stale data.

Names are relative (``camera/bearing``), so a node's namespace applies: started with
``-r __ns:=/uav1`` a node uses ``/uav1/camera/bearing``; without one, ``/camera/bearing`` as before.
Two stay absolute: ``/clock`` (rclpy's TimeSource subscribes to it; a namespaced graph remaps it,
``-r /clock:=/uav1/clock``) and ``/diagnostics`` (the ROS convention, read by diagnostic_aggregator;
shared by every vehicle of the domain, so its consumers match statuses by the node's fully qualified
name, see :func:`spiral_avoid.nodes.naming.status_name`).

Input contract beyond the type (checked by every subscriber that uses
:class:`~spiral_avoid.nodes.input_gate.InputGate`, before any parsing):

- ``frame_ids``: the native ``header.frame_id`` values a message may carry (the first is the one
  publishers set), and ``ros_frames``: the ROS-convention frames converted into ``frame_ids[0]`` at
  parse time (:func:`~spiral_avoid.nodes.native_frames.to_native`, the same
  :mod:`spiral_avoid.core.frames` functions in the nodes and in replay). Names follow REP-103/105 and
  PX4's ROS 2 convention: native body ``base_link_frd`` (FRD), world ``odom_ned`` (NED), camera
  ``camera_frd``; converted: an attitude in ``base_link`` (FLU body w.r.t. ENU), a velocity or pose in
  ``odom`` or ``map`` (ENU), a bearing or size in an optical frame (``*_optical``, ``*_optical_frame``:
  z forward, x right, y down). A message in any other frame is rejected (``rejected_<input>_frame``,
  the log line names the frame received and the accepted ones), never used. Empty ``frame_id`` is the
  contract of the JointState topics whose frame the topic itself implies (features, reference).
- ``rate_limit_hz`` / ``rate_burst``: the most messages a subscriber takes, a token bucket refilled at
  ``rate_limit_hz`` per second of node clock or of wall clock, whichever advanced more (so a sim run
  faster than real time, or a replay at 50x, is not throttled, and a frozen sim clock does not
  starve), holding at most ``rate_burst`` tokens. A message that finds the bucket empty is dropped
  (``dropped_<input>_flood``) and the subscription is paused (the executor does not wait on it)
  until a token is back: a flood then costs the node a few messages per period, not one executor
  wake-up per message (measured: a 1 kHz attitude flood cost a ``vpc_controller`` 30-50 % of a core,
  about 0.4 ms per message, most of it rclpy's executor). Limits: three times the nominal rate, a
  burst of 0.2 s at the limit; on-change topics 5 messages/s.

Per input (topic: frame_ids; nominal rate -> limit, burst):

- ``camera/bearing``, ``camera/angular_size``: ``camera_frd`` (or ``*_optical(_frame)``); 10 Hz -> 30 Hz, 6
- ``vehicle/attitude``: ``base_link_frd`` (or ``base_link``, FLU/ENU); 40-50 Hz -> 150 Hz, 30
- ``vehicle/velocity``, ``vehicle/pose``: ``odom_ned`` (or ``odom``, ``map``, ENU); 40-50 Hz -> 150 Hz, 30
- ``avoidance/features``: empty; 10 Hz -> 30 Hz, 6
- ``avoidance/reference``: empty; once -> 5 Hz, 5
- ``vpc/output``: empty or ``fallback``; 40 Hz -> 120 Hz, 24
- ``setpoint/active``: ``vpc`` or ``regular``; 40 Hz -> 120 Hz, 24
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
    frame_ids: tuple[str, ...] | None = None
    """``header.frame_id`` values of the contract (the first is the one publishers set); None: no header."""
    rate_limit_hz: float = 0.0
    """Most messages per second a subscriber takes (token bucket, see the module doc); 0 = no limit."""
    rate_burst: int = 0
    """Tokens the bucket holds: messages taken at once after a quiet spell."""
    ros_frames: tuple[str, ...] = ()
    """``header.frame_id`` values in the ROS convention (REP-103/105) that the nodes and replay convert, at
    parse time, into the native ``frame_ids[0]`` (:func:`frame_kind`); ``*suffix`` matches by suffix."""

    @property
    def root_name(self) -> str:
        """The name in the root namespace (``/camera/bearing``): what a node without a namespace uses,
        and the name bags, ``--map`` and reports use for the contract topic (a namespaced bag's
        ``/uav1/camera/bearing`` is read as it, see :mod:`spiral_avoid.bags.reader`)."""
        return "/" + self.name.lstrip("/")

    def resolved(self, namespace: str = "/") -> str:
        """The fully qualified name in ``namespace`` (``/uav1`` -> ``/uav1/camera/bearing``); absolute stay."""
        if self.name.startswith("/"):
            return self.name
        return namespace.rstrip("/") + "/" + self.name


BODY_FRAME = "base_link_frd"
"""Native body frame: FRD (x forward, y right, z down), PX4's ROS 2 name for it."""
WORLD_FRAME = "odom_ned"
"""Native world frame: local NED (x north, y east, z down), PX4's ROS 2 name for it."""
CAMERA_FRAME = "camera_frd"
"""Native camera frame: FRD of the camera (x along the optical axis, y right, z down in the image)."""
ROS_BODY_FRAMES = ("base_link",)
"""REP-103 body frame (FLU); an attitude in it is the FLU body w.r.t. ENU (``sensor_msgs/Imu`` convention)."""
ROS_WORLD_FRAMES = ("odom", "map")
"""REP-105 world frames (ENU); a pose in them carries the FLU body's orientation w.r.t. ENU."""
OPTICAL_FRAMES = ("*_optical", "*_optical_frame")
"""REP-103 camera optical frames (z forward, x right, y down), matched by suffix."""
LEGACY_FRAMES = {"base_link": BODY_FRAME, "ned": WORLD_FRAME, "camera": CAMERA_FRAME}
"""Frame names this package wrote before adopting REP-103/105 names, with ``base_link`` meaning FRD:
replay reads them as the native frames only when the bag shows it is such a recording (world frame
``ned``), see :mod:`spiral_avoid.bags.offline`; the nodes refuse them."""


CAMERA_BEARING = Topic("camera/bearing", "geometry_msgs/msg/Vector3Stamped", "camera_frd: FRD", "unit vector",
                       0.1, "quadrotor_sim", ("feature_ingest",), frame_ids=(CAMERA_FRAME,),
                       ros_frames=OPTICAL_FRAMES, rate_limit_hz=30.0, rate_burst=6)
CAMERA_ANGULAR_SIZE = Topic("camera/angular_size", "sensor_msgs/msg/JointState", "camera_frd: FRD",
                            "position [theta] rad, name ['angular_size'], stamp = its bearing's", 0.1,
                            "quadrotor_sim", ("feature_ingest",), frame_ids=(CAMERA_FRAME,),
                            ros_frames=OPTICAL_FRAMES, rate_limit_hz=30.0, rate_burst=6)
ATTITUDE = Topic("vehicle/attitude", "sensor_msgs/msg/Imu", "base_link_frd: FRD w.r.t. NED", "quaternion, rad/s",
                 0.02, "mavlink_bridge",
                 ("feature_ingest", "avoidance_decision", "vpc_controller", "resolution_supervisor"),
                 frame_ids=(BODY_FRAME,), ros_frames=ROS_BODY_FRAMES, rate_limit_hz=150.0, rate_burst=30)
VELOCITY = Topic("vehicle/velocity", "geometry_msgs/msg/TwistStamped", "odom_ned: NED", "m/s",
                 0.02, "mavlink_bridge", ("avoidance_decision", "vpc_controller", "resolution_supervisor"),
                 frame_ids=(WORLD_FRAME,), ros_frames=ROS_WORLD_FRAMES, rate_limit_hz=150.0, rate_burst=30)
POSE = Topic("vehicle/pose", "geometry_msgs/msg/PoseStamped", "odom_ned: NED", "m, quaternion",
             0.02, "mavlink_bridge", (), frame_ids=(WORLD_FRAME,), ros_frames=ROS_WORLD_FRAMES,
             rate_limit_hz=150.0, rate_burst=30)
FEATURES = Topic("avoidance/features", "sensor_msgs/msg/JointState", "level, yaw-aligned FRD",
                 "position [sigma, gamma(, angular_size)] rad, velocity rad/s (expansion 1/s)", 0.1, "feature_ingest",
                 ("avoidance_decision", "vpc_controller"), frame_ids=("",), rate_limit_hz=30.0, rate_burst=6)
REFERENCE = Topic("avoidance/reference", "sensor_msgs/msg/JointState", "level, yaw-aligned FRD",
                  "position [sigma*, gamma*, psi_kd] rad", 0.0, "avoidance_decision",
                  ("vpc_controller", "resolution_supervisor"), latched=True, frame_ids=("",), rate_limit_hz=5.0,
                  rate_burst=5)
DECISION = Topic("avoidance/decision", "diagnostic_msgs/msg/DiagnosticStatus", "-", "text, key-values",
                 0.0, "avoidance_decision", ("mavlink_bridge",), latched=True, rate_limit_hz=5.0, rate_burst=5)
VPC_OUTPUT = Topic("vpc/output", "sensor_msgs/msg/JointState", "-",
                   "position [thrust N, yaw_rate rad/s, J_s, psi_0..psi_N rad]", 0.025, "vpc_controller",
                   ("resolution_supervisor",), frame_ids=("", "fallback"), rate_limit_hz=120.0, rate_burst=24)
VPC_SOLVE_TIME = Topic("vpc/solve_time", "std_msgs/msg/Float64", "-", "s", 0.025, "vpc_controller", ())
MODE = Topic("supervisor/mode", "std_msgs/msg/String", "-", "regular|avoiding|resolved", 0.0,
             "resolution_supervisor", ("mavlink_bridge",), latched=True, rate_limit_hz=5.0, rate_burst=5)
J_PSI = Topic("supervisor/j_psi", "std_msgs/msg/Float64", "-", "-", 0.025, "resolution_supervisor", ())
SUPERVISOR_STATE = Topic("supervisor/state", "sensor_msgs/msg/JointState", "-",
                         "name [step(, j_psi)], position [k, J_psi*]; frame_id = mode; stamp = t_k", 0.025,
                         "resolution_supervisor", (), frame_ids=("regular", "avoiding", "resolved"))
SETPOINT = Topic("setpoint/active", "sensor_msgs/msg/JointState", "body FRD",
                 "position [thrust N, yaw_rate rad/s]", 0.025, "resolution_supervisor", ("mavlink_bridge",),
                 frame_ids=("vpc", "regular"), rate_limit_hz=120.0, rate_burst=24)
TRUTH_OWN = Topic("sim/own/pose", "geometry_msgs/msg/PoseStamped", "odom_ned: NED", "m", 0.025, "quadrotor_sim", (),
                  frame_ids=(WORLD_FRAME,))
TRUTH_INTRUDER = Topic("sim/intruder/pose", "geometry_msgs/msg/PoseStamped", "odom_ned: NED", "m", 0.025,
                       "quadrotor_sim", (), frame_ids=(WORLD_FRAME,))
TRUTH_RANGE = Topic("sim/range", "std_msgs/msg/Float64", "-", "m", 0.025, "quadrotor_sim", ())
ENCOUNTER = Topic("sim/encounter", "std_msgs/msg/String", "-", "JSON encounter record", 0.0,
                  "quadrotor_sim", (), latched=True)
CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", "-", "s", 0.0, "quadrotor_sim", ("all",))
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "-", "-", 1.0, "all", ())

ALL_TOPICS = (
    CAMERA_BEARING, CAMERA_ANGULAR_SIZE, ATTITUDE, VELOCITY, POSE, FEATURES, REFERENCE, DECISION, VPC_OUTPUT,
    VPC_SOLVE_TIME, MODE, J_PSI, SUPERVISOR_STATE, SETPOINT, TRUTH_OWN, TRUTH_INTRUDER, TRUTH_RANGE, ENCOUNTER,
    CLOCK, DIAGNOSTICS,
)

VPC_OUTPUT_FIXED = ("thrust", "yaw_rate", "j_s")
SETPOINT_NAMES = ("thrust", "yaw_rate")
SUPERVISOR_STATE_NAMES = ("step", "j_psi")
FEATURE_NAMES = ("sigma", "gamma")
SIZE_NAME = "angular_size"
"""Name of the apparent-size entry: the only one of CAMERA_ANGULAR_SIZE, the optional third of FEATURES."""
REFERENCE_NAMES = ("sigma_ref", "gamma_ref", "psi_kd")


def frame_kind(topic: Topic, frame_id: str) -> str | None:
    """``"native"`` when ``frame_id`` is one of ``topic``'s ``frame_ids`` (or the topic has no header),
    ``"ros"`` when it is one of its ROS-convention ``ros_frames`` (converted at parse time), else None."""
    if topic.frame_ids is None or frame_id in topic.frame_ids:
        return "native"
    for pattern in topic.ros_frames:
        if frame_id == pattern or (pattern.startswith("*") and len(frame_id) > len(pattern) - 1
                                   and frame_id.endswith(pattern[1:])):
            return "ros"
    return None


def frame_ok(topic: Topic, frame_id: str) -> bool:
    """Whether ``frame_id`` is one the contract of ``topic`` allows, natively or converted (always, for a
    topic without frames)."""
    return frame_kind(topic, frame_id) is not None


def accepted_frames(topic: Topic) -> str:
    """The frames ``topic`` accepts, for error messages: ``'base_link_frd' (native) or 'base_link' (converted)``."""
    native = " or ".join(repr(f) for f in topic.frame_ids or ())
    ros = " or ".join(repr(f) for f in topic.ros_frames)
    return f"{native} (native)" + (f", {ros} (converted)" if ros else "")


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


PUBLISHER_DEPTH = 100
"""History the project's stream publishers keep (2.5 s at 40 Hz): a reliable reader that falls behind
(the launcher's monitor or the recorder on a loaded machine) still gets every message once it catches
up, where a depth of 5 lost 48 of 321 pose instants in one loaded run. The nodes' own subscriptions
keep their small depth (:func:`subscription_qos`), so a controller never works through a backlog."""


def qos_for(topic: Topic) -> QoSProfile:
    """The QoS the project's publishers of ``topic`` offer (and its own tools subscribe with)."""
    return latched_qos() if topic.latched else stream_qos(topic, depth=PUBLISHER_DEPTH)


SENSOR_INPUTS = frozenset({"camera/bearing", "camera/angular_size", "vehicle/attitude", "vehicle/velocity"})
"""The inputs a third-party camera or autopilot driver publishes, typically with the sensor-data
profile (best effort): the nodes subscribe to them best effort, which matches every publisher."""


def subscription_qos(topic: Topic, *, depth: int = 5) -> QoSProfile:
    """The QoS the nodes subscribe to ``topic`` with: one that any standard publisher matches.

    DDS matches a reader only if it requests no more than the writer offers: a requested deadline
    fails every publisher that offers none (``ros2 topic pub``, the default and sensor-data
    profiles, any driver), a reliable reader fails a best-effort writer. So streams request no
    deadline (staleness is the node's own check, on the stamps), the sensor inputs
    (:data:`SENSOR_INPUTS`) are read best effort, and the project's internal streams reliably, keep
    last ``depth``, volatile. Latched topics (reference, decision, mode, encounter) keep
    transient-local: a volatile publisher of them is not matched, by design (a late joiner must get
    the reference)."""
    if topic.latched:
        return latched_qos()
    reliability = ReliabilityPolicy.BEST_EFFORT if topic.name in SENSOR_INPUTS else ReliabilityPolicy.RELIABLE
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=DurabilityPolicy.VOLATILE)
