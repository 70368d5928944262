"""Message <-> plain value helpers shared by the nodes, and the health record each node reports.

Every ``parse_*`` function checks its message completely (names, lengths, NaN/inf) and raises
:class:`~spiral_avoid.core.errors.InvalidInputError` with a one-line reason, so a node turns any bad
input into a counter and a throttled log line instead of a traceback. Builders never emit NaN.

Attitude convention (``sensor_msgs/Imu`` on ``/vehicle/attitude``, frame ``base_link_frd``):
``orientation`` is the rotation of the body FRD frame w.r.t. NED, i.e. it maps body vectors to NED;
its ZYX Euler angles are ``R = Rz(yaw) Ry(pitch) Rx(roll)``. ``angular_velocity`` is the body (FRD)
rate, rad/s. Inputs in the ROS convention (REP-103: ``base_link`` FLU w.r.t. ENU, ``odom``/``map``
ENU, ``*_optical_frame`` cameras) are converted into these frames by :func:`to_native` before any
parsing (the gate of every subscription runs it); every other frame is refused.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.subscription import Subscription
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core import frames
from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.geometry import euler_from_quaternion as euler_from_quaternion  # re-exported for the nodes
from spiral_avoid.core.geometry import quaternion_from_euler as quaternion_from_euler
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.params import ParamSpec, ParamValue, validate_value
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import MIN_ANGULAR_SIZE_RAD, SizeEstimate
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import (
    NodeConfigError,
    check_known_overrides,
    check_rules,
    descriptor,
    override_error,
    stamp_to_s,
)
from spiral_avoid.nodes.loop_timing import LoopTiming
from spiral_avoid.nodes.naming import node_status_name

_T = TypeVar("_T")


# --- time ------------------------------------------------------------------------------------------


def time_msg(t: float) -> TimeMsg:
    """Seconds -> builtin_interfaces/Time (``t`` >= 0)."""
    ns = max(0, round(t * 1e9))
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def now_s(node: Node) -> float:
    """The node clock's time in seconds (sim time when ``use_sim_time`` is set)."""
    return float(node.get_clock().now().nanoseconds) * 1e-9


def logger(node: Node) -> Any:
    """``node.get_logger()`` (untyped in rclpy's stubs)."""
    return node.get_logger()  # type: ignore[no-untyped-call]


def age_ok(now: float, stamp: float, max_age_s: float, *, max_ahead_s: float = 0.0) -> bool:
    """True when ``stamp`` lies in ``[now - max_age_s, now + max_ahead_s]`` (s)."""
    return now - max_age_s <= stamp <= now + max_ahead_s


# --- attitude --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Attitude:
    """One attitude sample: stamp (s), ZYX Euler angles (rad) and body yaw rate (rad/s, FRD)."""

    t: float
    roll: float
    pitch: float
    yaw: float
    yaw_rate: float


def parse_velocity(msg: TwistStamped) -> tuple[float, float]:
    """VELOCITY (TwistStamped, NED) -> ``(stamp s, z_dot m/s down positive)``; raises on NaN/inf."""
    v = msg.twist.linear
    values = (float(v.x), float(v.y), float(v.z))
    if not all(math.isfinite(c) for c in values):
        raise InvalidInputError(f"velocity has a non-finite component: {values!r}")
    return stamp_to_s(msg.header.stamp), values[2]


def parse_velocity_ned(msg: TwistStamped) -> tuple[float, tuple[float, float, float]]:
    """VELOCITY (TwistStamped, NED) -> ``(stamp s, (v_n, v_e, v_d) m/s)``; raises on NaN/inf."""
    t, _ = parse_velocity(msg)
    v = msg.twist.linear
    return t, (float(v.x), float(v.y), float(v.z))


def parse_attitude(msg: Imu) -> Attitude:
    """ATTITUDE (Imu) -> :class:`Attitude`; raises :class:`InvalidInputError` on NaN/inf or a zero quaternion."""
    q = msg.orientation
    roll, pitch, yaw = euler_from_quaternion(float(q.x), float(q.y), float(q.z), float(q.w))
    rate = float(msg.angular_velocity.z)
    if not math.isfinite(rate):
        raise InvalidInputError(f"attitude yaw rate is not finite: {rate!r}")
    return Attitude(stamp_to_s(msg.header.stamp), roll, pitch, yaw, rate)


