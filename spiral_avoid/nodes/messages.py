"""Message <-> record codecs of the node topics (Imu, TwistStamped and the JointState named vectors).

Every ``parse_*`` function checks its message completely (names, lengths, NaN/inf) and raises
:class:`~spiral_avoid.core.errors.InvalidInputError` with a one-line reason, so a node turns any bad
input into a counter and a throttled log line instead of a traceback. Builders never emit NaN.

Attitude convention (``sensor_msgs/Imu`` on ``/vehicle/attitude``, frame ``base_link_frd``):
``orientation`` is the rotation of the body FRD frame w.r.t. NED, i.e. it maps body vectors to NED;
its ZYX Euler angles are ``R = Rz(yaw) Ry(pitch) Rx(roll)``. ``angular_velocity`` is the body (FRD)
rate, rad/s. Inputs in ROS-convention frames are brought into these frames before any parsing
(:func:`~spiral_avoid.nodes.native_frames.to_native`, run by every subscription's gate).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Imu, JointState

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.geometry import euler_from_quaternion
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import MIN_ANGULAR_SIZE_RAD, SizeEstimate
from spiral_avoid.core.stage_records import Attitude, Reference, Velocity, VPCOutput
from spiral_avoid.core.supervisor import Mode
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import stamp_to_s
from spiral_avoid.nodes.stamps import time_msg

ATTITUDE_DEPTH = 64
"""Attitude samples a node keeps to pair a frame with the one nearest its stamp (1.3 s of 50 Hz)."""


def parse_velocity_ned(msg: TwistStamped) -> tuple[float, tuple[float, float, float]]:
    """VELOCITY (TwistStamped, NED) -> ``(stamp s, (v_n, v_e, v_d) m/s)``; raises on NaN/inf."""
    v = msg.twist.linear
    values = (float(v.x), float(v.y), float(v.z))
    if not all(math.isfinite(c) for c in values):
        raise InvalidInputError(f"velocity has a non-finite component: {values!r}")
    return stamp_to_s(msg.header.stamp), values


def parse_velocity(msg: TwistStamped) -> Velocity:
    """VELOCITY (TwistStamped, NED) -> :class:`Velocity` (z_dot m/s, down positive); raises on NaN/inf."""
    t, v = parse_velocity_ned(msg)
    return Velocity(t, v[2])


def parse_attitude(msg: Imu) -> Attitude:
    """ATTITUDE (Imu) -> :class:`Attitude`; raises :class:`InvalidInputError` on NaN/inf or a zero quaternion."""
    q = msg.orientation
    roll, pitch, yaw = euler_from_quaternion(float(q.x), float(q.y), float(q.z), float(q.w))
    rate = float(msg.angular_velocity.z)
    if not math.isfinite(rate):
        raise InvalidInputError(f"attitude yaw rate is not finite: {rate!r}")
    return Attitude(stamp_to_s(msg.header.stamp), roll, pitch, yaw, rate)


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


def vpc_output_msg(out: VPCOutput) -> JointState:
    """:class:`VPCOutput` -> VPC_OUTPUT (``frame_id`` ``"fallback"`` when it is not to be flown); raises
    :class:`InvalidInputError` on a non-finite value. :func:`parse_vpc_output` is its inverse."""
    names = vpc_output_names(len(out.headings) - 1)
    values = (out.thrust, out.yaw_rate, out.j_s, *out.headings)
    return joint_state(out.t, names, values, frame_id=FALLBACK_FRAME if out.fallback else "")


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


def supervisor_state_msg(t: float, k: int, mode: Mode, j_psi: float) -> JointState:
    """One supervisor step -> SUPERVISOR_STATE, stamped ``t`` = t_k (s): ``frame_id`` the mode, position
    [k, J_psi*], the J_psi* entry only while it is finite (no NaN on the wire)."""
    step, jp = topics.SUPERVISOR_STATE_NAMES
    if math.isfinite(j_psi):
        return joint_state(t, (step, jp), (float(k), j_psi), frame_id=mode.value)
    return joint_state(t, (step,), (float(k),), frame_id=mode.value)


def parse_supervisor_state(msg: JointState) -> tuple[float, int, Mode, float]:
    """SUPERVISOR_STATE -> ``(t_k s, k, mode, J_psi* or NaN)``; raises :class:`InvalidInputError` when malformed."""
    names = tuple(msg.name)
    if names not in (topics.SUPERVISOR_STATE_NAMES, topics.SUPERVISOR_STATE_NAMES[:1]):
        raise InvalidInputError(f"supervisor state: expected names {list(topics.SUPERVISOR_STATE_NAMES)}, got {names}")
    values = _finite(msg.position[: len(names)], "supervisor state")
    if len(values) != len(names) or values[0] != round(values[0]):
        raise InvalidInputError(f"supervisor state: bad values {list(msg.position)!r}")
    try:
        mode = Mode(msg.header.frame_id)
    except ValueError:
        raise InvalidInputError(f"supervisor state: unknown mode {msg.header.frame_id!r}") from None
    return stamp_to_s(msg.header.stamp), int(values[0]), mode, values[1] if len(values) > 1 else math.nan