class AttitudeBuffer:
    """The last few attitude samples, to pair an image with the attitude nearest its stamp."""

    def __init__(self, maxlen: int = 64) -> None:
        self._samples: deque[Attitude] = deque(maxlen=maxlen)

    def add(self, a: Attitude) -> None:
        """Store a sample (samples older than the newest are kept in order of arrival)."""
        self._samples.append(a)

    @property
    def latest(self) -> Attitude | None:
        """The most recently received sample."""
        return self._samples[-1] if self._samples else None

    def nearest(self, t: float, max_gap_s: float) -> Attitude:
        """The sample nearest ``t`` (s); raises :class:`InvalidInputError` if none is within ``max_gap_s``."""
        if not self._samples:
            raise InvalidInputError("no attitude received yet")
        best = min(self._samples, key=lambda a: abs(a.t - t))
        gap = abs(best.t - t)
        if gap > max_gap_s:
            raise InvalidInputError(f"nearest attitude is {gap:.3f} s away from t={t:.3f} s (limit {max_gap_s:.3f} s)")
        return best


# --- named vectors (JointState) -------------------------------------------------------------------


def joint_state(
    t: float,
    names: Sequence[str],
    position: Sequence[float],
    *,
    velocity: Sequence[float] = (),
    effort: Sequence[float] = (),
    frame_id: str = "",
) -> JointState:
    """A JointState named vector stamped ``t`` (s). Raises :class:`InvalidInputError` on non-finite values."""
    values = [float(v) for v in (*position, *velocity, *effort)]
    if not all(math.isfinite(v) for v in values):
        raise InvalidInputError(f"refusing to publish non-finite values in {list(names)!r}: {values!r}")
    if len(position) != len(names) or (velocity and len(velocity) != len(names)):
        raise InvalidInputError(f"JointState {list(names)!r} needs {len(names)} values per field")
    msg = JointState()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


def _finite(values: Iterable[float], what: str) -> list[float]:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise InvalidInputError(f"{what} has a non-finite value: {out!r}")
    return out


def _check_names(msg: JointState, names: Sequence[str], what: str) -> None:
    if list(msg.name[: len(names)]) != list(names):
        raise InvalidInputError(f"{what}: expected names {list(names)!r}, got {list(msg.name)!r}")
    if len(msg.position) != len(msg.name):
        raise InvalidInputError(f"{what}: {len(msg.name)} names but {len(msg.position)} positions")


def features_msg(
    t: float,
    sigma: float,
    gamma: float,
    sigma_dot: float,
    gamma_dot: float,
    *,
    ready: bool,
    frames: int,
    decision_rates: tuple[float, float] | None = None,
    rate_std: float | None = None,
    size: SizeEstimate | None = None,
) -> JointState:
    """FEATURES: position [sigma, gamma], velocity [sigma_dot, gamma_dot], effort [ready 1/0, frames,
    decision_sigma_dot, decision_gamma_dot, rate_std] (the last three only when ``decision_rates`` is given).

    With ``size`` (and ``decision_rates``): a third entry ``angular_size`` with position theta (rad) and
    velocity the expansion rate ``d ln(theta)/dt`` (1/s), and effort[5:8] = [size ready 1/0, size frames,
    expansion-rate std 1/s]."""
    effort: tuple[float, ...] = (1.0 if ready else 0.0, float(frames))
    names: tuple[str, ...] = topics.FEATURE_NAMES
    position: tuple[float, ...] = (sigma, gamma)
    velocity: tuple[float, ...] = (sigma_dot, gamma_dot)
    if decision_rates is not None:
        std = rate_std if rate_std is not None and math.isfinite(rate_std) else -1.0
        effort += (float(decision_rates[0]), float(decision_rates[1]), std)
        if size is not None:
            names += (topics.SIZE_NAME,)
            position += (size.angular_size_rad,)
            velocity += (size.expansion_rate_per_s,)
            effort += (1.0 if size.ready else 0.0, float(size.frames), size.expansion_std_per_s)
    return joint_state(t, names, position, velocity=velocity, effort=effort)


def features_msg_from_estimate(est: FeatureEstimate, size: SizeEstimate | None = None) -> JointState:
    """FEATURES of a :class:`~spiral_avoid.core.rates.FeatureEstimate` (stamped ``est.t``), decision rates
    included, and of the apparent-size estimate at the same instant when given."""
    return features_msg(
        est.t,
        est.sigma,
        est.gamma,
        est.sigma_dot,
        est.gamma_dot,
        ready=est.ready,
        frames=est.frames,
        decision_rates=(est.decision_sigma_dot, est.decision_gamma_dot),
        rate_std=est.rate_std,
        size=size,
    )


def parse_features(msg: JointState) -> FeatureEstimate:
    """FEATURES -> the :class:`~spiral_avoid.core.rates.FeatureEstimate` it carries: stamp (s), features
    (rad), controller rates (rad/s), readiness and frame count, the decision filter's rates (rad/s;
    the controller rates when the message has none) and its rate std (rad/s, NaN when absent).

    Raises :class:`InvalidInputError` when malformed or non-finite.
    """
    _check_names(msg, topics.FEATURE_NAMES, "features")
    if len(msg.velocity) != len(msg.name) or len(msg.effort) < 1:
        raise InvalidInputError("features: need one velocity per name and effort[0] (ready flag)")
    sigma, gamma = _finite(msg.position[:2], "features position")
    sigma_dot, gamma_dot = _finite(msg.velocity[:2], "features velocity")
    effort = _finite(msg.effort, "features effort")
    if not 0.0 <= sigma <= math.pi:
        raise InvalidInputError(f"features: sigma must lie in [0, pi], got {sigma!r}")
    frames = int(effort[1]) if len(effort) > 1 else 0
    d_sigma_dot, d_gamma_dot = (effort[2], effort[3]) if len(effort) > 3 else (sigma_dot, gamma_dot)
    rate_std = effort[4] if len(effort) > 4 and effort[4] >= 0.0 else math.nan
    return FeatureEstimate(
        stamp_to_s(msg.header.stamp),
        sigma,
        wrap(gamma),
        sigma_dot,
        gamma_dot,
        effort[0] >= 0.5,
        frames,
        d_sigma_dot,
        d_gamma_dot,
        rate_std,
    )


def parse_features_size(msg: JointState) -> SizeEstimate | None:
    """The ``angular_size`` entry of a FEATURES message as a :class:`~spiral_avoid.core.size_rate.SizeEstimate`
    (stamp s, theta rad, expansion rate and its std 1/s, readiness, frames), or None when the message has
    none (a camera without sizes). Raises :class:`InvalidInputError` when the entry is malformed."""
    names = list(msg.name)
    if topics.SIZE_NAME not in names:
        return None
    i = names.index(topics.SIZE_NAME)
    if i >= len(msg.position) or i >= len(msg.velocity) or len(msg.effort) < 8:
        raise InvalidInputError("features: the angular_size entry needs a position, a velocity and effort[5:8]")
    theta, rate = _finite((msg.position[i], msg.velocity[i]), "features angular_size")
    ready, frames, std = _finite(msg.effort[5:8], "features size effort")
    if not MIN_ANGULAR_SIZE_RAD <= theta <= math.pi or std < 0.0:
        raise InvalidInputError(f"features: angular size {theta!r} rad or its rate std {std!r} out of range")
    return SizeEstimate(stamp_to_s(msg.header.stamp), theta, rate, std, int(frames), ready >= 0.5)


def angular_size_msg(t: float, theta: float, *, frame_id: str = topics.CAMERA_FRAME) -> JointState:
    """CAMERA_ANGULAR_SIZE: ``name ["angular_size"]``, ``position [theta]`` (rad), stamp ``t`` (s) = its bearing's."""
    return joint_state(t, (topics.SIZE_NAME,), (theta,), frame_id=frame_id)


def parse_angular_size(msg: JointState) -> tuple[float, float]:
    """CAMERA_ANGULAR_SIZE -> ``(stamp s, theta rad)``; raises :class:`InvalidInputError` unless the one entry
    is named ``angular_size`` and ``theta`` is finite and in ``[1e-6, pi]``."""
    _check_names(msg, (topics.SIZE_NAME,), "angular size")
    (theta,) = _finite(msg.position[:1], "angular size")
    if not MIN_ANGULAR_SIZE_RAD <= theta <= math.pi:
        raise InvalidInputError(f"angular size must lie in [1e-6, pi] rad, got {theta!r}")
    return stamp_to_s(msg.header.stamp), theta


@dataclass(frozen=True)
class Reference:
    """REFERENCE: stamp = time of k_d (s), reference features and heading at k_d (rad)."""

    t: float
    sigma_ref: float
    gamma_ref: float
    psi_kd: float


def parse_reference(msg: JointState) -> Reference:
    """REFERENCE -> :class:`Reference`; raises :class:`InvalidInputError` when malformed or non-finite."""
    _check_names(msg, topics.REFERENCE_NAMES, "reference")
    sigma_ref, gamma_ref, psi_kd = _finite(msg.position[:3], "reference")
    return Reference(stamp_to_s(msg.header.stamp), sigma_ref, gamma_ref, psi_kd)


FALLBACK_FRAME = "fallback"
"""``header.frame_id`` of a VPC_OUTPUT that came from the controller's bounded fallback."""


def vpc_output_names(horizon: int) -> list[str]:
    """VPC_OUTPUT names: thrust, yaw_rate, j_s, psi_0 .. psi_N."""
    return [*topics.VPC_OUTPUT_FIXED, *(f"psi_{i}" for i in range(horizon + 1))]


@dataclass(frozen=True)
class VPCOutput:
    """VPC_OUTPUT: stamp (s), u* = (thrust N, yaw-rate command rad/s), J_s*, predicted headings (rad)."""

    t: float
    thrust: float
    yaw_rate: float
    j_s: float
    headings: tuple[float, ...]
    fallback: bool


def parse_vpc_output(msg: JointState) -> VPCOutput:
    """VPC_OUTPUT -> :class:`VPCOutput`; raises :class:`InvalidInputError` when malformed or non-finite."""
    _check_names(msg, topics.VPC_OUTPUT_FIXED, "vpc output")
    if len(msg.position) < 4:
        raise InvalidInputError("vpc output: no predicted headings")
    values = _finite(msg.position, "vpc output")
    return VPCOutput(
        stamp_to_s(msg.header.stamp),
        values[0],
        values[1],
        values[2],
        tuple(values[3:]),
        msg.header.frame_id == FALLBACK_FRAME,
    )


# --- parameters beyond the core schema --------------------------------------------------------------


def declare_local_params(
    node: Node, table: Mapping[str, ParamSpec], defaults: Mapping[str, ParamValue]
) -> dict[str, Any]:
    """Declare node-local parameters (not in the shared YAML) with descriptors and validated defaults.

    ``defaults`` maps each name to its default, ``table`` (normally the node's
    :data:`~spiral_avoid.core.local_params.LOCAL_SCHEMA` section) names to specs. Raises
    :class:`NodeConfigError` naming the key when an override has the wrong type or range, or when the
    values break a rule between parameters (:func:`~spiral_avoid.nodes.common.check_rules`); later
    sets are validated the same way.
    """
    section = next((name for name, t in LOCAL_SCHEMA.items() if t is table), None)
    if section is not None:
        check_known_overrides(node, section)
    specs = {key: table[key] for key in defaults}
    values: dict[str, Any] = {}
    for key, default in defaults.items():
        spec = specs[key]
        try:
            param = node.declare_parameter(key, default, descriptor(key, spec))
            values[key] = validate_value(node.get_name(), key, param.value, spec)
        except (ParameterException, ParameterError) as exc:
            raise NodeConfigError(f"{node.get_name()}: parameter '{key}': {override_error(key, exc)}") from exc
    check_rules(node.get_name(), values)

    def on_set(params: list[Parameter]) -> SetParametersResult:
        for p in params:
            if p.name in specs:
                try:
                    validate_value("set_parameters", p.name, p.value, specs[p.name])
                except ParameterError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)
    return values


# --- health and diagnostics -------------------------------------------------------------------------


@dataclass(frozen=True)
class InputSpec:
    """An input watched for freshness: max age (s, sim time) and whether its absence is a warning."""

    max_age_s: float
    required: bool = True


class NodeHealth:
    """Counters, input freshness and throttled logging of one node; publishes ``/diagnostics``.

    Counters named ``rejected_*`` (bad input) and ``dropped_*`` (work skipped) raise the status to
    WARN when they grew since the previous report; a required input that is stale or was never
    received does too. The report runs on the wall (steady) clock, so it keeps reporting while the
    sim is paused, which is exactly when staleness matters; its stamp and ages are node-clock time.
    """

    def __init__(
        self,
        node: Node,
        inputs: Mapping[str, InputSpec],
        *,
        period_s: float = 1.0,
        log_period_s: float = 2.0,
        callback_group: Any = None,
    ) -> None:
        self.node = node
        self.inputs = dict(inputs)
        self.log_period_s = log_period_s
        self.counters: dict[str, int] = {}
        self._info: dict[str, str] = {}
        self._last_stamp: dict[str, float] = {}
        self._last_log: dict[str, float] = {}
        self._reported: dict[str, int] = {}
        self._lock = threading.RLock()  # callbacks of several groups may update it concurrently
        self.loop: LoopTiming | None = None
        """The node's control-rate loop timing, reported as ``loop_*`` values (see :meth:`time_loop`)."""
        self._pub = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS.name, topics.qos_for(topics.DIAGNOSTICS))
        self._timer = node.create_timer(
            period_s, self.publish, callback_group=callback_group, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def time_loop(self, period_s: float) -> LoopTiming:
        """Start reporting the jitter of the node's control-rate loop; the node calls ``.tick`` on the result."""
        self.loop = LoopTiming(period_s)
        return self.loop

    def count(self, key: str, n: int = 1) -> int:
        """Add ``n`` to counter ``key``; returns the new value."""
        with self._lock:
            self.counters[key] = self.counters.get(key, 0) + n
            return self.counters[key]

    def info(self, **values: str) -> None:
        """Set free-form key-values reported after the counters."""
        with self._lock:
            self._info.update(values)

    def accept(self, name: str, parse: Callable[[Any], _T], msg: Any, stamp_of: Callable[[_T], float]) -> _T | None:
        """Parse ``msg`` of input ``name``: count and log a rejection (None) or mark the input seen."""
        try:
            value = parse(msg)
        except InvalidInputError as exc:
            self.reject(name, str(exc))
            return None
        self.seen(name, stamp_of(value))
        return value

    def seen(self, name: str, stamp_s: float) -> None:
        """Record that input ``name`` delivered a usable message stamped ``stamp_s`` (s)."""
        with self._lock:
            self._last_stamp[name] = stamp_s

    def last_stamp(self, name: str) -> float | None:
        """Stamp (s) of the last usable message of ``name``."""
        return self._last_stamp.get(name)

    def reject(self, key: str, reason: str) -> None:
        """Count ``rejected_<key>`` and log ``reason`` (throttled per key)."""
        n = self.count(f"rejected_{key}")
        self._log(key, f"rejected input ({key}, {n} so far): {reason}", warn=True)

    def drop(self, key: str, reason: str) -> None:
        """Count ``dropped_<key>`` (work not done, e.g. nothing published this tick) and warn (throttled)."""
        n = self.count(f"dropped_{key}")
        self._log(key, f"{reason} ({key}, {n} so far)", warn=True)

    def note(self, key: str, text: str) -> None:
        """Count ``key`` for an expected, harmless event (e.g. idle before k_d) and log it at info, throttled."""
        n = self.count(key)
        self._log(key, f"{text} ({key}, {n} so far)", warn=False)

    def _log(self, key: str, text: str, *, warn: bool) -> None:
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) < self.log_period_s:
            return
        self._last_log[key] = now
        log = logger(self.node)
        if warn:
            log.warning(text)
        else:
            log.info(text)

    def status(self) -> DiagnosticStatus:
        """The node's DiagnosticStatus now: counters, input ages (s, node clock) and a summary."""
        now = now_s(self.node)
        problems: list[str] = []
        values: list[KeyValue] = []
        ready = all(self._last_stamp.get(n) is not None for n, spec in self.inputs.items() if spec.required)
        values.append(KeyValue(key="inputs_ready", value=str(ready).lower()))  # every required input seen once
        for name, spec in self.inputs.items():
            stamp = self._last_stamp.get(name)
            if stamp is None:
                values.append(KeyValue(key=f"age_{name}_s", value="never"))
                if spec.required:
                    problems.append(f"{name} never received")
                continue
            age = now - stamp
            values.append(KeyValue(key=f"age_{name}_s", value=f"{age:.3f}"))
            fresh = age <= spec.max_age_s
            values.append(KeyValue(key=f"fresh_{name}", value=str(fresh).lower()))
            if spec.required and not fresh:
                problems.append(f"{name} stale ({age:.2f} s)")
        grown = [
            k
            for k, v in self.counters.items()
            if k.startswith(("rejected_", "dropped_")) and v > self._reported.get(k, 0)
        ]
        if grown:
            problems.append("new " + ", ".join(f"{k}={self.counters[k]}" for k in grown))
        values.extend(KeyValue(key=k, value=str(v)) for k, v in sorted(self.counters.items()))
        values.extend(KeyValue(key=k, value=v) for k, v in self._info.items())
        st = DiagnosticStatus()
        st.level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        st.name = node_status_name(self.node)  # fully qualified: /diagnostics is shared by namespaces
        st.hardware_id = "spiral_avoid"
        st.message = "; ".join(problems) if problems else "ok"
        st.values = values
        return st

    def publish(self) -> None:
        """Publish one DiagnosticArray with this node's status."""
        try:
            # The loop summary outside the lock: the loop's own thread (the sim's) takes it to count.
            loop = {} if self.loop is None else self.loop.summary()
            with self._lock:
                st = self.status()
                self._reported = dict(self.counters)
            st.values.extend(KeyValue(key=k, value=v) for k, v in loop.items())
            arr = DiagnosticArray()
            arr.header.stamp = self.node.get_clock().now().to_msg()
            arr.status = [st]
            self._pub.publish(arr)
        except Exception as exc:  # diagnostics must never take the node down
            self._log("diagnostics", f"cannot publish diagnostics: {exc}", warn=True)


# --- frames: ROS-convention inputs into the native frames ------------------------------------------


def _vec(v: Any) -> frames.Vec3:
    return (float(v.x), float(v.y), float(v.z))


def _set_vec(v: Any, xyz: frames.Vec3) -> None:
    v.x, v.y, v.z = xyz


def _quat(q: Any) -> frames.Quat:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


def _set_quat(q: Any, xyzw: frames.Quat) -> None:
    q.x, q.y, q.z, q.w = xyzw


def _imu_from_ros(msg: Imu) -> None:
    """Imu in ``base_link``: orientation FLU w.r.t. ENU, rates and accelerations FLU -> FRD w.r.t. NED, FRD."""
    _set_quat(msg.orientation, frames.flu_enu_to_frd_ned(_quat(msg.orientation)))
    _set_vec(msg.angular_velocity, frames.flu_to_frd(_vec(msg.angular_velocity)))
    _set_vec(msg.linear_acceleration, frames.flu_to_frd(_vec(msg.linear_acceleration)))
    for name in ("orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance"):
        setattr(msg, name, list(frames.covariance_flu_to_frd(list(getattr(msg, name)))))


def _twist_from_ros(msg: Any) -> None:
    """TwistStamped in ``odom``/``map``: linear (m/s) and angular (rad/s) ENU -> NED."""
    _set_vec(msg.twist.linear, frames.enu_to_ned(_vec(msg.twist.linear)))
    _set_vec(msg.twist.angular, frames.enu_to_ned(_vec(msg.twist.angular)))


def _pose_from_ros(msg: Any) -> None:
    """PoseStamped in ``odom``/``map``: position ENU -> NED (m), orientation FLU w.r.t. ENU -> FRD w.r.t. NED."""
    p = msg.pose.position
    p.x, p.y, p.z = frames.enu_to_ned(_vec(p))
    _set_quat(msg.pose.orientation, frames.flu_enu_to_frd_ned(_quat(msg.pose.orientation)))


def _vector_from_optical(msg: Any) -> None:
    """Vector3Stamped bearing in an optical frame (z forward, x right, y down) -> the camera's FRD frame."""
    _set_vec(msg.vector, frames.optical_to_frd(_vec(msg.vector)))


def _frame_only(msg: Any) -> None:
    """An apparent size (rad) is the same in every frame of the camera: only the name changes."""


_FROM_ROS: dict[str, Callable[[Any], None]] = {
    "sensor_msgs/msg/Imu": _imu_from_ros,
    "geometry_msgs/msg/TwistStamped": _twist_from_ros,
    "geometry_msgs/msg/PoseStamped": _pose_from_ros,
    "geometry_msgs/msg/Vector3Stamped": _vector_from_optical,
    "sensor_msgs/msg/JointState": _frame_only,
}
"""The conversion of each input type from its topic's ROS-convention frames (see :mod:`.topics`)."""


def frame_refusal(topic: topics.Topic, frame_id: str) -> str:
    """The one-line reason a message of ``topic`` in ``frame_id`` is refused: the frame and the accepted ones."""
    return f"{topic.name}: frame_id {frame_id!r} is not accepted; accepted: {topics.accepted_frames(topic)}"


def to_native(topic: topics.Topic, msg: Any, *, legacy: bool = False) -> str:
    """Bring ``msg`` of ``topic``, in place, into the topic's native frame (``frame_ids[0]``).

    Returns ``"native"`` (nothing to do), ``"ros"`` (converted from a REP-103/105 frame by
    :mod:`spiral_avoid.core.frames`, ``header.frame_id`` set to the native one) or ``"legacy"`` (with
    ``legacy``: a frame name of this package's earlier bags, :data:`~.topics.LEGACY_FRAMES`, in which
    ``base_link`` was FRD; renamed, values unchanged). Raises :class:`InvalidInputError` with
    :func:`frame_refusal` for any other frame. Non-finite values are converted as they are: the parser
    that follows rejects them.
    """
    frame = str(msg.header.frame_id)
    kind = topics.frame_kind(topic, frame)
    if kind == "native":
        return kind
    native = topic.frame_ids[0] if topic.frame_ids else ""
    if legacy and topics.LEGACY_FRAMES.get(frame) == native:
        msg.header.frame_id = native
        return "legacy"
    convert = _FROM_ROS.get(topic.type_name)
    if kind is None or convert is None:
        raise InvalidInputError(frame_refusal(topic, frame))
    convert(msg)
    msg.header.frame_id = native
    return kind


# --- input admission: frame and rate before any parsing ---------------------------------------------


class TokenBucket:
    """``rate_hz`` tokens per second, at most ``burst`` held; refilled by whichever of the node clock
    and the wall clock advanced more since the last call (s), so sim time faster than real time is
    not throttled and a frozen sim clock does not starve an input. Pure arithmetic, no locking."""

    def __init__(self, rate_hz: float, burst: int) -> None:
        if not (rate_hz > 0.0 and burst >= 1):
            raise ValueError(f"need rate_hz > 0 and burst >= 1, got {rate_hz!r}, {burst!r}")
        self.rate_hz = float(rate_hz)
        self.burst = float(burst)
        self.tokens = float(burst)
        self._node_t: float | None = None
        self._wall_t = 0.0

    def take(self, node_t: float, wall_t: float) -> bool:
        """Take one token at node time ``node_t`` and wall time ``wall_t`` (s); False when none is left."""
        if self._node_t is not None:
            # a node clock that jumped back (restarted sim, second replay) refills by the wall clock only
            dt = max(wall_t - self._wall_t, node_t - self._node_t, 0.0)
            self.tokens = min(self.burst, self.tokens + dt * self.rate_hz)
        self._node_t, self._wall_t = node_t, wall_t
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False

    def wait_s(self) -> float:
        """Wall time (s) until half the burst is back, at the latest (at least one token)."""
        return max(0.0, (max(1.0, 0.5 * self.burst) - self.tokens) / self.rate_hz)


class GatedCallbackGroup(MutuallyExclusiveCallbackGroup):
    """A mutually exclusive callback group whose subscriptions an :class:`InputGate` can pause.

    A paused subscription is left out of the executor's wait set until its pause ends (wall clock),
    so the messages that flood it meanwhile stay in (and fall out of) the DDS reader's keep-last
    queue without waking the executor. Its QoS event handlers (deadline, ...) are paused with it:
    with Fast DDS they wait on the subscription's own listener, which every arriving message
    notifies, so leaving them in the wait set woke the executor once per flooding message (measured:
    1100 empty wake-ups per second under a 1 kHz flood, 50-70 % of a core). A tick that takes queued
    messages itself (:func:`~spiral_avoid.nodes.input_history.take_pending`) still gets them, through
    the gate.
    """

    def __init__(self) -> None:
        super().__init__()  # type: ignore[no-untyped-call]
        self._paused_until: dict[int, float] = {}

    def pause(self, entity: Any, until_wall_s: float) -> None:
        """Leave ``entity`` (and a subscription's event handlers) out of the executor's waits until
        ``time.monotonic()`` reaches ``until_wall_s``."""
        self._paused_until[id(entity)] = until_wall_s
        for handler in getattr(entity, "event_handlers", None) or ():
            self._paused_until[id(handler)] = until_wall_s

    def paused(self, entity: Any) -> bool:
        """Whether ``entity`` is paused now."""
        until = self._paused_until.get(id(entity))
        if until is None:
            return False
        if time.monotonic() < until:
            return True
        self._paused_until.pop(id(entity), None)
        return False

    def can_execute(self, entity: Any) -> bool:
        return not self.paused(entity) and bool(super().can_execute(entity))  # type: ignore[no-untyped-call]


class InputGate:
    """Cheap admission of one input's messages, before any parsing: the rate limit, then the frame.

    The rate limit is the topic's token bucket (``rate_limit_hz``, ``rate_burst``; see
    :mod:`~spiral_avoid.nodes.topics`): a message that finds it empty is dropped and counted
    (``dropped_<name>_flood``) and the subscription is paused until a token is back. A message in one
    of the topic's ROS-convention frames (``ros_frames``) is converted in place into the native frame
    (:func:`to_native`), so the callback only ever sees native frames; one in any other frame is
    rejected and counted (``rejected_<name>_frame``; the log names the frame and the accepted ones).
    Both log through :class:`NodeHealth`, rate-limited; conversions are counted (``converted_<name>``).
    """

    def __init__(self, node: Node, health: NodeHealth, name: str, topic: topics.Topic) -> None:
        self.node = node
        self.health = health
        self.name = name
        self.topic = topic
        self.frame_ids = topic.frame_ids
        self.bucket = TokenBucket(topic.rate_limit_hz, topic.rate_burst) if topic.rate_limit_hz > 0.0 else None
        self.group: GatedCallbackGroup | None = None
        self.subscription: Any = None
        self._clock = node.get_clock()

    def admit(self, msg: Any) -> bool:
        """True when ``msg`` may be parsed and used."""
        bucket = self.bucket
        if bucket is not None:
            wall = time.monotonic()
            if not bucket.take(self._clock.now().nanoseconds * 1e-9, wall):
                if self.group is not None and self.subscription is not None:
                    self.group.pause(self.subscription, wall + bucket.wait_s())
                self.health.drop(
                    f"{self.name}_flood",
                    f"{self.topic.name} above {bucket.rate_hz:g} messages/s: message dropped, input paused",
                )
                return False
        if self.frame_ids is not None:
            try:
                kind = to_native(self.topic, msg)
            except InvalidInputError as exc:
                self.health.reject(f"{self.name}_frame", str(exc))
                return False
            if kind != "native":
                self.health.count(f"converted_{self.name}")
        return True


def gated_subscription(
    node: Node,
    health: NodeHealth,
    group: GatedCallbackGroup,
    name: str,
    topic: topics.Topic,
    msg_type: Any,
    callback: Callable[[Any], None],
) -> Subscription:
    """Subscribe ``callback`` to ``topic`` (:func:`~spiral_avoid.nodes.topics.subscription_qos`) behind an
    :class:`InputGate` named ``name``,
    in ``group`` (which the gate pauses under a flood). Returns the subscription; its ``callback``
    (what :func:`~spiral_avoid.nodes.input_history.take_pending` runs) is the gated one."""
    gate = InputGate(node, health, name, topic)

    def gated(msg: Any) -> None:
        if gate.admit(msg):
            callback(msg)

    sub = node.create_subscription(msg_type, topic.name, gated, topics.subscription_qos(topic), callback_group=group)
    gate.group, gate.subscription = group, sub
    return sub
